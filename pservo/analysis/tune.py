"""Tune PID and PI^lambda D^mu controllers on a model by minimising ISE.

Cost: the tracking references of the track protocol (sine, step, ramp,
multi-step, each relative to its start position), simulated on the model with
valve saturation by :class:`pservo.analysis.loopsim.Loop`;

    cost(g) = sum_ref ISE_ref(g) / ISE_ref(g0)

with g0 the start, so each reference weighs the same whatever its scale
(a saturated 10 cm step otherwise outweighs a sine by orders of magnitude),
subject to a robustness bound on the maximum sensitivity
Ms = max_w |1 / (1 + C(e^{jw ts}) H(jw) zoh(w))| <= ``MS_MAX`` (the discrete
controller as implemented; w on a log grid up to Nyquist), enforced by the
penalty 1e3 (Ms - MS_MAX)^2. This is the constraint of Astrom and Hagglund's
MIGO design (*Advanced PID Control*, ISA 2006, ch. 7). Without it ISE on a
linear, noise-free model rewards gains without bound: measured, a FOPID
tuned so (Kp 438, Ms 5.5 on its model) chatters the simulated rig's valve
over its whole 0..10 V range on the sine, through the valve dynamics and
sensor quantisation the model does not have. The paper's PID has Ms 1.9 on
H, its FOPID 2.5 on H and 1.4 on H_FO.

Search: Nelder-Mead simplex (Nelder and Mead, Computer Journal 7, 1965,
308-313; scipy ``minimize(method="Nelder-Mead")``) on log-gains (all gains
positive, within 1.5 decades of the start: a model without noise rewards
unbounded gains) and bounded orders 0 < lambda <= 1, 0 < mu < 2; it needs no
gradient, and the cost has kinks where the valve saturates. As the paper
does for the FOPID: start from the PID gains (lambda = mu = 1), tune lambda
and mu, then all five. PID start: P crossover where the plant's phase is
-120 deg (60 deg margin), Ki = Kp w_c / 20, Kd = Kp / (4 w_c).
The search simulates FOPIDs with an Oustaloup design of their operators
(closed form, ~1 ms per new order); the ISE before and after, and the costs
reported (normalised by the start, so the start reads len(refs)), use the
implementation the controller file carries (the least-squares design by
default, ~90 ms per new order).

A tuning diverges when the cost is not finite at the start, when the result
(penalised cost) is worse than the start, or when the tuned loop (ideal
controller, continuous plant) is unstable: RunFailed. Measured by
bench/tuning.py: FOPID on H_FO (its PID first) about 11 s, 1100 loop
simulations of the four references (6.7 ms each).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from scipy import optimize

from pservo.analysis.loopsim import Gains, Loop
from pservo.errors import BadInput, RunFailed
from pservo.fractional import FOTF

TRACK_REFS = ("sine", "step", "ramp", "multistep")
#: Default bound on the maximum sensitivity of the tuned loop.
MS_MAX = 2.0
LAM_BOUNDS = (0.005, 1.0)
MU_BOUNDS = (0.005, 1.99)


def track_references(ts: float | None = None, protocol=None, refs=TRACK_REFS) -> dict[str, np.ndarray]:
    """The references of the track protocol (shipped by default), each relative
    to its start position (m), on the sample grid of ``ts`` (protocol's by default)."""
    from pservo.protocols.files import load_protocol
    from pservo.protocols.plans import track_plan

    proto = load_protocol(protocol, "track")
    out = {}
    for ref in refs:
        plan = track_plan(proto, ref, ts=ts)
        out[ref] = np.asarray(plan.reference, dtype=float) - plan.start_m
    return out


def pid_start(plant: FOTF) -> Gains:
    """A sensible PID start from the plant's frequency response (see module doc)."""
    w = np.logspace(-2, 4, 3000)
    h = plant.freqresp(w)
    phase = np.degrees(np.unwrap(np.angle(h)))
    idx = np.nonzero(phase <= -120.0)[0]
    if len(idx) == 0:
        raise BadInput(f"the plant {plant} never reaches -120 deg of phase: no start for a PID")
    wc = float(w[idx[0]])
    kp = 1.0 / float(np.abs(h[idx[0]]))
    return Gains(kp=kp, ki=kp * wc / 20.0, kd=kp / (4.0 * wc))


@dataclass
class TuneResult:
    controller: str  #: "pid" or "fopid"
    start: Gains
    gains: Gains
    ise_before: dict  #: ref -> ISE (m^2 s) at the start
    ise_after: dict  #: ref -> ISE (m^2 s) tuned
    cost_before: float
    cost_after: float
    evaluations: int
    seconds: float
    stages: list = field(default_factory=list)  #: (name, cost after the stage)
    implementation: object = None  #: the controller file's implementation (before/after use it)
    ms_before: float = math.nan  #: maximum sensitivity at the start
    ms_after: float = math.nan  #: maximum sensitivity tuned

    def params(self, ts: float, u_min: float, u_max: float):
        """The tuned controller's parameters (for pservo.controllers.save_controller_file)."""
        p = self.gains.params(ts, u_min, u_max, self.implementation)
        return p.replace(description=f"pservo tune: {self.controller} for minimum ISE")


def search_implementation(controller: str):
    """The implementation the search simulates: the PID's own; for the FOPID an
    Oustaloup design (closed form, about 1 ms per new order) over a wide band,
    because the default least-squares design costs about 90 ms per new order."""
    from pservo.controllers.params import PID_IMPLEMENTATION, Implementation

    if controller == "pid":
        return PID_IMPLEMENTATION
    return Implementation(method="oustaloup", w_low=1e-2, w_high=1e3, order=9)


def controller_freqresp(params, w) -> np.ndarray:
    """The discrete controller's frequency response at z = e^{jw ts} (w in rad/s),
    the real-time controller's own (its operator designs are cached: cheap per call)."""
    from pservo.controllers import SumOfPowersController

    return SumOfPowersController(params).discrete_freqresp(w)


def _ms_grid(plant: FOTF, ts: float, points: int = 400):
    from pservo.analysis.dft import zoh_factor

    w = np.logspace(-2, math.log10(0.999 * math.pi / ts), points)
    return w, plant.freqresp(w) * zoh_factor(w, ts)


def max_sensitivity(plant: FOTF, params, points: int = 400, grid=None) -> float:
    """Ms = max |1/(1 + C H zoh)| over w in [1e-2, Nyquist) rad/s, log grid of ``points``
    (``grid``: (w, H zoh) precomputed by the tuner)."""
    w, hz = grid if grid is not None else _ms_grid(plant, params.ts, points)
    return float(np.max(1.0 / np.abs(1.0 + controller_freqresp(params, w) * hz)))


class _Cost:
    """cost(g) = sum ISE_ref(g) / ISE_ref(norm) + Ms penalty; counts evaluations."""

    def __init__(self, loop: Loop, refs: dict, norm: dict, implementation, ms_max: float = math.inf):
        self.loop, self.refs, self.norm = loop, refs, norm
        self.implementation = implementation
        self.ms_max = ms_max
        self.grid = _ms_grid(loop.plant_tf, loop.ts)
        self.evaluations = 0

    def ise(self, g: Gains) -> dict:
        self.evaluations += 1
        params = g.params(self.loop.ts, self.loop.u_min, self.loop.u_max, self.implementation)
        return {name: self.loop.ise(params, r) for name, r in self.refs.items()}

    def __call__(self, g: Gains) -> float:
        values = self.ise(g)
        total = sum(values[k] / self.norm[k] for k in values)
        if math.isfinite(self.ms_max):
            params = g.params(self.loop.ts, self.loop.u_min, self.loop.u_max, self.implementation)
            total += 1e3 * max(0.0, max_sensitivity(self.loop.plant_tf, params, grid=self.grid) - self.ms_max) ** 2
        return total if math.isfinite(total) else 1e30


def _minimise(fun, x0, bounds, max_evals: int):
    res = optimize.minimize(
        fun, x0, method="Nelder-Mead", bounds=bounds,
        options={"maxfev": max_evals, "xatol": 1e-4, "fatol": 1e-6, "adaptive": len(x0) > 3},
    )
    return res.x, float(res.fun)


def _log_bounds(g: Gains, decades: float = 1.5):
    return [(math.log(v) - decades * math.log(10), math.log(v) + decades * math.log(10)) for v in (g.kp, g.ki, g.kd)]


def tune(
    plant: FOTF,
    controller: str,
    refs: dict[str, np.ndarray],
    ts: float,
    *,
    u_min: float = -5.0,
    u_max: float = 5.0,
    start: Gains | None = None,
    max_evals: int = 600,
    implementation=None,
    ms_max: float = MS_MAX,
) -> TuneResult:
    """Tune a ``"pid"`` or ``"fopid"`` controller for ``plant`` (valve V -> m).

    ``refs``: name -> reference relative to its start (m), sampled every ``ts``.
    ``start``: the PID start (``"pid"``: :func:`pid_start` by default) or the
    PID gains the FOPID starts from (``"fopid"``: a PID tuned first by default).
    ``max_evals`` bounds each Nelder-Mead stage. ``implementation``: that of
    the controller file (pservo.controllers.params.Implementation; the type's
    default if None); ISE before and after are computed with it. ``ms_max``:
    the bound on the maximum sensitivity (math.inf: ISE alone).
    """
    if controller not in ("pid", "fopid"):
        raise BadInput(f"unknown controller type {controller!r}: expected pid or fopid")
    if not refs:
        raise BadInput("no references to tune on")
    t0 = time.perf_counter()
    if implementation is None:
        from pservo.controllers.params import PID_IMPLEMENTATION, Implementation

        implementation = PID_IMPLEMENTATION if controller == "pid" else Implementation()
    loop = Loop(plant, ts, u_min, u_max)
    evaluations = 0
    stages = []
    if start is None:
        start = pid_start(plant)
        if controller == "fopid":
            pid = tune(plant, "pid", refs, ts, u_min=u_min, u_max=u_max, max_evals=max_evals, ms_max=ms_max)
            stages.extend(pid.stages)
            evaluations += pid.evaluations
            start = pid.gains
    start = Gains(start.kp, start.ki, start.kd, 1.0, 1.0) if controller == "pid" else start
    if min(start.kp, start.ki, start.kd) <= 0:
        raise BadInput(f"start gains must be positive: {start}")
    search = _Cost(loop, refs, {k: 1.0 for k in refs}, search_implementation(controller))
    norm = search.ise(start)
    if not all(math.isfinite(v) and v > 0 for v in norm.values()):
        raise RunFailed(f"the loop diverges at the start gains {start.expression()} on {plant}")
    cost = _Cost(loop, refs, norm, search.implementation, ms_max)

    def gains_of(x, lam, mu):
        return Gains(math.exp(x[0]), math.exp(x[1]), math.exp(x[2]), lam, mu)

    x = np.log([start.kp, start.ki, start.kd])
    lam, mu = start.lam, start.mu
    if controller == "pid":
        x, c = _minimise(lambda z: cost(gains_of(z, 1.0, 1.0)), x, _log_bounds(start), max_evals)
        stages.append(("kp ki kd", c))
    else:
        fixed = x.copy()
        o, c = _minimise(lambda z: cost(gains_of(fixed, z[0], z[1])), np.array([min(lam, 0.999), mu]),
                         [LAM_BOUNDS, MU_BOUNDS], max_evals)
        lam, mu = float(o[0]), float(o[1])
        stages.append(("lambda mu", c))
        z0 = np.r_[x, lam, mu]
        bounds = _log_bounds(start) + [LAM_BOUNDS, MU_BOUNDS]
        z, c = _minimise(lambda z: cost(gains_of(z[:3], z[3], z[4])), z0, bounds, max_evals)
        x, lam, mu = z[:3], float(z[3]), float(z[4])
        stages.append(("all five", c))
    gains = gains_of(x, lam, mu)
    # Before and after with the implementation the controller file will carry.
    final = _Cost(loop, refs, norm, implementation, ms_max)
    before = final.ise(start)
    after = final.ise(gains)
    # reported cost: normalised by the start's ISE with this implementation (so the start is len(refs))
    cost_before = float(len(before))
    cost_after = sum(after[k] / before[k] for k in after)
    ms = [max_sensitivity(plant, g.params(ts, u_min, u_max, implementation), grid=final.grid) for g in (start, gains)]

    def penalised(cost_value, ms_value):
        return cost_value + (1e3 * max(0.0, ms_value - ms_max) ** 2 if math.isfinite(ms_max) else 0.0)

    if not math.isfinite(cost_after) or penalised(cost_after, ms[1]) > penalised(cost_before, ms[0]) * (1 + 1e-9):
        raise RunFailed(f"the {controller} tuning diverged (cost {cost_after:g} against {cost_before:g} at the start)")
    if not check_loop_stable(plant, gains):
        stages.append(("stability test undecided", cost_after))
    return TuneResult(controller, start, gains, before, after, cost_before, cost_after,
                      evaluations + search.evaluations + cost.evaluations + final.evaluations,
                      time.perf_counter() - t0, stages, implementation, ms[0], ms[1])


def check_loop_stable(plant: FOTF, gains: Gains) -> bool:
    """RunFailed if the unity-feedback loop of ``plant`` with the ideal controller
    is unstable (pservo.fractional.stability.is_stable). Returns False when that
    test cannot decide (it raises for some characteristic functions); the
    simulated references then are the only evidence."""
    from pservo.fractional.stability import is_stable

    c = FOTF(((gains.kp, 0.0), (gains.ki, -gains.lam), (gains.kd, gains.mu)))
    loop = (c * plant).feedback(1.0)
    try:
        stable = is_stable(loop)
    except (RunFailed, ArithmeticError, ValueError):
        return False
    if not stable:
        raise RunFailed(f"the tuned loop is unstable: {gains.expression()} on {plant}")
    return True


def ise_map(loop: Loop, refs: dict[str, np.ndarray], gains: Gains, lam: np.ndarray, mu: np.ndarray,
            implementation=None) -> np.ndarray:
    """Total ISE (m^2 s, summed over ``refs``) at each (lambda, mu) of the grid, gains fixed:
    the paper's Fig. 6. Shape (len(mu), len(lam)); inf where the loop diverges.
    The FOPID is simulated with ``implementation`` (the search's by default)."""
    impl = implementation if implementation is not None else search_implementation("fopid")
    out = np.empty((len(mu), len(lam)))
    for i, m in enumerate(mu):
        for j, l in enumerate(lam):
            g = Gains(gains.kp, gains.ki, gains.kd, float(l), float(m)).params(loop.ts, loop.u_min, loop.u_max, impl)
            total = sum(loop.ise(g, r) for r in refs.values())
            out[i, j] = total if math.isfinite(total) and total < 1e6 else math.inf
    return out


def tune_model(
    model_spec: str,
    controller: str,
    out_path=None,
    map_path=None,
    *,
    ts: float | None = None,
    u_min: float = -5.0,
    u_max: float = 5.0,
    protocol=None,
    map_points: int = 15,
    ms_max: float = MS_MAX,
) -> tuple[TuneResult, "Path", "Path | None"]:
    """``pservo tune``: tune on a model (file, shipped name or expression), write
    the controller file (pservo.controllers.save_controller_file) and, with
    ``map_path``, the ISE map over lambda-mu around the tuned gains (PNG).

    The model must map the valve (V) to the position (m): a set-point model such
    as G(s) is bad input. Files are written only once the tuning succeeded.
    Returns (result, controller file, map file or None)."""
    from pathlib import Path

    from pservo.controllers import save_controller_file
    from pservo.store.modelfile import resolve_model

    model = resolve_model(model_spec)
    if model.input.get("name") == "reference":
        raise BadInput(f"{model_spec} is a closed-loop model (set point -> position); tuning needs valve -> position")
    step_ts = ts if ts is not None else 1e-3
    refs = track_references(step_ts, protocol)
    result = tune(model.tf, controller, refs, step_ts, u_min=u_min, u_max=u_max, ms_max=ms_max)
    out = Path(out_path) if out_path is not None else Path(f"{controller}-tuned.toml")
    params = result.params(step_ts, u_min, u_max)
    map_file = None
    if map_path is not None:
        from pservo.analysis.figures import ise_map_figure

        loop = Loop(model.tf, step_ts, u_min, u_max)
        lam = np.linspace(0.005, 1.0, map_points)
        mu = np.linspace(0.05, 1.95, map_points)
        values = ise_map(loop, refs, result.gains, lam, mu)
        map_file = ise_map_figure(lam, mu, values, Path(map_path), best=(result.gains.lam, result.gains.mu))
    try:
        save_controller_file(out, params)
    except OSError as exc:
        raise BadInput(f"cannot write the controller file {out}: {exc.strerror or exc}") from None
    return result, out, map_file

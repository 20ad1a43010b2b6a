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
    criterion: str = "ise"  #: what ise_before/ise_after hold (see CRITERIA)
    optima: list = field(default_factory=list)  #: (gains, search cost) of every start
    percentile: float | None = None  #: robust tuning: the percentile over the population

    def params(self, ts: float, u_min: float, u_max: float):
        """The tuned controller's parameters (for pservo.controllers.save_controller_file)."""
        p = self.gains.params(ts, u_min, u_max, self.implementation)
        what = self.criterion.upper() if self.percentile is None else f"p{self.percentile:g} {self.criterion.upper()} over a population"
        return p.replace(description=f"pservo tune: {self.controller} for minimum {what}")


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


#: Criteria of ``tune --criterion`` (FOMCON's set): integrals of the error e = r - y over the reference.
CRITERIA = ("ise", "iae", "itse", "itae")


def criterion_value(criterion: str, loop: Loop, params, r: np.ndarray) -> float:
    """ISE = ts sum e^2 (the loop kernel's own sum), IAE = ts sum |e|, ITSE = ts sum t e^2,
    ITAE = ts sum t |e| with t = n ts from the reference's start (rectangle sums; m, s)."""
    if criterion == "ise":
        return loop.ise(params, r)
    res = loop.simulate(params, r)
    e = r - res.y
    if not np.all(np.isfinite(e)):
        return math.inf
    ts = loop.ts
    t = ts * np.arange(len(r))
    if criterion == "iae":
        return ts * float(np.sum(np.abs(e)))
    if criterion == "itse":
        return ts * float(np.dot(t, e * e))
    if criterion == "itae":
        return ts * float(np.dot(t, np.abs(e)))
    raise BadInput(f"unknown criterion {criterion!r} (valid: {', '.join(CRITERIA)})")


class _Cost:
    """cost(g) = sum_ref J_ref(g) / J_ref(norm) + Ms penalty; counts evaluations.

    J_ref is the criterion on reference ref; over a population of loops it is
    the ``percentile`` of the criterion across the population (the robust cost)."""

    def __init__(self, loop: Loop, refs: dict, norm: dict, implementation, ms_max: float = math.inf,
                 criterion: str = "ise", population=None, percentile: float = 90.0):
        self.loop, self.refs, self.norm = loop, refs, norm
        self.implementation = implementation
        self.ms_max = ms_max
        self.criterion = criterion
        self.population = population  #: list of Loop, or None: the nominal loop alone
        self.percentile = percentile
        self.grid = _ms_grid(loop.plant_tf, loop.ts)
        self.evaluations = 0

    def ise(self, g: Gains) -> dict:
        """J_ref per reference (the criterion; the name is kept from ISE-only days)."""
        self.evaluations += 1
        params = g.params(self.loop.ts, self.loop.u_min, self.loop.u_max, self.implementation)
        if self.population is None:
            return {name: criterion_value(self.criterion, self.loop, params, r) for name, r in self.refs.items()}
        out = {}
        for name, r in self.refs.items():
            values = np.array([criterion_value(self.criterion, lp, params, r) for lp in self.population])
            out[name] = float(np.percentile(values, self.percentile)) if np.all(np.isfinite(values)) else math.inf
        return out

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
    criterion: str = "ise",
    population=None,
    percentile: float = 90.0,
    starts: int = 1,
    seed: int = 0,
) -> TuneResult:
    """Tune a ``"pid"`` or ``"fopid"`` controller for ``plant`` (valve V -> m).

    ``refs``: name -> reference relative to its start (m), sampled every ``ts``.
    ``start``: the PID start (``"pid"``: :func:`pid_start` by default) or the
    PID gains the FOPID starts from (``"fopid"``: a PID tuned first by default).
    ``max_evals`` bounds each Nelder-Mead stage. ``implementation``: that of
    the controller file (pservo.controllers.params.Implementation; the type's
    default if None); the criterion before and after is computed with it. ``ms_max``:
    the bound on the maximum sensitivity of the loop on ``plant`` (math.inf: the criterion alone).
    ``criterion``: one of :data:`CRITERIA`. ``population``: plants (FOTF) to
    tune over instead of ``plant`` alone: the cost per reference is then the
    ``percentile`` of the criterion across them (robust tuning; ``plant`` is
    the nominal one, for the start and the Ms bound). ``starts``: the search
    is run from the start and from ``starts - 1`` more, its log-gains moved
    by up to +-0.5 decade (uniform, numpy Generator seeded with ``seed``);
    the best is kept and every start's optimum is in ``result.optima``.
    """
    if controller not in ("pid", "fopid"):
        raise BadInput(f"unknown controller type {controller!r}: expected pid or fopid")
    if criterion not in CRITERIA:
        raise BadInput(f"unknown criterion {criterion!r} (valid: {', '.join(CRITERIA)})")
    if not refs:
        raise BadInput("no references to tune on")
    if not (isinstance(starts, int) and starts >= 1):
        raise BadInput(f"starts must be a positive integer, not {starts!r}")
    if not 0.0 <= percentile <= 100.0:
        raise BadInput(f"the percentile must be within 0..100, not {percentile}")
    t0 = time.perf_counter()
    if implementation is None:
        from pservo.controllers.params import PID_IMPLEMENTATION, Implementation

        implementation = PID_IMPLEMENTATION if controller == "pid" else Implementation()
    loop = Loop(plant, ts, u_min, u_max)
    loops = None if population is None else [Loop(p, ts, u_min, u_max) for p in population]
    if loops is not None and not loops:
        raise BadInput("the population to tune over is empty")
    evaluations = 0
    stages = []
    if start is None:
        start = pid_start(plant)
        if controller == "fopid":
            pid = tune(plant, "pid", refs, ts, u_min=u_min, u_max=u_max, max_evals=max_evals, ms_max=ms_max,
                       criterion=criterion, population=population, percentile=percentile)
            stages.extend(pid.stages)
            evaluations += pid.evaluations
            start = pid.gains
    start = Gains(start.kp, start.ki, start.kd, 1.0, 1.0) if controller == "pid" else start
    if min(start.kp, start.ki, start.kd) <= 0:
        raise BadInput(f"start gains must be positive: {start}")
    kw = dict(criterion=criterion, population=loops, percentile=percentile)
    search = _Cost(loop, refs, {k: 1.0 for k in refs}, search_implementation(controller), **kw)
    norm = search.ise(start)
    if not all(math.isfinite(v) and v > 0 for v in norm.values()):
        raise RunFailed(f"the loop diverges at the start gains {start.expression()} on {plant}")
    cost = _Cost(loop, refs, norm, search.implementation, ms_max, **kw)

    def gains_of(x, lam, mu):
        return Gains(math.exp(x[0]), math.exp(x[1]), math.exp(x[2]), lam, mu)

    bounds3 = _log_bounds(start)

    def search_from(s0: Gains):
        x = np.clip(np.log([s0.kp, s0.ki, s0.kd]), [b[0] for b in bounds3], [b[1] for b in bounds3])
        lam, mu = s0.lam, s0.mu
        out = []
        if controller == "pid":
            x, c = _minimise(lambda z: cost(gains_of(z, 1.0, 1.0)), x, bounds3, max_evals)
            out.append(("kp ki kd", c))
        else:
            fixed = x.copy()
            o, c = _minimise(lambda z: cost(gains_of(fixed, z[0], z[1])), np.array([min(lam, 0.999), mu]),
                             [LAM_BOUNDS, MU_BOUNDS], max_evals)
            lam, mu = float(o[0]), float(o[1])
            out.append(("lambda mu", c))
            z0 = np.r_[x, lam, mu]
            z, c = _minimise(lambda z: cost(gains_of(z[:3], z[3], z[4])), z0, bounds3 + [LAM_BOUNDS, MU_BOUNDS],
                             max_evals)
            x, lam, mu = z[:3], float(z[3]), float(z[4])
            out.append(("all five", c))
        return gains_of(x, lam, mu), c, out

    rng = np.random.default_rng(seed)
    origins = [start]
    for _ in range(starts - 1):
        d = rng.uniform(-0.5, 0.5, 3) * math.log(10.0)
        origins.append(Gains(start.kp * math.exp(d[0]), start.ki * math.exp(d[1]), start.kd * math.exp(d[2]),
                             start.lam, start.mu))
    optima = []
    for k, s0 in enumerate(origins):
        g, c, st = search_from(s0)
        optima.append((g, c))
        if k == 0 or c < best[1]:
            best = (g, c, st)
    gains = best[0]
    stages.extend(best[2] if starts == 1 else [(f"{name} (best of {starts} starts)", c) for name, c in best[2]])
    # Before and after with the implementation the controller file will carry.
    final = _Cost(loop, refs, norm, implementation, ms_max, **kw)
    before = final.ise(start)
    after = final.ise(gains)
    # reported cost: normalised by the start's criterion with this implementation (so the start is len(refs))
    cost_before = float(len(before))
    cost_after = sum(after[k] / before[k] for k in after)
    ms = [max_sensitivity(plant, g.params(ts, u_min, u_max, implementation), grid=final.grid) for g in (start, gains)]

    def penalised(cost_value, ms_value):
        return cost_value + (1e3 * max(0.0, ms_value - ms_max) ** 2 if math.isfinite(ms_max) else 0.0)

    if not math.isfinite(cost_after) or penalised(cost_after, ms[1]) > penalised(cost_before, ms[0]) * (1 + 1e-9):
        raise RunFailed(f"the {controller} tuning diverged (cost {cost_after:g} against {cost_before:g} at the start)")
    if not check_loop_stable(plant, gains):
        stages.append(("stability test undecided", cost_after))
    result = TuneResult(controller, start, gains, before, after, cost_before, cost_after,
                        evaluations + search.evaluations + cost.evaluations + final.evaluations,
                        time.perf_counter() - t0, stages, implementation, ms[0], ms[1])
    result.criterion, result.optima = criterion, optima
    result.percentile = percentile if population is not None else None
    return result


def optimum_spread(result: TuneResult, within: float = 0.01) -> dict:
    """Over the starts whose (search) cost is within ``within`` (relative) of the
    best: how many, and per gain (min, max, max/min - 1). A flat cost shows as
    gains that differ a lot at equal cost."""
    best = min(c for _, c in result.optima)
    near = [g for g, c in result.optima if c <= best * (1 + within) + 1e-300]
    out = {"starts": len(result.optima), "near_best": len(near)}
    for name in ("kp", "ki", "kd", "lam", "mu"):
        v = [getattr(g, name) for g in near]
        out[name] = (min(v), max(v), max(v) / min(v) - 1.0 if min(v) > 0 else math.inf)
    return out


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
    criterion: str = "ise",
    starts: int = 1,
    seed: int = 0,
    population=None,
    percentile: float = 90.0,
    refs_names=TRACK_REFS,
) -> tuple[TuneResult, "Path", "Path | None"]:
    """``pservo tune``: tune on a model (file, shipped name or expression), write
    the controller file (pservo.controllers.save_controller_file) and, with
    ``map_path``, the ISE map over lambda-mu around the tuned gains (PNG).

    ``population`` (plants, FOTF): robust tuning: the ``percentile`` of the
    criterion over them is minimised; the result's ``nominal`` is the
    nominal tuning (the model alone) with the same starts, and ``robust_table``
    gives, for both gains, the criterion on the model and the percentile over
    the population per reference.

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
    refs = track_references(step_ts, protocol, refs_names)
    kw = dict(u_min=u_min, u_max=u_max, ms_max=ms_max, criterion=criterion, starts=starts, seed=seed)
    result = tune(model.tf, controller, refs, step_ts, population=population, percentile=percentile, **kw)
    if population is not None:
        nominal = tune(model.tf, controller, refs, step_ts, **kw)
        result.nominal = nominal
        loop = Loop(model.tf, step_ts, u_min, u_max)
        members = [Loop(p, step_ts, u_min, u_max) for p in population]
        table = {}
        for label, r in (("nominal", nominal), ("robust", result)):
            on_model = _Cost(loop, refs, {k: 1.0 for k in refs}, r.implementation, criterion=criterion)
            over = _Cost(loop, refs, {k: 1.0 for k in refs}, r.implementation, criterion=criterion,
                         population=members, percentile=percentile)
            table[label] = {"model": on_model.ise(r.gains), "population": over.ise(r.gains)}
        result.robust_table = table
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

"""A fast sampled-loop simulator for tuning: plant, PI^lambda D^mu, valve saturation.

The loop of the rig, at the controller's sample time ts:

    y_n = C x_n                       (plant, zero-order-hold discretisation)
    e_n = r_n - y_n
    v_n = Kp e_n + Ki I_n + Kd D_n    (I: s^-lambda, D: s^mu with a roll-off)
    u_n = clip(v_n, u_min, u_max)     (valve, V relative to centre)
    x_{n+1} = A x_n + B u_n

Plant: a rational model is discretised exactly for a held input (matrix
exponential; Van Loan, IEEE TAC 23, 1978). A fractional model keeps its exact
sampled pulse response g_m (:func:`pservo.fractional.timeresp.zoh_pulse_response`)
for lags m < ``NEAR_SAMPLES`` (direct sum), and beyond that a sum of decaying
exponentials c_j e^{-l_j (m - L) ts} (l_0 = 0: the integrator), fitted by linear
least squares to g over lags up to the horizon (on 400 log-spaced lags, each
weighted by the root of the lags it stands for) with rates log-spaced over
[0.3 / horizon, 3 / (L ts)] (a completely monotone tail, once the resonance
has died out, is well represented so: Beylkin and Monzon, Appl. Comput.
Harmon. Anal. 28, 2010, 131-149). Each exponential is one recursive state.
Measured for H_FO at ts = 1 ms over 30 s: unit-step response within 6e-7 m/V
of the exact one (:func:`plant_error` measures it for any plant).

Controller: the real-time controller's own discrete operators
(:func:`pservo.controllers.realise.design_operator`, for the implementation
in its parameters), realised here as state spaces: the loop is the
controller's linear part exactly; saturation to the controller's output
limits (intersected with the loop's valve range) and anti-windup by
conditional integration (while the command with the integrals advanced is
beyond a limit and the error drives it further, the integral terms keep
their last output and states), as the real-time controller does
(pservo.controllers.sumofpowers; Astrom and Hagglund, *Advanced PID Control*,
ISA 2006, sec. 3.5). Derivative on the error (the paper's) or on the
measurement. Optional sensor quantisation of the measured position.

This is the tuner's model of the loop, not the runner's: it is used to search
gains fast (compiled with numba: 1.4 ms for the four track references on H,
6.7 ms on H_FO). Tested against the real-time controller driving the model
device sample by sample: equal to 1e-10 m on H and 2e-5 m on H_FO, with
and without saturation.

ISE here is the rectangle sum ts * sum e_n^2 over the samples (m^2 s), which
agrees with the trapezoidal rule of :mod:`pservo.analysis.metrics` to within
one end-point term.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.signal
from numba import njit

from pservo.errors import BadInput
from pservo.fractional import FOTF

#: Lags (samples) of a fractional plant's pulse response summed directly.
NEAR_SAMPLES = 500
#: Exponentials of the fitted tail of a fractional plant's pulse response (plus the integrator).
TAIL_TERMS = 12
#: Horizon (s) of the tail fit; longer references refit it.
HORIZON_S = 30.0


@dataclass(frozen=True)
class Gains:
    """C(s) = kp + ki s^-lam + kd s^mu; lam = mu = 1 is the PID."""

    kp: float
    ki: float
    kd: float
    lam: float = 1.0
    mu: float = 1.0

    def params(self, ts: float, u_min: float, u_max: float, implementation=None):
        """As controller parameters (pservo.controllers.ControllerParams): type pid
        when lam = mu = 1 and no implementation says otherwise, else fopid."""
        from pservo.controllers import ControllerParams

        kind = "pid" if (self.lam == 1.0 and self.mu == 1.0 and (implementation is None or implementation.method == "tustin")) else "fopid"
        extra = {} if kind == "pid" else {"lam": self.lam, "mu": self.mu}
        return ControllerParams(type=kind, kp=self.kp, ki=self.ki, kd=self.kd, ts=ts, u_min=u_min, u_max=u_max,
                                implementation=implementation, **extra)

    def expression(self) -> str:
        def g(x):
            return f"{x:.6g}"

        return f"{g(self.kp)}+{g(self.ki)}*s^{g(-self.lam)}+{g(self.kd)}*s^{g(self.mu)}"


@dataclass(frozen=True)
class DiscreteSS:
    a: np.ndarray
    b: np.ndarray  #: shape (n,)
    c: np.ndarray  #: shape (n,)
    d: float

    @property
    def order(self) -> int:
        return self.a.shape[0]


def _zoh(a, b, c, d, ts) -> DiscreteSS:
    n = a.shape[0]
    aug = np.zeros((n + 1, n + 1))
    aug[:n, :n], aug[:n, n:] = a, b.reshape(n, 1)
    e = scipy.linalg.expm(aug * ts)
    return DiscreteSS(np.ascontiguousarray(e[:n, :n]), np.ascontiguousarray(e[:n, n]), np.ascontiguousarray(c.reshape(-1)), float(np.squeeze(d)))


_EMPTY = DiscreteSS(np.zeros((0, 0)), np.zeros(0), np.zeros(0), 0.0)
_NO_INPUT = np.zeros(0)


@dataclass(frozen=True)
class SampledPlant:
    """y_n = C x_n + sum_{0<m<L} near[m] u_{n-m} + sum_j c_j z_j,n (see the module doc).

    ``ss``: the exact state space (rational plants); ``near``, ``decay``
    (e^{-l_j ts}), ``weight`` (c_j): the pulse-response form (fractional ones)."""

    ss: DiscreteSS
    near: np.ndarray
    decay: np.ndarray
    weight: np.ndarray
    horizon: int  #: samples the tail was fitted over (0: exact at any length)


#: Lags of the tail at which the pulse response is evaluated for the fit (log-spaced).
TAIL_FIT_LAGS = 400
_PLANTS: dict = {}
_PLANTS_MAX = 64


def discretise_plant(tf: FOTF, ts: float, horizon_samples: int | None = None) -> SampledPlant:
    """The plant (valve V -> position m) sampled for a held input; see the module doc.

    Cached (the last 64 plants by their terms, ts and horizon, up to a
    constant factor): a sweep or a tuner that meets the same plant again, or
    the same plant times a gain, pays nothing. A fractional plant's
    tail is fitted on ``TAIL_FIT_LAGS`` log-spaced lags, each weighted by the
    square root of the lags it stands for, which approximates the
    least-squares fit over every lag (the sum over lags as a quadrature) at
    about a twentieth of the Laplace inversions: measured for H_FO at 1 ms,
    530 -> 105 ms under load (of which 85 ms is the pole search of
    pservo.fractional.timeresp), step-response error over 30 s 5.7e-7 both
    (bench/sweep.py prints it)."""
    if not (ts > 0 and math.isfinite(ts)):
        raise BadInput(f"sample time must be positive, not {ts}")
    if not tf.is_strictly_proper:
        raise BadInput(f"the plant {tf} must be strictly proper (no direct feed-through from valve to position)")
    # k H and H share everything but the factor k: cache the plant with its numerator's
    # first coefficient 1 and scale (a population of gains costs one discretisation)
    k = float(tf.num[0][0])
    key = (tuple((c / k, e) for c, e in tf.num), tf.den, float(ts), horizon_samples)
    unit = _PLANTS.get(key)
    if unit is None:
        unit = _discretise(FOTF(key[0], tf.den), ts, horizon_samples)
        if len(_PLANTS) >= _PLANTS_MAX:
            _PLANTS.pop(next(iter(_PLANTS)))
        _PLANTS[key] = unit
    if k == 1.0:
        return unit
    ss = unit.ss
    return SampledPlant(DiscreteSS(ss.a, ss.b, ss.c * k, ss.d * k), unit.near * k, unit.decay, unit.weight * k,
                        unit.horizon)


def _discretise(tf: FOTF, ts: float, horizon_samples: int | None) -> SampledPlant:
    empty = np.zeros(0)
    if tf.delay < 0:
        raise BadInput(f"the plant {tf} is not causal (negative dead time)")
    if tf.is_integer_order and not tf.has_delay:  # (a dead time: the pulse-response form below, which shifts exactly)
        num, den = tf.num_den_polys()
        a, b, c, d = scipy.signal.tf2ss(num, den)
        return SampledPlant(_zoh(a, b, c, d, ts), empty, empty, empty, 0)
    from pservo.fractional.timeresp import step_response

    n = int(horizon_samples or round(HORIZON_S / ts))
    near_n = min(NEAR_SAMPLES, n // 2)
    # the lags of the fit: log-spaced over [near_n, n), unique, with the lags each stands for
    lag = np.unique(np.round(np.geomspace(near_n, n - 1, TAIL_FIT_LAGS)).astype(np.int64))
    edges = np.r_[near_n, 0.5 * (lag[1:] + lag[:-1]), n]
    span = np.diff(edges)
    # g[m] = S(m ts) - S((m-1) ts): S at 0..near_n and at every fit lag and the one before
    times = np.unique(np.r_[np.arange(near_n + 1), lag, lag - 1])
    s_at = step_response(tf, ts * times.astype(float))
    index = {int(m): i for i, m in enumerate(times)}
    s0 = s_at[: near_n + 1]
    near = np.diff(s0, prepend=0.0)[:near_n]
    g_fit = np.array([s_at[index[int(m)]] - s_at[index[int(m) - 1]] for m in lag])
    rates = np.r_[0.0, np.logspace(math.log10(0.3 / (n * ts)), math.log10(3.0 / (near_n * ts)), TAIL_TERMS)]
    w = np.sqrt(span)
    basis = np.exp(-np.outer((lag - near_n) * ts, rates))
    weight, *_ = np.linalg.lstsq(basis * w[:, None], g_fit * w, rcond=None)
    return SampledPlant(_EMPTY, np.ascontiguousarray(near), np.exp(-rates * ts), weight, n)


def plant_error(tf: FOTF, ts: float, plant: SampledPlant, n: int) -> float:
    """Max |step response of ``plant`` - exact sampled step response| over n samples (m/V)."""
    from pservo.fractional.timeresp import step_response

    u = np.ones(n)
    y = _plant_response(plant, u)
    exact = step_response(tf, ts * np.arange(n))
    return float(np.max(np.abs(y - exact)))


def _plant_response(plant: SampledPlant, u: np.ndarray) -> np.ndarray:
    """Open-loop response to a held input (for :func:`plant_error`): the loop kernel with no controller."""
    y = np.empty_like(u)
    uu = np.empty_like(u)
    p = plant
    _run_loop(p.ss.a, p.ss.b, p.ss.c, p.near, p.decay, p.weight, _EMPTY.a, _EMPTY.b, _EMPTY.c, 0.0,
              _EMPTY.a, _EMPTY.b, _EMPTY.c, 0.0, 0.0, False, np.zeros_like(u), -np.inf, np.inf, y, uu, u, 0.0)
    return y


def _series(first: DiscreteSS, second: DiscreteSS) -> DiscreteSS:
    """second(first(u))."""
    n1, n2 = first.order, second.order
    a = np.zeros((n1 + n2, n1 + n2))
    a[:n1, :n1] = first.a
    a[n1:, :n1] = np.outer(second.b, first.c)
    a[n1:, n1:] = second.a
    b = np.r_[first.b, second.b * first.d]
    c = np.r_[second.d * first.c, second.c]
    return DiscreteSS(np.ascontiguousarray(a), b, c, second.d * first.d)


def _parallel(parts: list[tuple[float, DiscreteSS]]) -> DiscreteSS:
    """sum_i k_i sys_i(u)."""
    n = sum(p.order for _, p in parts)
    a = np.zeros((n, n))
    b, c, d, i = np.zeros(n), np.zeros(n), 0.0, 0
    for k, p in parts:
        j = i + p.order
        a[i:j, i:j], b[i:j], c[i:j] = p.a, p.b, k * p.c
        d += k * p.d
        i = j
    return DiscreteSS(a, b, c, d)


def operator_ss(design) -> DiscreteSS:
    """The state space of H2's discrete operator design (pservo.controllers.realise.OperatorDesign):
    its rational part as a cascade of first-order sections, then the trapezoidal
    accumulator (x+ = x + ts u, y = x + ts/2 u) when it has one."""
    if design.kind != "sections":
        raise BadInput(f"the tuner simulates section realisations only, not {design.kind!r}")
    if design.approx is not None:
        a, b, c, d = design.approx.statespace()
        ss = DiscreteSS(np.asarray(a, float), np.asarray(b, float).reshape(-1), np.asarray(c, float).reshape(-1), float(np.squeeze(d)))
    else:
        ss = DiscreteSS(np.zeros((0, 0)), np.zeros(0), np.zeros(0), float(design.gain))
    if design.integrator:
        ts = design.ts
        ss = _series(ss, DiscreteSS(np.ones((1, 1)), np.array([ts]), np.array([1.0]), ts / 2.0))
    return ss




def controller_ss(params) -> tuple[float, DiscreteSS, DiscreteSS]:
    """(kp, I, D) of a controller (pservo.controllers.ControllerParams): the
    integral terms (negative orders) and the derivative terms (positive orders),
    gains (and the loop redesign's trim) folded in, each as one discrete state
    space, exactly as the real-time controller designs them
    (pservo.controllers.realise.design_operator)."""
    from pservo.controllers.realise import design_operator
    from pservo.controllers.redesign import gain_trim

    g = gain_trim(params)
    terms = [(g * k, a) for k, a in params.power_terms()]
    kp = math.fsum(k for k, a in terms if a == 0.0)
    impl = params.implementation.operators_only()
    ints = [(k, operator_ss(design_operator(a, params.ts, impl))) for k, a in terms if a < 0]
    ders = [(k, operator_ss(design_operator(a, params.ts, impl))) for k, a in terms if a > 0]
    return kp, (_parallel(ints) if ints else _EMPTY), (_parallel(ders) if ders else _EMPTY)


@njit(cache=True, fastmath={"reassoc", "contract"})  # reassociation lets the history sum vectorise
def _run_loop(ap, bp, cp, near, decay, weight, ai, bi, ci, di, ad, bd, cd, dd, kp, on_measurement, r, u_min, u_max,
              y_out, u_out, u_open, quantum):
    """The loop (module doc); returns sum e_n^2. With u_open of the length of r,
    the command is u_open (open loop, for plant_error); else the controller's."""
    npl = ap.shape[0]
    nnear = near.shape[0]
    nt = decay.shape[0]
    ni = ai.shape[0]
    nd = ad.shape[0]
    open_loop = u_open.shape[0] == r.shape[0]
    xp = np.zeros(npl)
    z = np.zeros(nt)
    xi = np.zeros(ni)
    xd = np.zeros(nd)
    tmp_p = np.zeros(npl)
    tmp_i = np.zeros(ni)
    tmp_d = np.zeros(nd)
    yi_held = 0.0
    sq = 0.0
    for n in range(r.shape[0]):
        y = 0.0
        for j in range(npl):
            y += cp[j] * xp[j]
        for m in range(1, min(nnear, n + 1)):
            y += near[m] * u_out[n - m]
        for j in range(nt):
            y += weight[j] * z[j]
        if quantum > 0.0:  # the sensor's resolution (m)
            y = quantum * np.round(y / quantum)
        e = r[n] - y
        y_out[n] = y
        sq += e * e
        if open_loop:
            u = u_open[n]
            v = u
        else:
            yi = di * e
            for j in range(ni):
                yi += ci[j] * xi[j]
            ed = -y if on_measurement else e
            yd = dd * ed
            for j in range(nd):
                yd += cd[j] * xd[j]
            v = kp * e + yi + yd
            hold = (v > u_max and e > 0.0) or (v < u_min and e < 0.0)
            if hold:  # clamping: the integral terms keep their last output and states
                v = kp * e + yd + yi_held
            else:
                yi_held = yi
            u = v
            if u > u_max:
                u = u_max
            elif u < u_min:
                u = u_min
            if not hold:
                for j in range(ni):
                    acc = bi[j] * e
                    for m in range(ni):
                        acc += ai[j, m] * xi[m]
                    tmp_i[j] = acc
                for j in range(ni):
                    xi[j] = tmp_i[j]
            for j in range(nd):
                acc = bd[j] * ed
                for m in range(nd):
                    acc += ad[j, m] * xd[m]
                tmp_d[j] = acc
            for j in range(nd):
                xd[j] = tmp_d[j]
        u_out[n] = u
        for j in range(npl):
            acc = bp[j] * u
            for m in range(npl):
                acc += ap[j, m] * xp[m]
            tmp_p[j] = acc
        for j in range(npl):
            xp[j] = tmp_p[j]
        # tail states: z_j,n+1 = a_j z_j,n + u_{n+1-L}
        k = n + 1 - nnear
        if nt > 0 and k >= 0:
            for j in range(nt):
                z[j] = decay[j] * z[j] + u_out[k]
        if not math.isfinite(y):
            return math.inf
    return sq


@dataclass
class LoopResult:
    y: np.ndarray  #: position relative to the start (m)
    u: np.ndarray  #: valve command relative to centre (V)
    ise: float  #: m^2 s


class Loop:
    """A plant and a valve range: simulate any controller of the family on any reference."""

    def __init__(self, plant: FOTF, ts: float, u_min: float = -5.0, u_max: float = 5.0, quantisation_m: float = 0.0):
        if not (u_min < 0 < u_max):
            raise BadInput(f"the valve range must contain the centre: [{u_min}, {u_max}] V")
        if not (quantisation_m >= 0 and math.isfinite(quantisation_m)):
            raise BadInput(f"the sensor quantisation must be >= 0 m, not {quantisation_m}")
        self.quantisation_m = float(quantisation_m)
        self.plant_tf = plant
        self.ts = float(ts)
        self.u_min, self.u_max = float(u_min), float(u_max)
        self.plant = discretise_plant(plant, ts)
        self._cache: dict = {}

    def simulate(self, controller, reference: np.ndarray) -> LoopResult:
        """The loop from rest on ``reference`` (m, relative to the start position).

        ``controller``: controller parameters (pservo.controllers.ControllerParams),
        a controller with ``.params`` (the real-time one), or :class:`Gains`
        (a PID or FOPID with the default implementation)."""
        if isinstance(controller, Gains):
            params = controller.params(self.ts, self.u_min, self.u_max)
        else:
            params = getattr(controller, "params", controller)
        if abs(params.ts - self.ts) > 1e-12 * self.ts:
            raise BadInput(f"the controller's sample time {params.ts:g} s is not the loop's {self.ts:g} s")
        r = np.ascontiguousarray(reference, dtype=float)
        kp, fi, fd = self._filters(params)
        p = self.plant
        if p.horizon and len(r) > p.horizon:
            self.plant = p = discretise_plant(self.plant_tf, self.ts, 2 * len(r))
        y = np.empty_like(r)
        u = np.empty_like(r)
        lo, hi = max(self.u_min, params.u_min), min(self.u_max, params.u_max)
        sq = _run_loop(p.ss.a, p.ss.b, p.ss.c, p.near, p.decay, p.weight, fi.a, fi.b, fi.c, fi.d, fd.a, fd.b, fd.c, fd.d,
                       kp, params.derivative_on == "measurement", r, lo, hi, y, u, _NO_INPUT, self.quantisation_m)
        return LoopResult(y=y, u=u, ise=float(sq) * self.ts)

    def _filters(self, params):
        key = (tuple(params.power_terms()), params.ts, params.implementation)
        f = self._cache.get(key)
        if f is None:
            f = controller_ss(params)
            if len(self._cache) > 256:
                self._cache.clear()
            self._cache[key] = f
        return f

    def ise(self, controller, reference: np.ndarray) -> float:
        return self.simulate(controller, reference).ise

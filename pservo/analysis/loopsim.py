"""A fast sampled-loop simulator for tuning: plant, PI^lambda D^mu, valve saturation.

The loop of the rig, at the controller's sample time ts:

    y_n = C x_n                       (plant, zero-order-hold discretisation)
    e_n = r_n - y_n
    v_n = Kp e_n + Ki I_n + Kd D_n    (I: s^-lambda, D: s^mu with a roll-off)
    u_n = clip(v_n, u_min, u_max)     (valve, V relative to centre)
    x_{n+1} = A x_n + B u_n

Plant: a rational model is discretised exactly for a held input (matrix
exponential; Van Loan, IEEE TAC 23, 1978). A fractional model is first
replaced by its rational approximation over a band
(:func:`pservo.fractional.approx.approximate_system`); :func:`plant_error`
measures what that costs against the exact sampled step response.

Controller: s^-lambda (0 < lambda < 1) and the fractional part of s^mu are
Oustaloup approximations (:func:`pservo.fractional.approx.oustaloup`, band
``CONTROLLER_BAND``, ``CONTROLLER_STATES`` states); lambda = 1 and integer mu
are exact. The derivative is rolled off by wf / (s + wf), wf = ``ROLL_OFF / ts``.
Each filter is mapped to discrete time by the bilinear (Tustin) transform.
Anti-windup: conditional integration (the integral state is held while the
valve is saturated and the error would drive it further), as in
Astrom and Hagglund, *Advanced PID Control*, ISA 2006, sec. 3.5.

This is the tuner's model of the loop, not the runner's: it is used to search
gains fast (a few ms per 14 s run, compiled with numba). The run on a
``model:`` device with the real-time controller is the reference; the tests
compare the two.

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

#: Band (rad/s) and states of the Oustaloup approximations of s^-lambda and s^mu in the tuner.
CONTROLLER_BAND = (1e-3, 1e3)
CONTROLLER_STATES = 9
#: Derivative roll-off corner wf = ROLL_OFF / ts (rad/s): 1000 rad/s at 1 ms.
ROLL_OFF = 1.0
#: Band (rad/s) of the rational approximation of a fractional plant.
PLANT_BAND = (1e-3, 1e4)


@dataclass(frozen=True)
class Gains:
    """C(s) = kp + ki s^-lam + kd s^mu; lam = mu = 1 is the PID."""

    kp: float
    ki: float
    kd: float
    lam: float = 1.0
    mu: float = 1.0

    def as_tuple(self) -> tuple[float, float, float, float, float]:
        return (self.kp, self.ki, self.kd, self.lam, self.mu)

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

    def freqresp(self, w, ts: float) -> np.ndarray:
        """C (zI - A)^-1 B + D at z = e^{j w ts}, w in rad/s (by linear solves)."""
        w = np.atleast_1d(np.asarray(w, dtype=float))
        eye = np.eye(self.order)
        return np.array([self.c @ np.linalg.solve(np.exp(1j * wk * ts) * eye - self.a, self.b) + self.d for wk in w])


def _zoh(a, b, c, d, ts) -> DiscreteSS:
    n = a.shape[0]
    aug = np.zeros((n + 1, n + 1))
    aug[:n, :n], aug[:n, n:] = a, b.reshape(n, 1)
    e = scipy.linalg.expm(aug * ts)
    return DiscreteSS(np.ascontiguousarray(e[:n, :n]), np.ascontiguousarray(e[:n, n]), np.ascontiguousarray(c.reshape(-1)), float(np.squeeze(d)))


def discretise_plant(tf: FOTF, ts: float) -> DiscreteSS:
    """The plant (valve V -> position m) as a discrete state space for a held input.

    Rational models: exact. Fractional ones: the ZOH discretisation of
    :func:`pservo.fractional.approx.approximate_system` over ``PLANT_BAND``."""
    if not (ts > 0 and math.isfinite(ts)):
        raise BadInput(f"sample time must be positive, not {ts}")
    if not tf.is_strictly_proper:
        raise BadInput(f"the plant {tf} must be strictly proper (no direct feed-through from valve to position)")
    if tf.is_integer_order:
        num, den = tf.num_den_polys()
        a, b, c, d = scipy.signal.tf2ss(num, den)
        return _zoh(a, b, c, d, ts)
    from pservo.fractional.approx import approximate_system

    approx = approximate_system(tf, *PLANT_BAND)
    a, b, c, d = approx.statespace()
    return _zoh(np.asarray(a, float), np.asarray(b, float), np.asarray(c, float), np.asarray(d, float), ts)


def _bilinear_ss(zeros, poles, gain, ts, target: FOTF) -> DiscreteSS:
    """Tustin map of a continuous zpk, realised as a cascade of first-order
    sections (:meth:`RationalApprox.statespace`): a companion form of poles
    clustered near z = 1 would be numerically unstable."""
    from pservo.fractional.approx import RationalApprox

    zd, pd, kd = scipy.signal.bilinear_zpk(zeros, poles, gain, 1.0 / ts)
    if np.iscomplexobj(zd) and np.max(np.abs(np.imag(zd)), initial=0.0) > 0:
        raise BadInput("complex roots in a controller approximation")
    ra = RationalApprox(np.real(zd), np.real(pd), float(np.real(kd)), target, CONTROLLER_BAND[0], CONTROLLER_BAND[1], "tustin", ts=ts)
    a, b, c, d = ra.statespace()
    return DiscreteSS(np.ascontiguousarray(a, dtype=float), np.ascontiguousarray(b.reshape(-1), dtype=float),
                      np.ascontiguousarray(c.reshape(-1), dtype=float), float(np.squeeze(d)))


def _power_roots(a: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Continuous zeros, poles, gain of s^a, |a| < 1 (Oustaloup), or exactly 1 for a = 0."""
    if abs(a) < 1e-9:
        return np.zeros(0), np.zeros(0), 1.0
    from pservo.fractional.approx import oustaloup

    ap = oustaloup(a, *CONTROLLER_BAND, CONTROLLER_STATES)
    return ap.zeros, ap.poles, ap.gain


def integral_filter(lam: float, ts: float) -> DiscreteSS:
    """Discrete s^-lam, 0 < lam <= 1 (lam = 1: the Tustin integrator)."""
    if not (0 < lam <= 1):
        raise BadInput(f"the integral order lambda must be in (0, 1], not {lam}")
    if lam == 1.0:
        return _bilinear_ss(np.zeros(0), np.array([0.0]), 1.0, ts, FOTF.s_power(-1.0))
    z, p, k = _power_roots(-lam)
    return _bilinear_ss(z, p, k, ts, FOTF.s_power(-lam))


def derivative_filter(mu: float, ts: float) -> DiscreteSS:
    """Discrete s^mu wf/(s + wf), 0 <= mu < 2, wf = ROLL_OFF / ts."""
    if not (0 <= mu < 2):
        raise BadInput(f"the derivative order mu must be in [0, 2), not {mu}")
    whole = int(math.floor(mu))
    frac = mu - whole
    if frac > 0.5 and whole == 0:  # s^0.8 = s * s^-0.2: keeps |fraction| <= 1/2
        whole, frac = 1, frac - 1.0
    z, p, k = _power_roots(frac)
    wf = ROLL_OFF / ts
    zeros = np.r_[z, np.zeros(whole)]
    poles = np.r_[p, -wf]
    target = FOTF.s_power(mu) * FOTF(((wf, 0.0),), ((1.0, 1.0), (wf, 0.0)))
    return _bilinear_ss(zeros, poles, k * wf, ts, target)


@njit(cache=True, fastmath=False)
def _run_loop(ap, bp, cp, ai, bi, ci, di, ad, bd, cd, dd, kp, ki, kd, r, u_min, u_max, y_out, u_out):
    npl = ap.shape[0]
    ni = ai.shape[0]
    nd = ad.shape[0]
    xp = np.zeros(npl)
    xi = np.zeros(ni)
    xd = np.zeros(nd)
    tmp_p = np.zeros(npl)
    tmp_i = np.zeros(ni)
    tmp_d = np.zeros(nd)
    sq = 0.0
    for n in range(r.shape[0]):
        y = 0.0
        for j in range(npl):
            y += cp[j] * xp[j]
        e = r[n] - y
        yi = di * e
        for j in range(ni):
            yi += ci[j] * xi[j]
        yd = dd * e
        for j in range(nd):
            yd += cd[j] * xd[j]
        v = kp * e + ki * yi + kd * yd
        u = v
        if u > u_max:
            u = u_max
        elif u < u_min:
            u = u_min
        sq += e * e
        y_out[n] = y
        u_out[n] = u
        if not ((v > u_max and e > 0.0) or (v < u_min and e < 0.0)):
            for j in range(ni):
                acc = bi[j] * e
                for m in range(ni):
                    acc += ai[j, m] * xi[m]
                tmp_i[j] = acc
            for j in range(ni):
                xi[j] = tmp_i[j]
        for j in range(nd):
            acc = bd[j] * e
            for m in range(nd):
                acc += ad[j, m] * xd[m]
            tmp_d[j] = acc
        for j in range(nd):
            xd[j] = tmp_d[j]
        for j in range(npl):
            acc = bp[j] * u
            for m in range(npl):
                acc += ap[j, m] * xp[m]
            tmp_p[j] = acc
        for j in range(npl):
            xp[j] = tmp_p[j]
    if not math.isfinite(sq):
        return math.inf
    return sq


@dataclass
class LoopResult:
    y: np.ndarray  #: position relative to the start (m)
    u: np.ndarray  #: valve command relative to centre (V)
    ise: float  #: m^2 s


class Loop:
    """A plant and a valve range: simulate any controller of the family on any reference."""

    def __init__(self, plant: FOTF, ts: float, u_min: float = -5.0, u_max: float = 5.0):
        if not (u_min < 0 < u_max):
            raise BadInput(f"the valve range must contain the centre: [{u_min}, {u_max}] V")
        self.plant_tf = plant
        self.ts = float(ts)
        self.u_min, self.u_max = float(u_min), float(u_max)
        self.plant = discretise_plant(plant, ts)
        self._cache: dict = {}

    def _filters(self, lam: float, mu: float):
        key = (round(lam, 12), round(mu, 12))
        f = self._cache.get(key)
        if f is None:
            f = (integral_filter(lam, self.ts), derivative_filter(mu, self.ts))
            if len(self._cache) > 256:
                self._cache.clear()
            self._cache[key] = f
        return f

    def simulate(self, gains: Gains, reference: np.ndarray) -> LoopResult:
        """The loop from rest on ``reference`` (m, relative to the start position)."""
        r = np.ascontiguousarray(reference, dtype=float)
        fi, fd = self._filters(gains.lam, gains.mu)
        p = self.plant
        y = np.empty_like(r)
        u = np.empty_like(r)
        sq = _run_loop(p.a, p.b, p.c, fi.a, fi.b, fi.c, fi.d, fd.a, fd.b, fd.c, fd.d,
                       gains.kp, gains.ki, gains.kd, r, self.u_min, self.u_max, y, u)
        return LoopResult(y=y, u=u, ise=float(sq) * self.ts)

    def ise(self, gains: Gains, reference: np.ndarray) -> float:
        return self.simulate(gains, reference).ise

"""Time responses of linear fractional-order systems by numerical Laplace inversion.

Method
------
The response y(t) = L^-1{F}(t), F(s) = H(s) (impulse), H(s)/s (step) or
H(s)/s^2 (ramp), is the Bromwich integral deformed onto the optimised
Talbot-type contour of Weideman & Trefethen (Trefethen, Weideman & Schmelzer,
"Talbot quadratures and rational approximations", BIT 46 (2006) 653-670):

    s(theta) = (N/t) (-0.6122 + 0.5017 theta cot(0.6407 theta) + 0.2645 i theta),
    theta in (-pi, pi),  midpoint rule with N nodes,

whose error decays like 3.89^-N when F is analytic off the negative real axis
while rounding grows like eps exp(0.171 N); measured here on s^-0.5, 1/(s+1)
and 1/(s^0.5+1): 1e-8 at N = 16, 2e-13 at N = 24, 2e-15 at N = 28 (the
optimum), 1e-13 at N = 32 and 1e-11 at N = 64, so N = 28.  By conjugate
symmetry only the N/2 = 14 nodes with theta > 0 are evaluated.  Because
s = (N/t) zeta_k, every power s^a is (N/t)^a zeta_k^a: an outer product of two
vectors, so a response over 14 000 instants costs a few milliseconds.

Why this contour and not a plain fixed-Talbot or hyperbola: it has the best
convergence rate of the three (W-T 2006) and it stays on the principal sheet
(|arg s| < 2.6 rad) where s^a is the principal power. Its weakness, shared by
all contours scaled like N/t, is that poles off the negative real axis (the
lightly damped poles of a closed loop, the poles of 1/(s^a+1) with 1 < a < 2 at
arg s = +-pi/a, any unstable pole) can lie outside it at large t.  They are
therefore located on the principal sheet (:mod:`pservo.fractional.stability`:
Newton in log s, checked by the argument principle), and their principal
parts r_p/(s - p) are subtracted from F before the inversion and added back
exactly as r_p e^(p t), r_p = N(p) / (p^k D'(p)); a multiple pole of order m
has its m Laurent coefficients subtracted and c_j t^(j-1) e^(p t) / (j-1)!
added (:func:`_principal_parts`).  What is left is analytic off the negative
real axis, the case the contour is optimal for.  A node that falls within 2 %
of |p| of a subtracted pole would lose digits to cancellation; for those
instants the contour is scaled by 1.1 or 1.21 (whichever keeps the nodes
further away).  Poles within 0.05 rad of the cut, and poles so small that
|p| t < 0.05 N for every requested t (deep inside the contour, whose
residues grow like 1/|p| and would only cancel), are left to the contour,
which encloses them.  t = 0 is the initial-value theorem,
y(0+) = lim s F(s), s -> +inf.

Measured accuracy (tests/test_timeresp.py, bench/fo_accuracy.py), against
independent references: on the uniform grid [0, 5] s, dt = 1e-3, the step of
1/(s^a+1), a in {0.3, 0.5, 0.8, 1.2, 1.5, 1.8}: max abs error <= 5e-14
(Mittag-Leffler series in mpmath); the paper's loop H_FO C_FO / (1 + H_FO C_FO)
on [0, 1.4] s: <= 5e-14 (mpmath de Hoog at 25 digits); 25 random FOPID loops
on H_FO at 0.02, 0.3, 2 s: <= 2e-14 (mpmath Talbot, 40 digits, 300 terms); a
loop with poles at -0.04 +- 40.5j to 6 s: agrees with the Bromwich integral by
QUADPACK (1e-7, its own accuracy); repeated poles (1/(s+1)^3, 1/(s^2+1)^2,
1/(s^2.4+1)^2): <= 1e-12 relative.  ZOH responses are exact sums of delayed
steps, evaluated by FFT convolution (adds ~1e-15 * sum|u| * max|step| of
rounding).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.signal import fftconvolve

from pservo.errors import BadInput
from pservo.fractional.fotf import FOTF, Terms
from pservo.fractional.stability import denominator_poles

#: Number of contour nodes (the midpoint rule uses N/2 of them by symmetry).
TALBOT_NODES = 28
#: Instants inverted per block (bounds the memory of the node grid).
_BLOCK = 8192
#: A node closer than this to a subtracted pole (relative to |pole|) moves.
CLEARANCE = 0.02
_SIGMAS = (1.1, 1.21)
#: Poles with |p| t_max below this times N are left to the contour.
DEEP_INSIDE = 0.05

_KINDS = {"impulse": 0, "step": 1, "ramp": 2}


def _contour(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Nodes zeta_k (theta_k > 0) and the derivatives zeta'(theta_k) of the contour."""
    theta = -math.pi + (np.arange(n // 2, n) + 0.5) * 2 * math.pi / n
    a, b, c, d = 0.6122, 0.5017, 0.6407, 0.2645
    zeta = -a + b * theta / np.tan(c * theta) + 1j * d * theta
    dzeta = b / np.tan(c * theta) - b * c * theta / np.sin(c * theta) ** 2 + 1j * d
    return zeta, dzeta


def _powers_sum(terms: Terms, scale: np.ndarray, zeta: np.ndarray) -> np.ndarray:
    """sum_k c_k (scale zeta)^e_k on the grid scale[:, None] * zeta[None, :] (principal branch)."""
    out = np.zeros((len(scale), len(zeta)), dtype=complex)
    for coef, expo in terms:
        out += np.multiply.outer(coef * scale**expo, zeta**expo)
    return out


def _eval_terms(terms: Terms, s: np.ndarray) -> np.ndarray:
    out = np.zeros(np.shape(s), dtype=complex)
    for coef, expo in terms:
        out = out + coef * np.power(s, expo)
    return out


def _derivative_terms(terms: Terms) -> Terms:
    return tuple((c * e, e - 1.0) for c, e in terms if e != 0.0)


def _derivative(terms: Terms, order: int) -> Terms:
    for _ in range(order):
        terms = _derivative_terms(terms)
    return terms


def _scale(terms: Terms, s: complex) -> float:
    return float(sum(abs(c) * abs(s) ** e for c, e in terms)) or 1.0


def _principal_parts(num: Terms, den: Terms, k: int, p: np.ndarray, integer: bool) -> tuple[list, list]:
    """Poles to subtract and the Laurent coefficients (c_1..c_m) of F = N/(s^k D) at each.

    Simple poles: c_1 = N(p) / (p^k D'(p)).  Roots that a root finder returns
    as a tight cluster (a multiple root splits into ~eps^(1/m) in numpy.roots)
    are merged when they are one multiple root: the centre is polished by
    Newton on D^(m-1) and |D(centre)| <= 1e-12 sum|a_k centre^alpha_k| is
    required; then c_j = (1/2 pi i) closed-integral F(s) (s - c)^(j-1) ds by
    the trapezoidal rule on a circle of 64 points (geometric convergence: the
    circle's radius is at most 0.3 of the distance to any other singularity).
    Otherwise each root keeps its own simple residue."""
    poles, parts = [], []
    groups: list[list[complex]] = []
    for z in p:
        near = [g for g in groups if any(abs(z - x) <= 1e-3 * abs(z) for x in g)]
        merged = [z] + [x for g in near for x in g]
        groups = [g for g in groups if g not in near] + [merged]
    d1 = _derivative_terms(den)
    for group in groups:
        m = len(group)
        centre = complex(np.mean(group))
        if integer and centre.real < 0 and abs(centre.imag) <= 1e-9 * abs(centre):
            continue  # real negative poles of a rational F: what the contour is built for
        if m > 1:
            dm1, dm = _derivative(den, m - 1), _derivative(den, m)
            for _ in range(20):
                step = complex(_eval_terms(dm1, centre) / _eval_terms(dm, centre))
                centre -= step
                if abs(step) <= 1e-15 * abs(centre):
                    break
            if abs(complex(_eval_terms(den, centre))) <= 1e-12 * _scale(den, centre):
                others = [abs(centre - x) for g in groups if g is not group for x in g]
                radius = min(0.3 * min(others, default=math.inf), 0.05 * abs(centre))
                if not integer and abs(np.angle(centre)) > math.pi / 2:
                    radius = min(radius, 0.3 * abs(centre) * math.sin(math.pi - abs(np.angle(centre))))
                theta = 2 * math.pi * np.arange(64) / 64
                ring = radius * np.exp(1j * theta)
                s = centre + ring
                f = _eval_terms(num, s) / (s**k * _eval_terms(den, s))
                poles.append(centre)
                parts.append([complex(np.mean(f * ring**j)) for j in range(1, m + 1)])
                continue
        for z in group:  # simple poles (or a cluster that is not one multiple root)
            for _ in range(3):  # polish: Newton on D
                z = z - complex(_eval_terms(den, z) / _eval_terms(d1, z))
            poles.append(z)
            parts.append([complex(_eval_terms(num, z) / (z**k * _eval_terms(d1, z)))])
    return poles, parts


class _Inverter:
    """Everything about F(s) = H(s)/s^k that does not depend on t."""

    def __init__(self, tf: FOTF, k: int, kind: str):
        if not isinstance(tf, FOTF):
            raise BadInput(f"{kind} response needs an FOTF, not {type(tf).__name__}")
        h = tf.without_negative_powers()
        self.num, self.den, self.k = h.num, h.den, k
        # F(s) ~ (b/a) s^(growth) as s -> inf
        self.growth = -math.inf if not h.num else h.num[0][1] - h.den[0][1] - k
        if self.growth >= 0:
            raise BadInput(
                f"the {kind} response of {tf} contains a Dirac impulse at t = 0 "
                f"(relative degree {tf.relative_degree:g} is too low)"
            )
        self.y0 = self._initial_value(h)
        found = denominator_poles(self.den)
        p = found.values
        integer = all(float(e).is_integer() for _, e in self.den)
        p = p[p != 0]
        self.poles, self.parts = _principal_parts(self.num, self.den, k, p, integer)
        self.zeta, self.dzeta = _contour(TALBOT_NODES)
        self.weights = np.exp(TALBOT_NODES * self.zeta) * self.dzeta

    def _initial_value(self, h: FOTF) -> float:
        if not h.num or self.growth < -1:
            return 0.0
        ratio = h.num[0][0] / h.den[0][0]
        if self.growth == -1:
            return ratio
        return math.copysign(math.inf, ratio)

    def _contour_sum(self, tb: np.ndarray, sigma: float) -> np.ndarray:
        """The quadrature on the contour scaled by mu = sigma N / t, pole parts removed."""
        n = TALBOT_NODES
        scale = sigma * n / tb
        f = _powers_sum(self.num, scale, self.zeta) / _powers_sum(self.den, scale, self.zeta)
        z = np.multiply.outer(scale, self.zeta)
        if self.k:
            f /= z**self.k
        for p, coeffs in self._active:
            for j, c in enumerate(coeffs, start=1):
                f -= c / (z - p) ** j
        weights = self.weights if sigma == 1.0 else np.exp(sigma * n * self.zeta) * self.dzeta
        return (2.0 * sigma / tb) * np.imag(f @ weights)

    def _clearance(self, tb: np.ndarray, sigma: float) -> np.ndarray:
        """Smallest |node - pole| / |pole| per instant (a node next to a subtracted
        pole loses digits to cancellation: eps |c_m| / distance^m)."""
        z = np.multiply.outer(sigma * TALBOT_NODES / tb, self.zeta)
        out = np.full(tb.shape, np.inf)
        for p, _ in self._active:
            out = np.minimum(out, np.min(np.abs(z - p), axis=1) / abs(p))
        return out

    def __call__(self, t: np.ndarray) -> np.ndarray:
        y = np.zeros(t.shape)
        positive = t > 0
        y[t == 0] = self.y0
        tp = t[positive]
        out = np.empty(tp.shape)
        # A pole with |p| t < 0.05 N for every t lies deep inside the contour
        # (which crosses the real axis at 0.171 N/t): the contour accounts for
        # it, and subtracting its (huge, for |p| -> 0) residue would only cancel.
        t_max = float(tp.max()) if len(tp) else 0.0
        self._active = [(p, c) for p, c in zip(self.poles, self.parts) if abs(p) * t_max >= DEEP_INSIDE * TALBOT_NODES]
        for start in range(0, len(tp), _BLOCK):
            tb = tp[start : start + _BLOCK]
            block = self._contour_sum(tb, 1.0)
            if self._active:
                near = self._clearance(tb, 1.0) < CLEARANCE
                if np.any(near):  # move the nodes: the same contour scaled by 1.1 or 1.21
                    tn = tb[near]
                    best = np.argmax([self._clearance(tn, sg) for sg in _SIGMAS], axis=0)
                    values = np.array([self._contour_sum(tn, sg) for sg in _SIGMAS])
                    block[near] = values[best, np.arange(len(tn))]
            out[start : start + _BLOCK] = block
        with np.errstate(over="ignore", invalid="ignore"):  # an unstable pole may overflow: inf is the answer
            for p, coeffs in self._active:
                # L^-1{c_j / (s - p)^j} = c_j t^(j-1) e^(p t) / (j-1)!
                poly = sum(c * tp ** (j - 1) / math.factorial(j - 1) for j, c in enumerate(coeffs, start=1))
                out += np.real(poly * np.exp(p * tp))
        y[positive] = out
        return y


def _times(t) -> np.ndarray:
    t = np.asarray(t, dtype=float)
    if t.ndim > 1:
        raise BadInput("times must be a scalar or a 1-D array (s)")
    if not np.all(np.isfinite(t)):
        raise BadInput("times must be finite (s)")
    return t


def response(tf: FOTF, t, kind: str = "step") -> np.ndarray:
    """Response of ``tf`` at times ``t`` (s) to a unit ``kind`` input:
    ``"impulse"`` (delta), ``"step"`` (1 for t >= 0) or ``"ramp"`` (t for t >= 0).

    Zero initial conditions; y(t < 0) = 0; y(0) by the initial-value theorem
    (``inf`` where the response is singular at 0+, e.g. the impulse response
    of 1/(s^0.5+1)).  Method and accuracy: module docstring.  Raises
    :class:`BadInput` for an unknown kind or a response with a Dirac impulse
    at t = 0 (relative degree too low)."""
    if kind not in _KINDS:
        raise BadInput(f"unknown input {kind!r} (expected one of: {', '.join(_KINDS)})")
    t = _times(t)
    delay = tf.delay if isinstance(tf, FOTF) else 0.0
    if delay < 0:
        raise BadInput(f"{tf} is not causal: its dead time {delay:g} s is negative (a prediction)")
    tt = np.atleast_1d(t)
    if delay:  # exp(-T s): the delay-free response shifted by T, exactly (0 before T)
        tf, tt = tf.without_delay(), tt - delay
    y = np.zeros(tt.shape)
    on = tt >= 0
    y[on] = _Inverter(tf, _KINDS[kind], kind)(tt[on])
    return y if t.ndim else y.reshape(())


def step_response(tf: FOTF, t) -> np.ndarray:
    """Unit-step response at times ``t`` (s); see :func:`response`."""
    return response(tf, t, "step")


def impulse_response(tf: FOTF, t) -> np.ndarray:
    """Unit-impulse response at times ``t`` (s); see :func:`response`."""
    return response(tf, t, "impulse")


def ramp_response(tf: FOTF, t) -> np.ndarray:
    """Unit-ramp (slope 1 per s) response at times ``t`` (s); see :func:`response`."""
    return response(tf, t, "ramp")


def zoh_pulse_response(tf: FOTF, n: int, dt: float) -> np.ndarray:
    """g[m] = S(m dt) - S((m-1) dt), g[0] = S(0), S the step response, m = 0..n-1:
    the output at t = m dt to a unit input held on [0, dt).

    Each g[m] carries the absolute error of S (~1e-14 max|S|): for an
    integrating plant whose S grows to 32 (the paper's H over 14 s), about
    1e-11 relative to g.  (Integrating the impulse response over each interval
    by Gauss-Legendre keeps g to 1e-13 relative but costs 9 times as much; the
    loop outputs did not change measurably.)"""
    if not (isinstance(n, (int, np.integer)) and n >= 0):
        raise BadInput(f"number of samples must be a non-negative integer, not {n!r}")
    if not (math.isfinite(dt) and dt > 0):
        raise BadInput(f"sample time dt must be > 0 (s), not {dt!r}")
    if isinstance(tf, FOTF) and tf.relative_degree < 0:
        raise BadInput(f"the ZOH response of {tf} is not defined: it is improper (relative degree {tf.relative_degree:g})")
    s = step_response(tf, dt * np.arange(n))
    return np.diff(s, prepend=0.0)


def zoh_response(tf: FOTF, u, dt: float) -> np.ndarray:
    """Output at t = k dt, k = 0..len(u)-1, to the input u[k] held on [k dt, (k+1) dt).

    Exact as a sum of delayed steps: y[k] = sum_j u[j] g[k-j] with the pulse
    response g of :func:`zoh_pulse_response` (the step response from the
    Laplace inversion above), summed by FFT convolution (scipy.signal.fftconvolve).
    ``tf`` must be proper; y[k] includes u[k] times H(inf) (direct feedthrough)."""
    u = np.asarray(u, dtype=float)
    if u.ndim != 1:
        raise BadInput("ZOH input must be a 1-D array of samples")
    if not np.all(np.isfinite(u)):
        raise BadInput("ZOH input samples must be finite")
    if len(u) == 0:
        return np.zeros(0)
    g = zoh_pulse_response(tf, len(u), float(dt))
    return fftconvolve(u, g)[: len(u)]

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
arg s = +-pi/a, any unstable pole) can lie outside it, or close to it, at some
t.  They are therefore located on the principal sheet
(:mod:`pservo.fractional.stability`: Newton in log s, multiple zeros grouped
and counted by the argument principle) and subtracted before the inversion.

Poles are subtracted by clusters (:func:`_clusters`): poles closer than 5 % of
their distance to the branch cut form one cluster (a multiple pole is a
cluster of coincident poles; a root finder splits it into a tight cluster).
Each cluster's principal part is its Laurent (multipole) expansion about the
centre c, sum_j c_j (s - c)^-j, whose coefficients
c_j = (1/2 pi i) closed-integral F(s) (s - c)^(j-1) ds come from the
trapezoidal rule on a circle of radius D/3 (D: distance to every other
singularity), with 64 and 128 nodes: geometric convergence 3^-M, and F is
evaluated far from the cluster, where it is well conditioned.  This never
forms the huge, cancelling residues of nearly equal poles (1e5 at a
separation of 1e-5), which is what made clustered and repeated poles fail.  The
expansion is exact for a multiple pole (m terms) and converges like
(spread / |s - c|)^j for a cluster; coefficients below rounding are dropped.
Its inverse, sum_j c_j t^(j-1) e^(c t) / (j-1)!, is added back exactly.  A
cluster is subtracted at the instants with |c| t >= 0.2 (deeper inside the
contour it is part of what the contour integrates; subtracting it there would
only cancel).  t = 0 is the initial-value theorem, y(0+) = lim s F(s).

Error estimate (checked for every value): the contour sum with N = 28 and
with N = 32 nodes (same subtraction), |y_28 - y_32|; plus the bound of the
Laurent coefficients (difference of the 64- and 128-node circle rules plus
their rounding level) propagated through t^(j-1) e^(Re c t) / (j-1)!.  Where
the estimate exceeds TARGET = 1e-12 max(1, |y|) the contour is rescaled
(sigma = 1.1, 1.21, 0.9, 0.8, 1.35: the nodes move away from a nearby
singularity) and the best estimate kept; if it still exceeds
TOLERANCE = 1e-10 max(1, |y|), the response is refused (RunFailed, one line):
never a number outside its tolerance.  NaN is never returned (an overflow is
refused); +-inf stands for an unstable response beyond the float range.

Measured accuracy (tests/test_timeresp.py, tests/test_timeresp_hard.py,
bench/fo_accuracy.py), against independent references: on the uniform grid
[0, 5] s, dt = 1e-3, the step of 1/(s^a+1), a in {0.3, 0.5, 0.8, 1.2, 1.5,
1.8}: max abs error <= 5e-14 (Mittag-Leffler series in mpmath); repeated
poles 1/(s^a+1)^g, a in {1.5, 1.8, 1.9}, g in {2, 3}: <= 1.3e-14 (Prabhakar
series, 60 digits; before: 2.4e8 off, or refused); clustered poles
1/((s^1.5+1)(s^1.5+1+e)), e = 1e-3, 1e-4, 1e-5: <= 1.3e-14 (before: 1e-5,
1.5e-2, 1.05); unstable 1/(s^a-1) with |p| t_max in [1, 1.39]: <= 3e-13
relative (before: 6.6e-8); the paper's loop H_FO C_FO / (1 + H_FO C_FO) on
[0, 1.4] s: <= 5e-14 (mpmath de Hoog at 25 digits); 25 random FOPID loops on
H_FO: <= 2e-14 (mpmath Talbot, 40 digits); a loop with poles at
-0.04 +- 40.5j to 6 s: agrees with the Bromwich integral by QUADPACK (1e-7,
its own accuracy).  A dead time exp(-T s) is an exact shift: y(t) = y_0(t - T).
ZOH responses are exact sums of delayed steps, evaluated by FFT convolution
(adds ~1e-15 * sum|u| * max|step| of rounding).  docs/fractional.md has the
whole account.
"""

from __future__ import annotations

import math

import numpy as np

from pservo.errors import BadInput, RunFailed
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
DEEP_INSIDE = 0.2 / 28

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


#: Nodes of the circle quadrature of a cluster's Laurent coefficients; the
#: check uses twice as many.
RING_NODES = 64
#: Laurent coefficients computed per cluster (those below rounding are dropped).
MAX_LAURENT = 24
#: The error estimate of every value must be below TOLERANCE * max(1, |y|)
#: (else the response is refused); the methods are changed while it is above
#: TARGET * max(1, |y|).
TOLERANCE = 1e-10
TARGET = 1e-12
#: Second node count of the contour: the estimate is |y(N) - y(N2)|.
CHECK_NODES = 32
#: Contour scales tried, in order, where the estimate is above the tolerance.
RETRY_SIGMAS = (1.1, 1.21, 0.9, 0.8, 1.35)
_EPS = np.finfo(float).eps
#: Poles closer than this fraction of their distance to the cut are one cluster.
LINK = 0.05


class _Cluster:
    """Poles close together (or one pole, simple or multiple) as one principal
    part sum_j c_j (s - c)^-j about their centre c: a Laurent (multipole)
    expansion that is exact for a multiple pole and converges geometrically
    (ratio spread / |s - c|) for a cluster, without the huge, cancelling
    residues of the individual poles.  Its inverse is
    sum_j c_j t^(j-1) e^(c t) / (j-1)!."""

    def __init__(self, centre: complex, coeffs: np.ndarray, errors: np.ndarray, spread: float, rho: float, count: int,
                 paired: bool):
        self.centre, self.coeffs, self.errors = centre, coeffs, errors
        self.spread, self.rho, self.count = spread, rho, count
        self.paired = paired  #: the conjugate cluster is included (2 Re of the terms)

    def time_terms(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(value, error bound) of the inverse at t (real part; the conjugate cluster adds its own)."""
        c = self.centre
        j = np.arange(len(self.coeffs))
        lg = np.array([math.lgamma(x + 1.0) for x in j])
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            logt = np.log(np.where(t > 0, t, 1.0))
            powers = np.exp(np.multiply.outer(logt, j) - lg)  # t^(j-1)/(j-1)!
            powers[t <= 0, 1:] = 0.0
            growth = np.exp(c.real * t)
            # (sums, not matrix products: no BLAS threads in this hot path)
            value = np.real((powers * self.coeffs).sum(axis=1) * np.exp(c * t))
            bound = (powers * (self.errors + 8 * _EPS * np.abs(self.coeffs))).sum(axis=1) * growth
        if self.paired:
            return 2 * value, 2 * bound
        return value, bound


def _singular_distance(z: complex, fractional: bool, origin: bool) -> float:
    """Distance from z to the branch cut (-inf, 0] (fractional) or to s = 0 (a pole there)."""
    if fractional:
        return abs(z) if z.real >= 0 else abs(z.imag)
    return abs(z) if origin else math.inf


def _clusters(num: Terms, den: Terms, k: int, p: np.ndarray, integer: bool) -> list[_Cluster]:
    """The poles to subtract, grouped so that each group's circle is well
    separated: poles closer than LINK times their distance to the branch cut
    (or to s = 0) are one group (single linkage); D is the distance from a
    group's centre to every other singularity (poles, the cut, s = 0).  The circle radius is rho = D / 3 (while the spread
    is below D / 9; else sqrt(spread D)), so the trapezoidal rule on it
    converges like 3^-M; the coefficients from M and 2M nodes give the error
    estimate."""
    fractional = not integer
    origin = k > 0 or bool(np.any(p == 0))
    points = [complex(z) for z in p if z != 0]
    skip = [integer and z.real < 0 and abs(z.imag) <= 1e-9 * abs(z) for z in points]
    groups: list[list[int]] = [[i] for i in range(len(points))]

    def stats(g):
        """(centre, spread, (distance, index) of the nearest other group, distance to the cut)."""
        c = complex(np.mean([points[i] for i in g]))
        spread = max(abs(points[i] - c) for i in g)
        others = [(abs(points[j] - c), h) for h, og in enumerate(groups) if og is not g for j in og]
        near = min(others, default=(math.inf, None))
        return c, spread, near, _singular_distance(c, fractional, origin)

    # single linkage: poles closer than LINK x (their distance to the cut, or to 0)
    scale = [min(_singular_distance(z, fractional, origin), abs(z)) for z in points]
    parent = list(range(len(points)))

    def root(i: int) -> int:
        while parent[i] != i:
            i = parent[i]
        return i

    for i in range(len(points)):
        for j in range(i + 1, len(points)):
            if abs(points[i] - points[j]) <= LINK * min(scale[i], scale[j]):
                parent[root(i)] = root(j)
    members: dict[int, list[int]] = {}
    for i in range(len(points)):
        members.setdefault(root(i), []).append(i)
    groups = list(members.values())
    out = []
    for g in groups:
        if all(skip[i] for i in g):
            continue  # real negative poles of a rational F: what the contour is built for
        c, spread, (d_pole, _), d_cut = stats(g)
        if c.imag < -1e-12 * abs(c):
            continue  # the conjugate of an upper cluster: added with it
        d = min(d_pole, d_cut, max(abs(c), 1e-300))
        # as large as the separation allows: F is evaluated far from the cluster,
        # where it is well conditioned (near it, 1/D(s) carries eps/|D(s)|^2)
        rho = d / 3 if 9 * spread <= d else math.sqrt(spread * d)
        coeffs, errors = _laurent(num, den, k, c, rho)
        out.append(_Cluster(c, coeffs, errors, spread, rho, len(g), paired=c.imag > 1e-12 * abs(c)))
    return out


def _laurent(num: Terms, den: Terms, k: int, c: complex, rho: float) -> tuple[np.ndarray, np.ndarray]:
    """c_j = (1/2 pi i) closed-integral F(s) (s - c)^(j-1) ds, j = 1..MAX_LAURENT,
    by the trapezoidal rule on |s - c| = rho with M and 2M nodes; returns the 2M
    values with those below rounding dropped, and per coefficient an error bound
    (difference of the two rules plus the rounding level)."""
    results = []
    for m in (RING_NODES, 2 * RING_NODES):
        ring = rho * np.exp(2j * math.pi * np.arange(m) / m)
        s = c + ring
        with np.errstate(all="ignore"):
            f = _eval_terms(num, s) / (s**k * _eval_terms(den, s))
        if not np.all(np.isfinite(f)):
            return np.zeros(1, dtype=complex), np.array([math.inf])
        j = np.arange(1, MAX_LAURENT + 1)
        ring_pow = ring[:, None] ** j[None, :]
        results.append((f @ ring_pow / m, float(np.max(np.abs(f)))))
    (c1, _), (c2, fmax) = results
    noise = 64 * _EPS * fmax * rho ** np.arange(1, MAX_LAURENT + 1)
    keep = np.nonzero(np.abs(c2) > noise)[0]
    n_keep = int(keep[-1]) + 1 if len(keep) else 1
    coeffs = c2[:n_keep].copy()
    errors = np.abs(c1[:n_keep] - c2[:n_keep]) + noise[:n_keep]
    if n_keep == MAX_LAURENT and np.abs(c2[-1]) > 1e3 * noise[-1]:
        errors[-1] = math.inf  # the expansion has not converged: the estimate says so
    return coeffs, errors


class _Inverter:
    """Everything about F(s) = H(s)/s^k that does not depend on t."""

    def __init__(self, tf: FOTF, k: int, kind: str):
        if not isinstance(tf, FOTF):
            raise BadInput(f"{kind} response needs an FOTF, not {type(tf).__name__}")
        self.tf, self.kind = tf, kind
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
        self.clusters = _clusters(self.num, self.den, k, p, integer)
        self._nodes = {n: _contour(n) for n in (TALBOT_NODES, CHECK_NODES)}

    def _initial_value(self, h: FOTF) -> float:
        if not h.num or self.growth < -1:
            return 0.0
        ratio = h.num[0][0] / h.den[0][0]
        if self.growth == -1:
            return ratio
        return math.copysign(math.inf, ratio)

    def _active(self, tb: np.ndarray) -> list[tuple[_Cluster, np.ndarray]]:
        """Clusters subtracted at each instant: those with |c| t >= DEEP_INSIDE * N
        (a pole deep inside the contour is integrated by it; subtracting a
        pole near the origin would only cancel)."""
        return [(cl, abs(cl.centre) * tb >= DEEP_INSIDE * TALBOT_NODES) for cl in self.clusters]

    def _contour_sum(self, tb: np.ndarray, sigma: float, n: int, active) -> np.ndarray:
        """The quadrature on the contour scaled by mu = sigma N / t, subtracted parts removed."""
        zeta, dzeta = self._nodes[n]
        scale = sigma * n / tb
        with np.errstate(all="ignore"):
            f = _powers_sum(self.num, scale, zeta) / _powers_sum(self.den, scale, zeta)
            z = np.multiply.outer(scale, zeta)
            for _ in range(self.k):  # (a complex power of an array is slow: divide k times)
                f /= z
            for cl, on in active:
                if not np.any(on):
                    continue
                every = bool(np.all(on))
                zs = z if every else z[on]
                part = np.zeros(zs.shape, dtype=complex)
                for centre, coeffs in ((cl.centre, cl.coeffs), (cl.centre.conjugate(), cl.coeffs.conjugate()))[: 1 + cl.paired]:
                    inv = 1.0 / (zs - centre)
                    acc = np.full(zs.shape, coeffs[-1], dtype=complex)
                    for c in coeffs[-2::-1]:  # Horner in 1/(s - c)
                        acc = acc * inv + c
                    part += acc * inv
                if every:
                    f -= part
                else:
                    f[on] -= part
            weights = np.exp(sigma * n * zeta) * dzeta
            return (2.0 * sigma / tb) * np.imag((f * weights).sum(axis=1))  # not BLAS: no threads

    def _evaluate(self, tb: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
        """(y, error estimate) at the instants tb for the contour scale sigma."""
        active = self._active(tb)
        y = self._contour_sum(tb, sigma, TALBOT_NODES, active)
        est = np.abs(y - self._contour_sum(tb, sigma, CHECK_NODES, active))
        with np.errstate(over="ignore", invalid="ignore"):
            for cl, on in active:
                if np.any(on):
                    value, bound = cl.time_terms(tb[on])
                    y[on] += value
                    est[on] += bound
        return y, est

    def __call__(self, t: np.ndarray) -> np.ndarray:
        y = np.zeros(t.shape)
        positive = t > 0
        y[t == 0] = self.y0
        tp = t[positive]
        out = np.empty(tp.shape)
        for start in range(0, len(tp), _BLOCK):
            tb = tp[start : start + _BLOCK]
            block, est = self._evaluate(tb, 1.0)
            bad = ~(est <= TARGET * np.maximum(1.0, np.abs(block)))
            for sigma in RETRY_SIGMAS:  # a node too close to a singularity: move the nodes
                if not np.any(bad):
                    break
                yb, eb = self._evaluate(tb[bad], sigma)
                better = eb < est[bad]
                idx = np.nonzero(bad)[0][better]
                block[idx], est[idx] = yb[better], eb[better]
                bad = ~(est <= TARGET * np.maximum(1.0, np.abs(block)))
            bad = ~(est <= TOLERANCE * np.maximum(1.0, np.abs(block)))
            if np.any(bad):
                i = int(np.nonzero(bad)[0][0])
                if np.isinf(block[i]) and not np.isnan(block[i]):
                    bad &= ~np.isinf(block)  # an unstable response beyond the float range: inf is the answer
                if np.any(bad):
                    i = int(np.nonzero(bad)[0][0])
                    raise RunFailed(
                        f"the {self.kind} response of {self.tf} cannot be computed to {TOLERANCE:g} "
                        f"at t = {tb[i]:.6g} s (error estimate {est[i]:.2g} for |y| = {abs(block[i]):.3g}); "
                        "the poles are too close to each other or to the branch cut"
                    )
            out[start : start + _BLOCK] = block
        if np.any(np.isnan(out)):
            raise RunFailed(f"the {self.kind} response of {self.tf} is not a number (overflow in its terms)")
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
    from scipy.signal import fftconvolve  # (scipy.signal costs a second to import: only here)

    g = zoh_pulse_response(tf, len(u), float(dt))
    return fftconvolve(u, g)[: len(u)]

"""Poles and stability of fractional-order (FO) transfer functions.

The poles of H(s) = N(s)/D(s), D(s) = sum_k a_k s^alpha_k (real alpha_k), are
the zeros of D on the *principal Riemann sheet* |arg s| < pi, the sheet on
which s^a is the principal power and on which the Laplace transform of the
time response lives.  H is BIBO stable iff D has no zero with |arg s| <= pi/2
(Bonnet & Partington, Int. J. Control 73 (2000) 1249-1258); for commensurate
orders alpha_k = n_k q this is Matignon's theorem (CESA 1996): with
lambda = s^q, stable iff every root of P(lambda) = sum a_k lambda^n_k has
|arg lambda| > q pi/2.

Methods (all on w = log s, so that the principal sheet is the strip
|Im w| < pi and D(e^w) = sum_k a_k exp(alpha_k w) is entire, no branch cut):

* :func:`zero_bounds`: every zero lies in r_lo < |s| < r_hi, where the lowest
  (highest) term dominates the others below r_lo (above r_hi); found by
  bisection on log r (Cauchy-type bound).
* :func:`count_zeros`: the argument principle on the boundary of the w-rectangle
  [log r_lo, log r_hi] x [-phi, phi], sampled until every phase increment is
  below 0.5 rad (so the winding number is exact); phi = pi counts the poles on
  the sheet, phi = pi/2 the unstable ones.  Independent of any root finder.
* :func:`poles`: integer orders: eigenvalues of the companion matrix
  (``numpy.roots``). Other orders: the rectangle is bisected along log |s|
  (argument principle on each half) into pieces at most e^2 wide that hold
  zeros; Newton's method in w runs from a grid of seeds over those pieces
  (vectorised), de-duplicated and checked against the count (denser seeds
  if short).
  Accuracy: relative residual |D(p)| / sum |a_k p^alpha_k| <= 1e-13 for simple
  zeros.  Zeros within 0.05 rad of the negative real axis (a slow, nearly real
  pole of a loop whose low-frequency terms are integer) are not listed: they
  are stable, the counting boundary cannot pass near them, and the inversion
  contour of :mod:`pservo.fractional.timeresp` encloses them anyway.
* :func:`matignon`: the commensurate test, with q found as the largest 1/m,
  m <= 1000, of which every exponent is an integer multiple (to 1e-9).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction

import numpy as np

from pservo.errors import BadInput, RunFailed
from pservo.fractional.fotf import FOTF, Terms

#: Largest commensurate degree handed to a polynomial root finder.
MAX_COMMENSURATE_DEGREE = 200
#: Highest denominator order (spread of exponents) whose poles are located.
MAX_ORDER = 200


def _shifted(terms: Terms) -> tuple[np.ndarray, np.ndarray, float]:
    """(coefficients, exponents - lowest, lowest): sum a_k s^alpha_k = s^lowest * sum a_k s^(alpha_k - lowest)."""
    a = np.array([c for c, _ in terms], dtype=float)
    alpha = np.array([e for _, e in terms], dtype=float)
    low = float(alpha.min())
    return a, alpha - low, low


def zero_bounds(terms: Terms) -> tuple[float, float]:
    """(r_lo, r_hi): every zero s != 0 of sum a_k s^alpha_k has r_lo < |s| < r_hi.

    Below r_lo the lowest-order term exceeds the sum of the moduli of the
    others, above r_hi the highest-order term does (bisection on log r, 200
    halvings: r to 1e-12 relative)."""
    a, alpha, _ = _shifted(terms)
    if len(a) < 2:
        return 1.0, 1.0  # a single term has no zero off the origin
    order = np.argsort(alpha)
    a, alpha = np.abs(a[order]), alpha[order]

    if not np.all(np.isfinite(a)) or not np.all(a > 0):
        raise BadInput("denominator coefficients must be finite")
    a_max = float(a.max())
    a = a / a_max  # scale-free: only ratios of coefficients matter

    def low_dominates(logr: float) -> bool:
        with np.errstate(over="ignore"):
            return a[0] > np.sum(a[1:] * np.exp(alpha[1:] * logr))

    def high_dominates(logr: float) -> bool:
        with np.errstate(over="ignore"):
            return a[-1] > np.sum(a[:-1] * np.exp((alpha[:-1] - alpha[-1]) * logr))

    def boundary(pred, direction: float) -> float:
        """log r where the monotone ``pred`` flips: true on the ``direction`` side."""
        x_false = x_true = 0.0
        # bounded: past |log r| = 750 (|s| beyond 1e325) the poles are out of the float range anyway
        if pred(0.0):
            while pred(x_false) and abs(x_false) <= 750.0:
                x_false -= direction
        else:
            while not pred(x_true) and abs(x_true) <= 750.0:
                x_true += direction
        for _ in range(200):
            mid = 0.5 * (x_true + x_false)
            if pred(mid):
                x_true = mid
            else:
                x_false = mid
        return x_true

    lo = boundary(low_dominates, -1.0)
    hi = boundary(high_dominates, +1.0)
    if not (-700.0 < lo and hi < 700.0):
        raise BadInput(
            f"the poles of a denominator with coefficients {', '.join(f'{c:g}' for c, _ in terms)} lie beyond "
            f"the floating-point range (|s| near 1e{(hi if hi >= 700.0 else lo) / math.log(10):.0f})"
        )
    return math.exp(lo), math.exp(hi)


def _g(a: np.ndarray, alpha: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """g(w) = sum a_k e^(alpha_k w), g'(w) and the scale sum |a_k e^(alpha_k w)|."""
    e = np.exp(np.multiply.outer(w, alpha))
    return e @ a, e @ (a * alpha), np.abs(e) @ np.abs(a)


def _winding(a: np.ndarray, alpha: np.ndarray, u0: float, u1: float, phi: float) -> int:
    """Zeros of g in the w-rectangle [u0, u1] x (-phi, phi), by the argument principle:
    the boundary is sampled until every phase step is below 0.5 rad."""
    corners = np.array([u0 - 1j * phi, u1 - 1j * phi, u1 + 1j * phi, u0 + 1j * phi, u0 - 1j * phi])
    n = 256
    while True:
        path = np.concatenate(
            [np.linspace(corners[i], corners[i + 1], n, endpoint=False) for i in range(4)] + [corners[-1:]]
        )
        g, _, scale = _g(a, alpha, path)
        if np.any(np.abs(g) <= 1e-13 * scale):
            raise RunFailed(f"a pole lies on the boundary of the counting region (|arg s| = {phi:g} or |s| = {math.exp(u0):g}, {math.exp(u1):g})")
        steps = np.angle(g[1:] / g[:-1])
        if np.max(np.abs(steps)) < 0.5:
            return int(round(np.sum(steps) / (2 * math.pi)))
        if n >= 2**16:
            raise RunFailed(f"a pole lies on or near the boundary of the counting region (|arg s| = {phi:g})")
        n *= 4


def _log_range(terms: Terms) -> tuple[float, float]:
    r_lo, r_hi = zero_bounds(terms)
    return math.log(r_lo) - 0.5, math.log(r_hi) + 0.5


def count_zeros(terms: Terms, phi: float = math.pi) -> int:
    """Number of zeros of sum a_k s^alpha_k with 0 < |s| and |arg s| < phi (phi <= pi),
    counted with multiplicity, by the argument principle (see the module docstring).

    A zero on the boundary |arg s| = phi makes the count ambiguous; it raises
    :class:`RunFailed`."""
    a, alpha, _ = _shifted(terms)
    if len(a) < 2:
        return 0
    return _winding(a, alpha, *_log_range(terms), phi)


def _boxes(a, alpha, u0: float, u1: float, phi: float, count: int, width: float = 2.0):
    """Split [u0, u1] (log |s|) by bisection into pieces no wider than ``width``
    that hold zeros, with their counts (argument principle on each piece)."""
    todo, done = [(u0, u1, count)], []
    while todo:
        lo, hi, n = todo.pop()
        if n == 0:
            continue
        if hi - lo <= width:
            done.append((lo, hi, n))
            continue
        for frac in (0.5, 0.43, 0.57, 0.37):  # a split through a zero cannot be counted: move it
            mid = lo + frac * (hi - lo)
            try:
                left = _winding(a, alpha, lo, mid, phi)
                break
            except RunFailed:
                continue
        else:
            done.append((lo, hi, n))
            continue
        todo += [(lo, mid, left), (mid, hi, n - left)]
    return done


def _newton_w(a, alpha, w, iterations=80):
    for _ in range(iterations):
        g, dg, _ = _g(a, alpha, w)
        with np.errstate(all="ignore"):
            step = g / dg
        step = np.where(np.isfinite(step), step, 0.0)
        # damp huge jumps that would leave the region of interest
        big = np.abs(step) > 2.0
        step[big] = step[big] / np.abs(step[big]) * 2.0
        w = w - step
        w = np.where(np.isfinite(w), w, 0.0)
    return w


#: Zeros closer than this (rad) to the negative real axis are not located:
#: they are stable, and enclosed by the Laplace-inversion contour.
CUT_MARGINS = (0.05, 0.07, 0.1)


def _fo_zeros(terms: Terms) -> np.ndarray:
    a, alpha, _ = _shifted(terms)
    if len(a) < 2:
        return np.zeros(0, dtype=complex)
    for margin in CUT_MARGINS:  # the counting boundary must not pass through a zero
        try:
            phi = math.pi - margin
            expected = count_zeros(terms, phi)
            break
        except RunFailed:
            continue
    else:
        raise RunFailed("poles cluster near the negative real axis; cannot count them")
    if expected == 0:
        return np.zeros(0, dtype=complex)
    boxes = _boxes(a, alpha, *_log_range(terms), phi, expected)
    for density in (4, 12, 36):
        seeds = []
        for lo, hi, n_box in boxes:
            uu, vv = np.meshgrid(
                np.linspace(lo, hi, max(6, int((hi - lo) * density))), np.linspace(-phi, phi, max(12, 3 * density, 2 * n_box * density))
            )
            seeds.append((uu + 1j * vv).ravel())
        w = _newton_w(a, alpha, np.concatenate(seeds))
        g, _, scale = _g(a, alpha, w)
        # a multiple zero is attained only to ~eps^(1/m) (Newton converges linearly there):
        # accept a looser residual and group the candidates before counting
        good = (np.abs(g) <= 1e-8 * scale) & (np.abs(w.imag) < phi)
        found = _grouped_with_multiplicity(a, alpha, [complex(z) for z in w[good]])
        if len(found) == expected:
            break
    if len(found) != expected:
        raise RunFailed(
            f"located {len(found)} of the {expected} poles on the principal sheet "
            "(repeated or clustered poles?)"
        )
    return np.exp(np.array(found))


def _derivative_w(a, alpha, w: complex, order: int) -> complex:
    """g^(order)(w) = sum a_k alpha_k^order e^(alpha_k w)."""
    return complex(np.sum(a * alpha**order * np.exp(alpha * w)))


def _winding_circle(a, alpha, z: complex, rho: float) -> int:
    """Zeros of g inside the circle |w - z| = rho (argument principle, phase steps < 0.5 rad)."""
    n = 64
    while True:
        g, _, _ = _g(a, alpha, z + rho * np.exp(2j * math.pi * np.arange(n + 1) / n))
        steps = np.angle(g[1:] / g[:-1])
        if np.max(np.abs(steps)) < 0.5 or n >= 2**14:
            return int(round(np.sum(steps) / (2 * math.pi)))
        n *= 4


def _grouped_with_multiplicity(a, alpha, candidates: list[complex]) -> list[complex]:
    """Zeros in w = log s from Newton's candidates, each repeated by its multiplicity.

    Candidates within 1e-4 (relative) of each other form a group; the winding
    number m of g on a circle around the group (radius: twice the group's
    spread plus 1e-6, at most 0.3 of the gap to the next group) says how many
    zeros it holds.  The group is one zero of multiplicity m if Newton on
    g^(m-1) (of which such a zero is a simple zero) reaches a point where
    |g| <= 1e-13 sum|a_k e^(alpha_k w)|; otherwise, m distinct candidates
    (1e-7 apart) are m simple zeros close together (a cluster)."""
    groups: list[list[complex]] = []
    for z in candidates:
        near = [g for g in groups if any(abs(z - x) <= 1e-4 * max(1.0, abs(x)) for x in g)]
        merged = [z] + [x for g in near for x in g]
        groups = [g for g in groups if all(g is not h for h in near)] + [merged]
    out: list[complex] = []
    centres = [complex(np.mean(g)) for g in groups]
    for i, group in enumerate(groups):
        c = centres[i]
        spread = max(abs(x - c) for x in group)
        gaps = [abs(c - o) for j, o in enumerate(centres) if j != i]
        rho = min([0.01] + [0.3 * gap for gap in gaps])
        rho = min(max(2 * spread + 1e-6 * max(1.0, abs(c)), 1e-9), rho) if rho > 2 * spread else rho
        m = _winding_circle(a, alpha, c, rho)
        if m <= 0:
            continue
        z = c
        if m > 1:
            for _ in range(30):  # a zero of multiplicity m is a simple zero of g^(m-1)
                step = _derivative_w(a, alpha, z, m - 1) / _derivative_w(a, alpha, z, m)
                z -= step
                if abs(step) <= 1e-15 * max(1.0, abs(z)):
                    break
            g_z, _, scale_z = _g(a, alpha, np.array([z]))
            if abs(z - c) <= rho and abs(g_z[0]) <= 1e-13 * scale_z[0]:
                out += [z] * m  # one multiple zero
                continue
        distinct: list[complex] = []
        for x in group:
            if all(abs(x - f) > 1e-7 * max(1.0, abs(f)) for f in distinct):
                distinct.append(x)
        if len(distinct) == m:
            out += distinct  # m simple zeros close together
            continue
        out += [z if abs(z - c) <= rho else c] * m
    return out


@dataclass(frozen=True)
class Poles:
    """Zeros of a denominator on the principal sheet (0 < |s|, |arg s| < pi),
    plus the order ``origin_order`` of the branch point or pole at s = 0."""

    values: np.ndarray
    origin_order: float


def denominator_poles(den: Terms) -> Poles:
    """Zeros of D(s) = sum a_k s^alpha_k on the principal sheet (module docstring)."""
    a, alpha, low = _shifted(den)
    if alpha.max() > MAX_ORDER:
        raise BadInput(f"denominator order {alpha.max():g} is above {MAX_ORDER}: too high to locate its poles")
    if np.all(np.abs(alpha - np.round(alpha)) < 1e-12):
        coeffs = np.zeros(int(round(alpha.max())) + 1)
        for c, e in zip(a, alpha):
            coeffs[-1 - int(round(e))] += c
        values = np.roots(coeffs)
    else:
        values = _fo_zeros(den)
    return Poles(np.asarray(values, dtype=complex), low)


def poles(tf: FOTF) -> np.ndarray:
    """The poles of ``tf`` off the origin: zeros of its denominator on the principal
    sheet, common factors with the numerator not cancelled. A pole or branch
    point at s = 0 (a denominator without a constant term) is not listed; see
    :func:`is_stable`."""
    return denominator_poles(characteristic_terms(tf)).values


def characteristic_terms(tf: FOTF) -> Terms:
    """Denominator of ``tf`` with every exponent >= 0 and a power of s common to
    numerator and denominator cancelled (s/(s(s+1)) is 1/(s+1))."""
    h = tf.without_negative_powers()
    if h.num:
        common = min(min(e for _, e in h.num), min(e for _, e in h.den))
        if common > 0:
            return tuple((c, e - common) for c, e in h.den)
    return h.den


def unstable_pole_count(tf: FOTF) -> int:
    """Zeros of the denominator with |arg s| < pi/2 (argument principle, exact count)."""
    return count_zeros(characteristic_terms(tf), math.pi / 2)


def is_stable(tf: FOTF) -> bool:
    """BIBO stability: no pole with Re s >= 0 on the principal sheet, no pole or
    branch point at s = 0 (e.g. an integrator 1/s or 1/s^0.5).

    Poles are located (:func:`poles`) and the verdict is cross-checked with the
    argument-principle count of the right half-plane; a pole on the imaginary
    axis counts as unstable, and so does one within 1e-3 rad of it when the
    count cannot resolve which side it is on (e.g. 1/(s^1.9999999+1), whose
    damping is 1e-7: marginal in practice)."""
    den = characteristic_terms(tf)
    _, alpha, _ = _shifted(den)
    p = denominator_poles(den)
    if p.origin_order > 1e-12:  # no constant term: a pole or branch point at s = 0
        return False
    in_rhp = np.sum(np.abs(np.angle(p.values)) <= math.pi / 2 + 1e-12)
    if not np.all(np.abs(alpha - np.round(alpha)) < 1e-12):
        if np.any(np.abs(np.abs(np.angle(p.values)) - math.pi / 2) < 1e-9):
            return False
        try:
            counted = count_zeros(den, math.pi / 2)
        except RunFailed:
            if np.any(np.abs(np.abs(np.angle(p.values)) - math.pi / 2) < 1e-3):
                return False  # a pole (all but) on the imaginary axis: marginal at best
            raise
        if counted != in_rhp:
            raise RunFailed(f"stability: {in_rhp} poles located in Re s >= 0 but {counted} counted")
    return bool(in_rhp == 0)


def commensurate_order(exponents, max_denominator: int = 1000) -> float | None:
    """The largest q = 1/m (m <= ``max_denominator``) such that every exponent is
    an integer multiple of q to within 1e-9; None if there is none."""
    for m in range(1, max_denominator + 1):
        if all(abs(e * m - round(e * m)) < 1e-9 * max(1.0, abs(e * m)) for e in exponents):
            # refine: exponents may share a larger common factor k/m
            ints = [int(round(e * m)) for e in exponents]
            g = 0
            for i in ints:
                g = math.gcd(g, abs(i))
            q = Fraction(max(g, 1), m)
            return float(q)
    return None


def matignon(tf: FOTF) -> bool:
    """Matignon's stability test for commensurate orders (module docstring).

    The characteristic function is written as P(lambda), lambda = s^q with
    0 < q <= 1 (q reduced below 1 by an integer factor if needed); stable iff
    every root has |arg lambda| > q pi / 2 and P(0) != 0.  Raises
    :class:`~pservo.errors.BadInput` if the orders are not commensurate with a
    degree <= ``MAX_COMMENSURATE_DEGREE``."""
    den = characteristic_terms(tf)
    a, alpha, _ = _shifted(den)
    q = commensurate_order(alpha)
    if q is None:
        raise BadInput(f"orders of {tf} are not commensurate (with q = 1/m, m <= 1000)")
    if q > 1:
        q = q / math.ceil(q)
    degree = int(round(alpha.max() / q))
    if degree > MAX_COMMENSURATE_DEGREE:
        raise BadInput(f"commensurate degree {degree} of {tf} is too high for Matignon's test")
    coeffs = np.zeros(degree + 1)
    for c, e in zip(a, alpha):
        coeffs[degree - int(round(e / q))] += c
    if coeffs[-1] == 0:
        return False
    lam = np.roots(coeffs)
    return bool(np.all(np.abs(np.angle(lam)) > q * math.pi / 2))

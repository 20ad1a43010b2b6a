"""Loop margins and the Nyquist stability criterion, exact for fractional
orders and dead time (the loop's exact frequency response, never an
approximation of s^a or of exp(-T s)).

For a loop L(s) = N(s)/D(s) exp(-T s) under unity negative feedback:

* gain margin GM = 1/|L(j w_pc)| at a phase crossover w_pc (L(j w) real and
  negative); of several, the one with the smallest |log GM| (as python-control's
  ``stability_margins``);
* phase margin PM = (arg L(j w_gc) mod 360 deg) - 180 deg at a gain crossover
  |L(j w_gc)| = 1; of several, the smallest |PM|;
* maximum sensitivity Ms = max_w 1/|1 + L(j w)| and w_Ms where it peaks
  (1/Ms is python-control's stability margin ``sm``);
* closed-loop bandwidth w_B: the lowest w at which |L/(1+L)| falls 3 dB below
  its value at w -> 0.

Method: L(j w) on a grid of 160 points per decade (denser where a dead time
turns the phase by more than 0.1 rad between points) over a range that
brackets every corner frequency of the terms; each sign change of Im L, of
log|L| and of d|1+L|^2/dw (analytic derivative) is refined by Brent's method
to 1e-15 relative in w.

Stability (:func:`nyquist_count`): the argument principle on the Nyquist
contour: up the imaginary axis from j eps to j Omega (and its mirror), around
s = 0 on a half circle of radius eps to the right (for a pole or branch point
there), closed by the half circle of radius Omega, on which |L| < 1/2 is
checked.  Each piece is sampled until every step of arg(1 + L) is below
0.5 rad, so the winding number is exact; then the closed loop has
Z = P + N zeros of 1 + L in Re s > 0 on the principal sheet, P the open-loop
poles there (:func:`pservo.fractional.stability.unstable_pole_count`) and N
the clockwise encirclements of -1.  With a dead time the characteristic
function D(s) + N(s) exp(-T s) is not a polynomial in any power of s; this
count is the test that holds for it (retarded loops: L strictly proper).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from pservo.errors import BadInput, RunFailed
from pservo.fractional.fotf import FOTF, Terms

#: Grid density of the scan (points per decade).
PER_DECADE = 160


def _eval(terms: Terms, s: np.ndarray) -> np.ndarray:
    out = np.zeros(np.shape(s), dtype=complex)
    for c, e in terms:
        out = out + c * np.power(s, e)
    return out


def _deriv(terms: Terms) -> Terms:
    return tuple((c * e, e - 1.0) for c, e in terms if e != 0.0)


def loop_response(loop: FOTF, w) -> np.ndarray:
    """L(j w), exact (dead time included)."""
    return np.asarray(loop.freqresp(np.asarray(w, dtype=float)))


def _loop_derivative(loop: FOTF, s: np.ndarray) -> np.ndarray:
    """dL/ds at s."""
    n, d = _eval(loop.num, s), _eval(loop.den, s)
    dn, dd = _eval(_deriv(loop.num), s), _eval(_deriv(loop.den), s)
    delay = np.exp(-loop.delay * s) if loop.delay else 1.0
    return ((dn * d - n * dd) / d**2 - loop.delay * n / d) * delay


def _corners(loop: FOTF) -> tuple[float, float]:
    """Lowest and highest corner frequency of the terms (where two terms of the
    numerator or of the denominator have equal magnitude)."""
    out = []
    for terms in (loop.num, loop.den):
        for i, (ci, ei) in enumerate(terms):
            for cj, ej in terms[i + 1 :]:
                if abs(ei - ej) >= 0.1 and ci and cj:  # (nearly equal orders give absurd corners)
                    with np.errstate(all="ignore"):
                        out.append(min(max(abs(ci / cj) ** (1.0 / (ej - ei)), 1e-9), 1e9))
    if loop.delay:
        out.append(1.0 / loop.delay)
    out = [x for x in out if math.isfinite(x) and x > 0]
    if not out:
        out = [1.0]
    return min(out), max(out)


def _magnitude_edge(loop: FOTF, level: float) -> float:
    """An w beyond which |L(j w)| < level for every larger w (|L| does not depend
    on the dead time; checked on a dense log grid up to 1e6 times further)."""
    lo, hi = _corners(loop)
    w = np.logspace(math.log10(lo) - 8, math.log10(hi) + 8, 4000)
    mag = np.abs(loop.without_delay().freqresp(w))
    above = np.nonzero(~(mag < level))[0]
    if not len(above):
        return float(w[0])
    if above[-1] == len(w) - 1:
        raise BadInput(f"|L(jw)| of {loop} does not fall below {level:g} at high frequency (improper or biproper loop)")
    return float(w[above[-1] + 1])


def _grid(loop: FOTF) -> np.ndarray:
    lo, hi = _corners(loop)
    w_lo = lo * 1e-4
    w_hi = max(hi * 1e2, 10 * _magnitude_edge(loop, 1e-3))
    for _ in range(30):
        low = abs(loop_response(loop, [w_lo])[0])
        if low > 1e4 or w_lo < 1e-15:
            break
        if low < 1e-4 and w_lo < lo * 1e-6:  # a loop with a zero at 0: nothing below
            break
        w_lo /= 10
    n = max(200, int(PER_DECADE * math.log10(w_hi / w_lo)))
    w = np.logspace(math.log10(w_lo), math.log10(w_hi), n)
    if loop.delay:  # the phase -wT: at most 0.1 rad per step
        coarse = np.nonzero(np.diff(w) * loop.delay > 0.1)[0]
        if len(coarse):
            top = min(w_hi, w[coarse[0]] + 2e6 * 0.1 / loop.delay)  # (beyond: |L| < 1e-3, margins far away)
            w = np.union1d(w, np.arange(w[coarse[0]], top, 0.1 / loop.delay))
    return w


def _refine(fn, a: float, b: float) -> float:
    """A zero of fn in [a, b] (fn changes sign) by Brent's method on log w."""
    from scipy.optimize import brentq

    return math.exp(brentq(lambda x: fn(math.exp(x)), math.log(a), math.log(b), xtol=1e-15, rtol=1e-15, maxiter=200))


@dataclass(frozen=True)
class Margins:
    gain_margin: float  #: GM (ratio; inf if the phase never crosses -180 deg)
    gain_margin_db: float
    phase_crossover: float  #: w_pc (rad/s; nan if none)
    phase_margin_deg: float  #: PM (deg; inf if |L| never crosses 1)
    gain_crossover: float  #: w_gc (rad/s; nan if none)
    ms: float  #: max |S(jw)| = 1 / min |1 + L(jw)|
    ms_frequency: float  #: where it peaks (rad/s)
    bandwidth: float  #: closed-loop -3 dB frequency (rad/s; nan if none)
    closed_loop_rhp_poles: int  #: Z = P + N (Nyquist)
    open_loop_rhp_poles: int  #: P
    delay: float  #: the loop's dead time (s)

    @property
    def stable(self) -> bool:
        return self.closed_loop_rhp_poles == 0

    def as_dict(self) -> dict:
        out = asdict(self)
        out["closed_loop_stable"] = self.stable
        return out


def margins(loop: FOTF) -> Margins:
    """Margins, Ms, bandwidth and the Nyquist verdict of the loop ``loop`` (module docstring)."""
    if not isinstance(loop, FOTF) or not loop.num:
        raise BadInput("margins need a non-zero loop transfer function")
    if loop.delay < 0:
        raise BadInput(f"the loop {loop} is not causal (negative dead time)")
    if loop.relative_degree < 0:
        raise BadInput(f"the loop {loop} is improper (relative degree {loop.relative_degree:g}): no margins")
    w = _grid(loop)
    h = loop_response(loop, w)
    if not np.all(np.isfinite(h)):
        raise BadInput(f"the loop {loop} has a pole on the imaginary axis (at w = {w[~np.isfinite(h)][0]:g} rad/s)")

    def imag_part(x):
        v = loop_response(loop, [x])[0]
        return v.imag / abs(v)

    def log_mag(x):
        return math.log(abs(loop_response(loop, [x])[0]))

    def dsens(x):
        s = np.array([1j * x])
        v = loop_response(loop, [x])[0]
        return float(np.real(np.conj(1.0 + v) * 1j * _loop_derivative(loop, s)[0]))

    # phase crossovers: Im L = 0 with Re L < 0; the smallest |log GM| is wanted, so
    # only the few crossings with |L| nearest 1 are refined (a dead time makes many)
    im = h.imag / np.abs(h)
    pcs = []
    idx = np.nonzero((np.sign(im[:-1]) * np.sign(im[1:]) < 0) & (h[:-1].real < 0))[0]
    idx = idx[np.argsort(np.abs(np.log(np.abs(h[idx]))))][:8]
    for i in idx:
        x = _refine(imag_part, w[i], w[i + 1])
        v = loop_response(loop, [x])[0]
        if v.real < 0:
            pcs.append((x, v))
    # gain crossovers
    lm = np.log(np.abs(h))
    gcs = [_refine(log_mag, w[i], w[i + 1]) for i in np.nonzero(np.sign(lm[:-1]) * np.sign(lm[1:]) < 0)[0]]
    # minima of |1 + L|
    dist = np.abs(1.0 + h)
    ds = np.array([dsens(x) for x in w]) if len(w) < 4000 else None
    cands = []
    if ds is not None:
        minima = np.nonzero((ds[:-1] < 0) & (ds[1:] >= 0))[0]
        for i in minima[np.argsort(dist[minima])][:8]:
            cands.append(_refine(dsens, w[i], w[i + 1]))
    else:
        minima = np.nonzero((dist[1:-1] <= dist[:-2]) & (dist[1:-1] <= dist[2:]))[0] + 1
        for i in minima[np.argsort(dist[minima])][:8]:  # the deepest few (a dead time makes many)
            a, b = w[i - 1], w[i + 1]
            if dsens(a) < 0 < dsens(b):
                cands.append(_refine(dsens, a, b))
            else:
                cands.append(w[i])
    cands += [w[0], w[-1]]
    dvals = [abs(1.0 + loop_response(loop, [x])[0]) for x in cands]
    k = int(np.argmin(dvals))
    ms, w_ms = 1.0 / dvals[k], cands[k]
    if pcs:
        j = int(np.argmin([abs(math.log(1.0 / abs(v))) for _, v in pcs]))
        w_pc, gm = pcs[j][0], 1.0 / abs(pcs[j][1])
    else:
        w_pc, gm = math.nan, math.inf
    if gcs:
        pms = [float(np.remainder(np.degrees(np.angle(loop_response(loop, [x])[0])), 360.0) - 180.0) for x in gcs]
        j = int(np.argmin(np.abs(pms)))
        pm, w_gc = pms[j], gcs[j]
    else:
        pm, w_gc = math.inf, math.nan
    z, p = nyquist_count(loop)
    return Margins(
        gain_margin=gm,
        gain_margin_db=20 * math.log10(gm) if math.isfinite(gm) and gm > 0 else math.inf,
        phase_crossover=w_pc,
        phase_margin_deg=pm,
        gain_crossover=w_gc,
        ms=ms,
        ms_frequency=w_ms,
        bandwidth=_bandwidth(loop, w, h),
        closed_loop_rhp_poles=z,
        open_loop_rhp_poles=p,
        delay=loop.delay,
    )


def _low_frequency_gain(loop: FOTF) -> float:
    """|T(0)| of T = L/(1+L) from the lowest terms of L."""
    (cn, en), (cd, ed) = loop.num[-1], loop.den[-1]
    if en - ed < 0:
        return 1.0
    if en - ed > 0:
        return 0.0
    k = cn / cd
    return abs(k / (1.0 + k))


def _bandwidth(loop: FOTF, w: np.ndarray, h: np.ndarray) -> float:
    t0 = _low_frequency_gain(loop)
    if t0 == 0.0:
        return math.nan
    level = math.log(t0 / math.sqrt(2.0))
    lt = np.log(np.abs(h / (1.0 + h))) - level
    below = np.nonzero(lt < 0)[0]
    if not len(below) or below[0] == 0:
        return math.nan
    i = below[0] - 1

    def fn(x):
        v = loop_response(loop, [x])[0]
        return math.log(abs(v / (1.0 + v))) - level

    return _refine(fn, w[i], w[i + 1])


def _arg_change(f, x0: float, x1: float, n0: int = 64) -> float:
    """Total change of arg f(x) for x from x0 to x1 (log-spaced samples when
    both are positive, else linear), sampled until every step is below 0.5 rad."""
    n = n0
    while True:
        if x0 > 0 and x1 > 0:
            x = np.geomspace(x0, x1, n)
        else:
            x = np.linspace(x0, x1, n)
        v = f(x)
        if not np.all(np.isfinite(v)):
            raise RunFailed("the Nyquist curve is not finite on the contour (a pole on the imaginary axis?)")
        if np.min(np.abs(v)) < 1e-12:
            raise RunFailed("the Nyquist curve passes through -1: the closed loop has a pole on the imaginary axis (marginal)")
        steps = np.angle(v[1:] / v[:-1])
        if np.max(np.abs(steps)) < 0.5:
            return float(np.sum(steps))
        if n >= 2**22:
            raise RunFailed("the Nyquist curve turns too fast to count its encirclements")
        # refine only where needed: split at the worst step
        n *= 4


def nyquist_count(loop: FOTF) -> tuple[int, int]:
    """(Z, P): zeros of 1 + L in Re s > 0 (closed-loop poles) and poles of L there."""
    from pservo.fractional.stability import characteristic_terms, count_zeros

    rational = loop.without_delay()
    den = characteristic_terms(rational)
    low_den = min(e for _, e in den)
    p = count_zeros(den, math.pi / 2) if len(den) > 1 else 0
    if loop.relative_degree <= 0 and loop.delay:
        raise BadInput(f"the loop {loop} with a dead time must be strictly proper for the Nyquist test")
    lo, _ = _corners(loop)
    eps = lo * 1e-7
    # beyond w_top, |L(jw)| < 1/2: 1 + L stays in the disc |z - 1| < 1/2
    w_top = max(_magnitude_edge(loop, 0.5), 10 * eps)

    def arc_max(radius):
        phi = np.linspace(-math.pi / 2, math.pi / 2, 1441)
        return float(np.max(np.abs(loop(radius * np.exp(1j * phi)))))

    big = w_top
    for _ in range(60):
        if arc_max(big) < 0.5:
            break
        big *= 2
    else:
        raise RunFailed(f"|L| does not fall below 1/2 at high frequency: no Nyquist count for {loop}")

    def along_axis(x):
        return 1.0 + loop(1j * np.asarray(x))

    def around_origin(phi):
        return 1.0 + loop(eps * np.exp(1j * np.asarray(phi)))

    # eps -> w_top on the axis (sampled), w_top -> big -> arc -> mirror inside the
    # disc |z - 1| < 1/2, where arg is the principal value: together
    # -2 arg(1 + L(j w_top))
    n0 = max(4096, int(8 * w_top * loop.delay))
    total = 2.0 * _arg_change(along_axis, eps, w_top, n0) - 2.0 * float(np.angle(along_axis(w_top)))
    if low_den > 0 or any(e < 0 for _, e in loop.num):  # a pole or branch point at s = 0: indent to the right
        total += _arg_change(around_origin, -math.pi / 2, math.pi / 2, 256)
    # the contour runs clockwise: total = -2 pi (Z - P)
    z = p - total / (2 * math.pi)
    zi = int(round(z))
    if abs(z - zi) > 0.05:
        raise RunFailed(f"the Nyquist count of {loop} is not an integer ({z:.3f})")
    return zi, p


def closed_loop_stable(loop: FOTF) -> bool:
    """True when 1 + L has no zero in Re s >= 0 (Nyquist; with or without dead time)."""
    z, _ = nyquist_count(loop)
    return z == 0


def nyquist_curve(loop: FOTF, points: int = 2000) -> tuple[np.ndarray, np.ndarray]:
    """(w, L(j w)) over the scanning range, log-spaced (for plots and csv)."""
    lo, hi = _corners(loop)
    w = np.logspace(math.log10(lo * 1e-3), math.log10(hi * 1e3), points)
    return w, loop_response(loop, w)

"""Rational approximations of s^a and of fractional-order systems over a band.

Every approximation here is a :class:`RationalApprox`: real zeros and poles
and a gain (zpk), continuous (``ts is None``, roots in rad/s on the s-plane)
or discrete (``ts`` in s, roots on the z-plane), together with the band it was
designed for and its *measured* worst magnitude error (dB) and phase error
(deg) against the exact response on that band (:data:`ERROR_GRID_POINTS`
log-spaced points, band edges included). It is never expanded into polynomial
coefficients: it is evaluated root by root, realised as a cascade of
first/second-order sections (:meth:`RationalApprox.sos`) or as a cascade state
space (:meth:`RationalApprox.statespace`).

Methods

* :func:`oustaloup` -- Oustaloup's recursive distribution of n real zero/pole
  pairs, geometrically spaced over [w_b, w_h], gain w_h^a. A. Oustaloup,
  F. Levron, B. Mathieu, F. Nanot, "Frequency-band complex noninteger
  differentiator: characterization and synthesis", IEEE Trans. Circuits Syst.
  I 47 (2000) 25-39. Its error is worst at the band edges (half the phase
  there): for s^0.5 over [1e-2, 1e2] with N = 5 (11 states) 1.46 dB and
  22.5 deg.
* :func:`refined_oustaloup` -- Xue, Zhao and Chen's refinement: Oustaloup's
  cascade times the second-order correction
  (d s^2 + b w_h s) / (d (1 - a) s^2 + b w_h s + d a), b = 10, d = 9.
  D. Xue, C. Zhao, Y.Q. Chen, "A modified approximation method of fractional
  order system", Proc. IEEE ICMA 2006, 1043-1048. The published code of two
  MATLAB toolboxes uses the gain (d w_h / b)^a, which leaves a constant
  offset of (d/b)^a, -0.46 dB for a = 0.5; here the gain is *derived*: the
  Oustaloup cascade with gain w_h^a is exact in magnitude at the band centre
  w_c = sqrt(w_b w_h), so the gain is w_h^a / |correction(j w_c)| (about w_h^a,
  the correction being 1 + O(w_c / w_h) there): the error is zero at the
  centre and the same shape as the toolboxes', without their offset.
* :func:`fit_power` -- a least-squares fit of n real zero/pole pairs to
  (jw)^a over the band, continuous or directly in discrete time (z = e^{jwT}),
  started from Oustaloup over a widened band and refined by Levenberg-Marquardt
  (scipy.optimize.least_squares) on the complex log error
  log(H(jw) / (jw)^a), whose real part is the magnitude error (Np) and whose
  imaginary part is the phase error (rad). For s^0.5 on [1e-2, 1e2] with 11
  states it reaches 0.004 dB / 0.015 deg (tests/test_approx.py).
* :func:`tustin` -- maps a continuous approximation to discrete time with the
  bilinear transform, prewarped so that the discrete response equals the
  continuous one exactly at w0 (rad/s).
* :func:`approximate_system` -- a whole FO transfer function over a band:
  vector fitting of its exact response (poles and residues, complex pairs
  allowed), realised as a real block-diagonal state space
  (:class:`PoleResidueApprox`). Measured: the paper's H_FO over
  [0.1, 1000] rad/s within 0.002 dB / 0.02 deg with 8 states; an integer-order
  system is recovered to rounding.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from pservo.errors import BadInput, RunFailed
from pservo.fractional.fotf import FOTF

#: Points of the log-spaced grid on which errors are measured (edges included).
ERROR_GRID_POINTS = 400


def _band_grid(w_low: float, w_high: float, points: int = ERROR_GRID_POINTS) -> np.ndarray:
    return np.logspace(math.log10(w_low), math.log10(w_high), points)


class _BandApprox:
    """What every approximation shares: its errors against the exact target,
    measured on a log grid of its band when it is made (``max_mag_db``,
    ``max_phase_deg``). Subclasses define ``freqresp``, ``poles``, ``target``,
    ``w_low`` and ``w_high``."""

    def _measure_band(self) -> None:
        mag, phase = self.errors(_band_grid(self.w_low, self.w_high))
        object.__setattr__(self, "max_mag_db", float(np.max(np.abs(mag))))
        object.__setattr__(self, "max_phase_deg", float(np.max(np.abs(phase))))

    @property
    def order(self) -> int:
        """Number of states (poles)."""
        return len(self.poles)

    def errors(self, w) -> tuple[np.ndarray, np.ndarray]:
        """Magnitude error (dB) and phase error (deg) against the exact target at w (rad/s)."""
        ratio = self.freqresp(w) / self.target.freqresp(w)
        return 20.0 * np.log10(np.abs(ratio)), np.degrees(np.angle(ratio))


@dataclass(frozen=True)
class RationalApprox(_BandApprox):
    """A real-rooted rational approximation H = gain * prod(x - zeros) / prod(x - poles).

    ``x`` is s (continuous, ``ts is None``) or z (discrete, sample time ``ts`` s).
    Discrete roots are also kept as ``one_minus_zeros`` / ``one_minus_poles``
    (1 - q, 1 - p), computed without cancellation, because roots within 1e-6 of
    z = 1 carry the low-frequency corners.
    """

    zeros: np.ndarray
    poles: np.ndarray
    gain: float
    target: FOTF
    w_low: float
    w_high: float
    method: str
    ts: float | None = None
    one_minus_zeros: np.ndarray | None = None
    one_minus_poles: np.ndarray | None = None
    max_mag_db: float = field(init=False)
    max_phase_deg: float = field(init=False)

    def __post_init__(self):
        object.__setattr__(self, "zeros", np.asarray(self.zeros, dtype=float))
        object.__setattr__(self, "poles", np.asarray(self.poles, dtype=float))
        if self.ts is not None:
            if self.one_minus_zeros is None:
                object.__setattr__(self, "one_minus_zeros", 1.0 - self.zeros)
            if self.one_minus_poles is None:
                object.__setattr__(self, "one_minus_poles", 1.0 - self.poles)
        self._measure_band()

    def freqresp(self, w) -> np.ndarray:
        """H at s = jw (continuous) or z = e^{jw ts} (discrete), w in rad/s; root by root."""
        w = np.asarray(w, dtype=float)
        if self.ts is None:
            s = 1j * w
            h = np.full(w.shape, self.gain, dtype=complex)
            for q in self.zeros:
                h = h * (s - q)
            for p in self.poles:
                h = h / (s - p)
            return h
        # (z - q) = z ((1 - z^-1) + (1 - q) z^-1): the z factors cancel for equal
        # orders; the difference in counts is a pure advance/delay.
        zi = np.exp(-1j * w * self.ts)
        d = 1.0 - zi
        h = np.full(w.shape, self.gain, dtype=complex) * (1.0 / zi) ** (len(self.zeros) - len(self.poles))
        for e in self.one_minus_zeros:
            h = h * (d + e * zi)
        for c in self.one_minus_poles:
            h = h / (d + c * zi)
        return h

    def sos(self) -> np.ndarray:
        """Second-order sections, scipy layout ``[b0, b1, b2, 1, a1, a2]`` per row.

        Roots are paired in order (all are real), each section holds a pair of
        zeros and a pair of poles; the gain goes to the first section.
        Continuous sections are polynomials in s, discrete ones in z^-1.
        """
        nz, npole = len(self.zeros), len(self.poles)
        n_sec = max(1, math.ceil(max(nz, npole) / 2))
        rows = []
        for k in range(n_sec):
            zk = self.zeros[2 * k : 2 * k + 2]
            pk = self.poles[2 * k : 2 * k + 2]
            b = np.poly(zk) if len(zk) else np.array([1.0])
            a = np.poly(pk) if len(pk) else np.array([1.0])
            if self.ts is None:  # s-polynomials: right-align in [x^2, x, 1]
                b = np.r_[np.zeros(3 - len(b)), b]
                a = np.r_[np.zeros(3 - len(a)), a]
            else:  # z^-1 polynomials: left-align
                b = np.r_[b, np.zeros(3 - len(b))]
                a = np.r_[a, np.zeros(3 - len(a))]
            rows.append(np.r_[b, a])
        out = np.array(rows)
        out[0, :3] *= self.gain
        return out

    def statespace(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(A, B, C, D) of the cascade of first-order sections (lower triangular A).

        Needs as many zeros as poles or fewer (proper). Each section
        (x - q)/(x - p) = 1 + (p - q)/(x - p); a missing zero gives 1/(x - p).
        """
        zeros, poles = list(self.zeros), list(self.poles)
        if len(zeros) > len(poles):
            raise ValueError("an improper approximation has no state space")
        n = len(poles)
        A = np.zeros((n, n))
        B = np.zeros((n, 1))
        C = np.zeros((1, n))
        D = np.array([[float(self.gain)]])
        # section i: state x_i, input u_i (output of section i-1 times gain at first)
        # u_{i+1} = c_i x_i + d_i u_i
        sec_c, sec_d = [], []
        for i, p in enumerate(poles):
            if i < len(zeros):
                if self.ts is not None:  # p - q = (1 - q) - (1 - p), without cancellation near z = 1
                    sec_c.append(float(self.one_minus_zeros[i] - self.one_minus_poles[i]))
                else:
                    sec_c.append(p - zeros[i])
                sec_d.append(1.0)
            else:
                sec_c.append(1.0)
                sec_d.append(0.0)
        # input of section i as a row over states plus a feedthrough from u
        row = np.zeros(n)
        feed = float(self.gain)
        for i, p in enumerate(poles):
            A[i, :] += row
            A[i, i] += p
            B[i, 0] = feed
            row = sec_d[i] * row
            row[i] += sec_c[i]
            feed = sec_d[i] * feed
        C[0, :] = row
        D[0, 0] = feed
        return A, B, C, D


# --- checks --------------------------------------------------------------------


def _check_band(w_low: float, w_high: float, ts: float | None = None) -> None:
    if not (math.isfinite(w_low) and math.isfinite(w_high)) or w_low <= 0 or w_high <= w_low:
        raise BadInput(f"approximation band must satisfy 0 < w_low < w_high, got [{w_low}, {w_high}] rad/s")
    if ts is not None:
        if not (math.isfinite(ts) and ts > 0):
            raise BadInput(f"sample time must be positive, got {ts} s")
        nyquist = math.pi / ts
        if w_high >= nyquist:
            raise BadInput(
                f"approximation band top {w_high:g} rad/s is not under the Nyquist frequency {nyquist:g} rad/s (ts = {ts:g} s)"
            )


def _check_order(a: float, lo: float = -1.0, hi: float = 1.0) -> None:
    if not math.isfinite(a) or not (lo < a < hi) or a == 0.0:
        raise BadInput(f"fractional order must be in ({lo:g}, {hi:g}) and non-zero, got {a}")


def _check_states(n: int) -> None:
    if not isinstance(n, (int, np.integer)) or n < 1 or n > 60:
        raise BadInput(f"approximation order (number of states) must be an integer 1..60, got {n!r}")


# --- Oustaloup ----------------------------------------------------------------


def _oustaloup_roots(a: float, w_b: float, w_h: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Corner frequencies (rad/s) of zeros and poles: n pairs spaced by (w_h/w_b)^(1/n),
    zero k at w_b r^((k - 1/2 - a/2)/n), pole at w_b r^((k - 1/2 + a/2)/n), k = 1..n
    (Oustaloup 2000, eq. for N = (n - 1)/2 when n is odd)."""
    k = np.arange(1, n + 1)
    r = w_h / w_b
    wz = w_b * r ** ((k - 0.5 - 0.5 * a) / n)
    wp = w_b * r ** ((k - 0.5 + 0.5 * a) / n)
    return wz, wp


def oustaloup(a: float, w_low: float, w_high: float, n: int = 11) -> RationalApprox:
    """Oustaloup's approximation of s^a (-1 < a < 1) over [w_low, w_high] rad/s with n states.

    H(s) = w_h^a prod_k (s + w'_k)/(s + w_k), corners as in :func:`_oustaloup_roots`;
    n = 2N + 1 in the usual notation. Exact in |H| at the geometric band centre
    for odd n; worst at the band edges.
    """
    _check_order(a)
    _check_band(w_low, w_high)
    _check_states(n)
    wz, wp = _oustaloup_roots(a, w_low, w_high, n)
    return RationalApprox(-wz, -wp, w_high**a, FOTF.s_power(a), w_low, w_high, f"oustaloup(n={n})")


def _centre_exact_gain(zeros, poles, a, w_low, w_high) -> float:
    """The gain that makes |H(j w_c)| = w_c^a at the band's geometric centre
    w_c = sqrt(w_low w_high), where Oustaloup's symmetric cascade is exact."""
    w_c = math.sqrt(w_low * w_high)
    s = 1j * w_c
    h = complex(1.0)
    for q in zeros:
        h *= s - q
    for p in poles:
        h /= s - p
    return float(w_c**a / abs(h))


def refined_oustaloup(a: float, w_low: float, w_high: float, n: int = 9, b: float = 10.0, d: float = 9.0) -> RationalApprox:
    """Xue-Zhao-Chen refined Oustaloup approximation of s^a (-1 < a < 1), n + 2 states.

    s^a ~ K (d s^2 + b w_h s)/(d (1 - a) s^2 + b w_h s + d a) prod_k (s + w'_k)/(s + w_k),
    with the n Oustaloup corners over [w_low, w_high]. The correction's roots are
    real (its discriminant (b w_h)^2 - 4 d^2 a (1 - a) > 0 for w_h >= 1 and the
    defaults) and are kept as roots. K is derived (not the toolbox value
    (d w_h / b)^a, which is off by (d/b)^a): |H(j w_c)| = w_c^a at the
    band centre w_c = sqrt(w_low w_high).
    """
    _check_order(a)
    _check_band(w_low, w_high)
    _check_states(n)
    if a < 0:
        # The correction has an unstable pole for a < 0: invert the design for -a.
        # Its zero at s = 0 would become an integrator; it is moved to
        # w_low / 1000, which changes |H| in the band by less than 1e-6 relative.
        pos = refined_oustaloup(-a, w_low, w_high, n, b, d)
        zeros = np.where(pos.zeros == 0.0, -w_low * 1e-3, pos.zeros)
        inv = RationalApprox(zeros, pos.poles, 1.0, FOTF.s_power(-a), w_low, w_high, pos.method)
        k = _centre_exact_gain(inv.zeros, inv.poles, -a, w_low, w_high)
        return RationalApprox(inv.poles, inv.zeros, 1.0 / k, FOTF.s_power(a), w_low, w_high, pos.method)
    wz, wp = _oustaloup_roots(a, w_low, w_high, n)
    # correction numerator d s^2 + b w_h s = d s (s + b w_h / d)
    cz = np.array([0.0, -b * w_high / d])
    disc = (b * w_high) ** 2 - 4.0 * d * (1.0 - a) * d * a
    if disc < 0:
        raise BadInput(f"refined Oustaloup: complex correction poles for w_high = {w_high} (use w_high >= 1 rad/s)")
    # poles of d(1-a) s^2 + b w_h s + d a, computed stably (no cancellation)
    qq = -0.5 * (b * w_high + math.sqrt(disc))
    cp = np.array([qq / (d * (1.0 - a)), (d * a) / qq])
    zeros = np.r_[-wz, cz]
    poles = np.r_[-wp, cp]
    k = _centre_exact_gain(zeros, poles, a, w_low, w_high)
    return RationalApprox(zeros, poles, k, FOTF.s_power(a), w_low, w_high, f"refined-oustaloup(n={n})")


# --- least-squares fit --------------------------------------------------------


def _initial_corners(a: float, w_b: float, w_h: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Zero and pole corner frequencies (rad/s, > 0) to start a fit of s^a from:
    Oustaloup for |a| <= 0.75; beyond, s^(+-1) s^(a -+ 1), the integer part one
    extra pair (a zero far below the band and a pole far above it, or the
    reverse) and the rest by Oustaloup (at least +-0.05, so that its pairs do
    not start as cancelling zero/pole pairs)."""
    if abs(a) <= 0.75 or n == 1:
        return _oustaloup_roots(a, w_b, w_h, n)
    sign = 1.0 if a > 0 else -1.0
    rest = a - sign
    if abs(rest) < 0.05:
        rest = 0.05 if rest >= 0 else -0.05
    wz, wp = _oustaloup_roots(rest, w_b, w_h, n - 1)
    lo, hi = w_b * 1e-3, w_h * 1e3
    if sign > 0:
        return np.r_[wz, lo], np.r_[wp, hi]
    return np.r_[wz, hi], np.r_[wp, lo]


def _one_minus(u):
    """1 - p = 2 / (1 + e^u) in (0, 2), without overflow."""
    return 2.0 * np.exp(-np.logaddexp(0.0, u))


def fit_power(
    a: float,
    w_low: float,
    w_high: float,
    n: int = 7,
    ts: float | None = None,
    *,
    high_gain_cap: float = 4.0,
    points_per_decade: int = 40,
) -> RationalApprox:
    """Least-squares rational fit of s^a over [w_low, w_high] rad/s with n real zero/pole pairs.

    Continuous (``ts is None``): H(s) = K prod (s + v_i)/(s + w_i), v, w > 0.
    Discrete (``ts`` in s): H(z) = K prod (1 - q_i z^-1)/(1 - p_i z^-1), matched to
    (jw)^a at z = e^{jw ts} (a direct discrete design, no s-to-z mapping error);
    roots are parametrised as 1 - p = 2/(1 + e^u), so every pole and zero stays
    inside (-1, 1): stable and minimum phase. Above the band (discrete, a > 0)
    the gain is only kept below ``high_gain_cap`` times |(jw)^a| up to Nyquist,
    the freedom a causal filter needs to carry the phase of (jw)^a up to w_high.

    Method: Levenberg-Marquardt / trust-region least squares (scipy
    ``least_squares``) on the complex log error log(H / (jw)^a) at
    ``points_per_decade`` log-spaced points per decade, started from Oustaloup
    over the band widened by one pole spacing at each end (Tustin-mapped for
    discrete); no pole corner below w_low / 1000. Accuracy is measured, not assumed: see ``max_mag_db`` /
    ``max_phase_deg``. Orders: -1 < a < 1 continuous; -2 < a < 2 discrete
    (the integer part is carried by one zero near z = 1 or one pole near it).
    """
    if ts is None:
        _check_order(a)
    else:
        _check_order(a, -2.0, 2.0)
    _check_band(w_low, w_high, ts)
    _check_states(n)
    decades = math.log10(w_high / w_low)
    w = _band_grid(w_low, w_high, max(20, int(points_per_decade * decades)))
    target_log = a * np.log(w) + 1j * a * math.pi / 2
    spacing = (w_high / w_low) ** (1.0 / max(n, 1))
    w_b, w_h = w_low / spacing, w_high * spacing
    if ts is not None:
        w_h = min(w_h, 0.9 * math.pi / ts)
    wz, wp = _initial_corners(a, w_b, w_h, n)

    if ts is None:
        s = 1j * w

        def model_log(x):
            vz, vp, lg = np.exp(x[:n]), np.exp(x[n : 2 * n]), x[-1]
            out = lg + np.sum(np.log(s[:, None] + vz[None, :]), axis=1)
            return out - np.sum(np.log(s[:, None] + vp[None, :]), axis=1)

        x0 = np.r_[np.log(wz), np.log(wp), 0.0]
    else:
        zi = np.exp(-1j * w * ts)
        d = 1.0 - zi
        k_t = 2.0 / ts
        w_hf = np.linspace(w_high, 0.999 * math.pi / ts, 60)[1:]
        zi_hf = np.exp(-1j * w_hf * ts)
        d_hf = 1.0 - zi_hf
        cap_log = a * np.log(w_hf) + math.log(high_gain_cap)

        def log_h(x, dd, zz):
            e, c, lg = _one_minus(x[:n]), _one_minus(x[n : 2 * n]), x[-1]
            fz = dd[:, None] + e[None, :] * zz[:, None]
            fp = dd[:, None] + c[None, :] * zz[:, None]
            out = lg + np.sum(np.log(fz), axis=1) - np.sum(np.log(fp), axis=1)
            # d log f / du = z^-1 (d(1-p)/du) / f, d(1-p)/du = -(1-p)(1 - (1-p)/2)
            jac = np.empty((len(dd), 2 * n + 1), dtype=complex)
            jac[:, :n] = zz[:, None] * (-e * (1 - e / 2))[None, :] / fz
            jac[:, n : 2 * n] = -zz[:, None] * (-c * (1 - c / 2))[None, :] / fp
            jac[:, -1] = 1.0
            return out, jac

        def model_log(x):
            return log_h(x, d, zi)[0]

        def residual_hf(x):
            if a <= 0:
                return np.zeros(0), np.zeros((0, 2 * n + 1))
            val, jac = log_h(x, d_hf, zi_hf)
            excess = np.real(val) - cap_log
            active = excess > 0
            return 3.0 * np.where(active, excess, 0.0), 3.0 * np.where(active[:, None], np.real(jac), 0.0)

        # Tustin corner w -> u = log(K / w): 1 - p = 2 w / (K + w)
        x0 = np.r_[np.log(k_t / wz), np.log(k_t / wp), 0.0]

    def residual(x):
        if ts is None:
            err = model_log(x) - target_log
            return np.concatenate([err.real, err.imag])
        val, _ = log_h(x, d, zi)
        err = val - target_log
        return np.concatenate([err.real, err.imag, residual_hf(x)[0]])

    def jacobian(x):
        if ts is None:
            vz, vp = np.exp(x[:n]), np.exp(x[n : 2 * n])
            jac = np.empty((len(w), 2 * n + 1), dtype=complex)
            jac[:, :n] = vz[None, :] / (s[:, None] + vz[None, :])
            jac[:, n : 2 * n] = -vp[None, :] / (s[:, None] + vp[None, :])
            jac[:, -1] = 1.0
            return np.vstack([jac.real, jac.imag])
        _, jac = log_h(x, d, zi)
        return np.vstack([jac.real, jac.imag, residual_hf(x)[1]])

    x0[-1] = -float(np.mean(np.real(model_log(x0) - target_log)))
    # No pole corner below w_low / 1000 (a pole on z = 1 would be an integrator
    # the band does not ask for, and 1 - p would lose its precision).
    lower = np.full(2 * n + 1, -np.inf)
    upper = np.full(2 * n + 1, np.inf)
    if ts is None:
        lower[n : 2 * n] = math.log(w_low * 1e-3)
    else:
        c_min = 1e-3 * w_low * ts
        upper[n : 2 * n] = math.log(2.0 / c_min - 1.0)
    x0 = np.clip(x0, lower + 1e-9, upper - 1e-9)
    sol = least_squares(
        residual, x0, jac=jacobian, bounds=(lower, upper), method="trf", x_scale="jac", max_nfev=300
    )
    x = sol.x
    if not np.all(np.isfinite(x)):
        raise RunFailed(f"the least-squares fit of s^{a:g} over [{w_low:g}, {w_high:g}] rad/s did not converge")
    if ts is None:
        vz, vp = np.exp(x[:n]), np.exp(x[n : 2 * n])
        return RationalApprox(-vz, -vp, float(np.exp(x[-1])), FOTF.s_power(a), w_low, w_high, f"fit(n={n})")
    e, c = _one_minus(x[:n]), _one_minus(x[n : 2 * n])
    return RationalApprox(
        1.0 - e, 1.0 - c, float(np.exp(x[-1])), FOTF.s_power(a), w_low, w_high, f"fit(n={n})", ts, e, c
    )


# --- continuous to discrete ---------------------------------------------------


def tustin(
    approx: RationalApprox, ts: float, w0: float | None = None, band: tuple[float, float] | None = None
) -> RationalApprox:
    """The bilinear (Tustin) map of a continuous approximation, prewarped at w0 (rad/s).

    s = K (1 - z^-1)/(1 + z^-1) with K = w0 / tan(w0 ts / 2) (K = 2/ts without
    prewarping), so the discrete response at w equals the continuous one at
    K tan(w ts / 2): exactly at w0. A real root -w maps to (K - w)/(K + w), with
    1 - root = 2w/(K + w) kept separately (no cancellation near z = 1);
    missing zeros become zeros at z = -1. The error is re-measured against the
    exact target on ``band`` (rad/s; default the design band), which must lie
    under Nyquist; the continuous design band itself may reach beyond it.
    """
    if approx.ts is not None:
        raise BadInput("tustin maps a continuous approximation; this one is already discrete")
    w_low, w_high = band if band is not None else (approx.w_low, approx.w_high)
    _check_band(w_low, w_high, ts)
    if w0 is None:
        k = 2.0 / ts
    else:
        if not (0 < w0 < math.pi / ts):
            raise BadInput(f"prewarping frequency {w0} rad/s must be in (0, Nyquist = {math.pi / ts:g}) rad/s")
        k = w0 / math.tan(w0 * ts / 2.0)
    wz, wp = -approx.zeros, -approx.poles
    if np.any(wz < 0) or np.any(wp < 0):
        raise BadInput("tustin here maps real roots in the left half-plane (or at 0) only")
    gain = approx.gain * float(np.prod(k + wz) / np.prod(k + wp))
    ez, ep = 2.0 * wz / (k + wz), 2.0 * wp / (k + wp)
    extra = len(wp) - len(wz)
    if extra > 0:  # (1 + z^-1) per missing zero; each (s + w) brought 1/(1 + z^-1)
        ez = np.r_[ez, np.full(extra, 2.0)]
    elif extra < 0:
        ep = np.r_[ep, np.full(-extra, 2.0)]
    if extra < 0:
        gain = gain * k ** (-extra)
    return RationalApprox(
        1.0 - ez, 1.0 - ep, gain, approx.target, w_low, w_high,
        f"{approx.method}+tustin(w0={w0 if w0 is not None else 'none'})", ts, ez, ep,
    )


# --- whole FO systems -----------------------------------------------------------


@dataclass(frozen=True)
class PoleResidueApprox(_BandApprox):
    """H(s) ~ d + sum_i residues[i] / (s - poles[i]): a rational approximation of a
    whole FO system with complex-conjugate pairs allowed; realised as a real
    block-diagonal state space (one 1x1 block per real pole, one 2x2 block per
    pair), never as polynomials. Errors are measured on the band as for
    :class:`RationalApprox`."""

    poles: np.ndarray
    residues: np.ndarray
    d: float
    target: FOTF
    w_low: float
    w_high: float
    method: str
    max_mag_db: float = field(init=False)
    max_phase_deg: float = field(init=False)

    def __post_init__(self):
        self._measure_band()

    def freqresp(self, w) -> np.ndarray:
        s = 1j * np.asarray(w, dtype=float)
        return self.d + np.sum(self.residues[None, :] / (s[:, None] - self.poles[None, :]), axis=1)

    def statespace(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Real (A, B, C, D), A block diagonal: [[sigma, omega], [-omega, sigma]] per pair."""
        blocks, b, c = [], [], []
        for p, r in zip(self.poles, self.residues):
            if abs(p.imag) == 0.0:
                blocks.append(np.array([[p.real]]))
                b.append([1.0])
                c.append([r.real])
            elif p.imag > 0:  # one block per pair, from its upper member
                blocks.append(np.array([[p.real, p.imag], [-p.imag, p.real]]))
                b.append([2.0, 0.0])
                c.append([r.real, r.imag])
        n = sum(len(x) for x in b)
        A = np.zeros((n, n))
        k = 0
        for blk in blocks:
            m = len(blk)
            A[k : k + m, k : k + m] = blk
            k += m
        B = np.concatenate([np.asarray(x, dtype=float) for x in b]).reshape(n, 1) if n else np.zeros((0, 1))
        C = np.concatenate([np.asarray(x, dtype=float) for x in c]).reshape(1, n) if n else np.zeros((1, 0))
        return A, B, C, np.array([[float(self.d)]])


def _vf_basis(s: np.ndarray, poles: np.ndarray) -> np.ndarray:
    """Real partial-fraction basis at s: 1/(s - a) for real a; for a pair a, a*:
    1/(s-a) + 1/(s-a*) and j/(s-a) - j/(s-a*) (Gustavsen-Semlyen 1999)."""
    cols = []
    for a in poles:
        if a.imag == 0:
            cols.append(1.0 / (s - a.real))
        elif a.imag > 0:
            cols.append(1.0 / (s - a) + 1.0 / (s - np.conj(a)))
            cols.append(1j / (s - a) - 1j / (s - np.conj(a)))
    return np.column_stack(cols)


def _vf_realisation(poles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(A, b) with the poles in real block form, so that the zeros of
    sigma(s) = 1 + c^T (sI - A)^-1 b are eig(A - b c^T)."""
    n = sum(1 if a.imag == 0 else 2 for a in poles if a.imag >= 0)
    A = np.zeros((n, n))
    b = np.zeros(n)
    k = 0
    for a in poles:
        if a.imag == 0:
            A[k, k] = a.real
            b[k] = 1.0
            k += 1
        elif a.imag > 0:
            A[k : k + 2, k : k + 2] = [[a.real, a.imag], [-a.imag, a.real]]
            b[k : k + 2] = [2.0, 0.0]
            k += 2
    return A, b


def _pairs(values: np.ndarray) -> np.ndarray:
    """Poles as one member per real root and both members of each pair, stable."""
    out = []
    for v in values:
        v = complex(v)
        if v.real > 0:  # flip into the left half-plane (VF's usual enforcement)
            v = complex(-v.real, v.imag)
        if abs(v.imag) < 1e-12 * max(1.0, abs(v)):
            out.append(complex(v.real, 0.0))
        elif v.imag > 0:
            out.extend([v, v.conjugate()])
    return np.array(out)


def approximate_system(
    system: FOTF, w_low: float, w_high: float, order: int = 12, *, iterations: int = 12, points_per_decade: int = 40
) -> PoleResidueApprox:
    """A rational approximation of an FO transfer function over [w_low, w_high] rad/s.

    Method: vector fitting (B. Gustavsen, A. Semlyen, "Rational approximation of
    frequency domain responses by vector fitting", IEEE Trans. Power Delivery
    14 (1999) 1052-1061) of the exact response H(jw) at ``points_per_decade``
    log-spaced points, rows weighted by 1/|H| (relative error, i.e. dB and
    phase), ``order`` poles started as lightly damped pairs spread over the
    band, unstable poles flipped, ``iterations`` pole relocations, then the
    residues and the constant term by linear least squares. The system must be
    proper (relative degree >= 0). The result's errors are measured on the band.
    """
    if not isinstance(system, FOTF):
        raise BadInput("approximate_system needs an FOTF")
    _check_band(w_low, w_high)
    _check_states(order)
    if not system.is_proper:
        raise BadInput(f"{system} is improper: only proper FO systems are approximated (relative degree >= 0)")
    w = _band_grid(w_low, w_high, max(4 * order, int(points_per_decade * math.log10(w_high / w_low))))
    s = 1j * w
    f = system.freqresp(w)
    if not np.all(np.isfinite(f)) or np.any(f == 0):
        raise BadInput(f"{system} has a zero or a pole on the imaginary axis inside the band")
    weight = 1.0 / np.abs(f)
    beta = np.logspace(math.log10(w_low), math.log10(w_high), max(1, order // 2))
    poles = np.concatenate([[-b / 100 + 1j * b, -b / 100 - 1j * b] for b in beta])
    if order % 2:
        poles = np.r_[poles, -w_low]
    for _ in range(iterations):
        phi = _vf_basis(s, poles)
        m = phi.shape[1]
        # unknowns: residues of sigma*f (m), d, residues of sigma (m)
        lhs = np.hstack([phi, np.ones((len(s), 1)), -f[:, None] * phi]) * weight[:, None]
        rhs = f * weight
        real_lhs = np.vstack([lhs.real, lhs.imag])
        real_rhs = np.r_[rhs.real, rhs.imag]
        scale = np.linalg.norm(real_lhs, axis=0)
        scale[scale == 0] = 1.0
        x = np.linalg.lstsq(real_lhs / scale, real_rhs, rcond=None)[0] / scale
        c_sigma = x[m + 1 :]
        A, b = _vf_realisation(poles)
        poles = _pairs(np.linalg.eigvals(A - np.outer(b, c_sigma)))
    phi = _vf_basis(s, poles)
    m = phi.shape[1]
    lhs = np.hstack([phi, np.ones((len(s), 1))]) * weight[:, None]
    real_lhs = np.vstack([lhs.real, lhs.imag])
    scale = np.linalg.norm(real_lhs, axis=0)
    scale[scale == 0] = 1.0
    x = np.linalg.lstsq(real_lhs / scale, np.r_[(f * weight).real, (f * weight).imag], rcond=None)[0] / scale
    # back from the real basis to complex residues
    residues = []
    k = 0
    for a in poles:
        if a.imag == 0:
            residues.append(complex(x[k]))
            k += 1
        elif a.imag > 0:
            r = complex(x[k], x[k + 1])
            residues.extend([r, r.conjugate()])
            k += 2
    d = float(x[m])
    if not (np.all(np.isfinite(poles)) and np.all(np.isfinite(residues)) and math.isfinite(d)):
        raise RunFailed(f"vector fitting of {system} over [{w_low:g}, {w_high:g}] rad/s did not converge")
    return PoleResidueApprox(poles, np.array(residues), d, system, w_low, w_high, f"vector-fitting(n={order})")

"""Harmonics of a periodic record: the DFT of input and output over whole periods.

Method (Laski, frequency identification; Pintelon and Schoukens, *System
Identification: A Frequency Domain Approach*, 2nd ed., Wiley 2012, ch. 2): a
record of exactly P whole periods of a periodic signal, N = P * n samples, has a
DFT that is zero except at every P-th bin, the harmonics k of the fundamental
w0 = 2 pi / (n ts). A square wave of 50 % duty is half-wave antisymmetric, so
only its odd harmonics are non-zero. Picking bins P*k for odd k is exact: no
leakage, no window. Harmonics are kept where the input's amplitude is above
``rel_floor`` of the largest one and below ``max_fraction_of_nyquist`` of the
Nyquist frequency (the zero-order hold and the sampling distort the top).

Noise (Pintelon and Schoukens 2012, sec. 2.5 and 7.2): the DFT of each period
on its own gives P estimates of every coefficient; their sample (co)variances
divided by P are the variances of the record's coefficients (the mean of the
P), with what does not repeat from period to period: sensor noise, disturbances,
a transient that has not died out. :func:`frf_relative_sigma` turns them into
the relative standard deviation of the measured response Y_k / U_k and
:func:`noise_band` keeps the harmonics where it is small enough to fit.

The DFT is scaled as the Fourier coefficient: X_k = (2/N) sum x[n] e^{-j 2 pi m n / N}
at bin m = P k, so that a sine of amplitude a has |X_k| = a. Ratios Y_k / U_k
do not depend on the scaling.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pservo.errors import BadInput, RunFailed


@dataclass(frozen=True)
class Harmonics:
    """The non-zero odd harmonics of a periodic record."""

    k: np.ndarray  #: harmonic numbers (odd integers)
    w: np.ndarray  #: angular frequencies (rad/s)
    u: np.ndarray  #: input Fourier coefficients (complex, input units)
    y: np.ndarray  #: output Fourier coefficients (complex, output units)
    period_s: float  #: the period (s)
    n_periods: int  #: whole periods in the record
    #: variances of u and y (the mean of the P periods; input and output units squared)
    #: and their covariance E[(y - y_mean) conj(u - u_mean)] / P, from the per-period DFTs
    var_u: np.ndarray | None = None
    var_y: np.ndarray | None = None
    cov_yu: np.ndarray | None = None

    def select(self, keep) -> "Harmonics":
        """The harmonics where ``keep`` (a boolean mask or index array) holds."""
        def pick(x):
            return None if x is None else np.asarray(x)[keep]

        return Harmonics(k=self.k[keep], w=self.w[keep], u=self.u[keep], y=self.y[keep], period_s=self.period_s,
                         n_periods=self.n_periods, var_u=pick(self.var_u), var_y=pick(self.var_y),
                         cov_yu=pick(self.cov_yu))

    def residual_variance(self, g: np.ndarray) -> np.ndarray:
        """Variance of Y_k - g_k U_k for a model response g_k (the errors-in-variables
        noise of the output error: var_y + |g|^2 var_u - 2 Re(conj(g) cov_yu)); zeros
        when the record has no noise estimate."""
        if self.var_y is None:
            return np.zeros(len(self.k))
        g = np.asarray(g)
        v = self.var_y + np.abs(g) ** 2 * self.var_u - 2.0 * np.real(np.conj(g) * self.cov_yu)
        return np.clip(v, 0.0, None)

    @property
    def ratio(self) -> np.ndarray:
        """The measured frequency response Y_k / U_k."""
        return self.y / self.u


def whole_periods(x: np.ndarray, samples_per_period: int, n_periods: int | None = None) -> np.ndarray:
    """The last ``n_periods`` whole periods of ``x`` (all that fit by default)."""
    x = np.asarray(x, dtype=float)
    if samples_per_period < 2:
        raise BadInput(f"a period of {samples_per_period} samples is too short for a DFT")
    fit = len(x) // samples_per_period
    n = fit if n_periods is None else n_periods
    if n > fit:
        raise BadInput(f"the record holds {fit} whole periods, {n} asked")
    return x[len(x) - n * samples_per_period :]


def odd_harmonics(
    u: np.ndarray,
    y: np.ndarray,
    ts: float,
    samples_per_period: int,
    n_periods: int | None = None,
    *,
    min_periods: int = 2,
    rel_floor: float = 1e-3,
    max_fraction_of_nyquist: float = 0.25,
    max_harmonics: int | None = None,
) -> Harmonics:
    """Input and output Fourier coefficients at the non-zero odd harmonics.

    ``u``, ``y``: input (e.g. valve, V relative to centre) and output (position,
    m) sampled every ``ts`` seconds; the analysed part is the last ``n_periods``
    whole periods of ``samples_per_period`` samples (all that fit by default),
    so settling periods at the start are dropped. Exact bin picking, no window.

    Raises BadInput for fewer than ``min_periods`` whole periods or when no
    odd harmonic of the input rises above ``rel_floor`` of the largest.
    """
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    if u.shape != y.shape or u.ndim != 1:
        raise BadInput("input and output records must be 1-D and of equal length")
    if not (ts > 0 and np.isfinite(ts)):
        raise BadInput(f"sample time must be positive, not {ts}")
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        raise BadInput("the record holds non-finite samples")
    fit = len(u) // max(int(samples_per_period), 1)
    p = fit if n_periods is None else int(n_periods)
    if p < min_periods or p > fit:
        raise BadInput(
            f"too few whole periods for a DFT: the record holds {fit} of {samples_per_period} samples, "
            f"at least {min_periods} needed"
        )
    uw = whole_periods(u, samples_per_period, p)
    yw = whole_periods(y, samples_per_period, p)
    n = len(uw)
    scale = 2.0 / n
    uf = np.fft.rfft(uw) * scale
    yf = np.fft.rfft(yw) * scale
    period = samples_per_period * ts
    nyquist_harmonic = samples_per_period / 2.0  # harmonic number at the Nyquist frequency
    k_top = int(np.floor(max_fraction_of_nyquist * nyquist_harmonic))
    ks = np.arange(1, k_top + 1, 2)
    if len(ks) == 0:
        raise BadInput(f"a period of {samples_per_period} samples leaves no harmonic below the Nyquist limit")
    bins = p * ks  # exact: every P-th bin
    uk, yk = uf[bins], yf[bins]
    # the same coefficients period by period (bin k of each period's own DFT); their mean is uk, yk
    with np.errstate(over="ignore", invalid="ignore"):  # absurd records: the fit's guards judge what comes out
        var_u, var_y, cov_yu = _period_scatter(uw, yw, p, samples_per_period, ks, uk, yk)
    amp = np.abs(uk)
    if amp.max(initial=0.0) <= 0.0:
        raise BadInput("the input has no non-zero odd harmonic (is the set signal a square wave?)")
    keep = amp >= rel_floor * amp.max()
    if max_harmonics is not None:
        keep &= np.cumsum(keep) <= max_harmonics
    if not np.any(keep):
        raise BadInput("the input has no non-zero odd harmonic")
    ks = ks[keep]
    return Harmonics(
        k=ks, w=2 * np.pi * ks / period, u=uk[keep], y=yk[keep], period_s=period, n_periods=p,
        var_u=var_u[keep], var_y=var_y[keep], cov_yu=cov_yu[keep],
    )


def _period_scatter(uw, yw, p, samples_per_period, ks, uk, yk):
    """Sample (co)variances of the mean of the per-period coefficients (at harmonics ks)."""
    up = np.fft.rfft(uw.reshape(p, samples_per_period), axis=1)[:, ks] * (2.0 / samples_per_period)
    yp = np.fft.rfft(yw.reshape(p, samples_per_period), axis=1)[:, ks] * (2.0 / samples_per_period)
    du, dy = up - uk, yp - yk
    var_u = np.sum(np.abs(du) ** 2, axis=0) / (p - 1) / p
    var_y = np.sum(np.abs(dy) ** 2, axis=0) / (p - 1) / p
    cov_yu = np.sum(dy * np.conj(du), axis=0) / (p - 1) / p
    return var_u, var_y, cov_yu


def frf_relative_sigma(h: Harmonics) -> np.ndarray:
    """Relative standard deviation of the measured response G_k = Y_k / U_k (first order):

        var(G) / |G|^2 = var_y / |Y|^2 + var_u / |U|^2 - 2 Re(cov_yu / (Y conj(U)))

    (Pintelon and Schoukens 2012, sec. 2.5). sigma(|G|)/|G| and sigma(arg G) (rad)
    are each about this over sqrt(2)."""
    if h.var_y is None:
        return np.zeros(len(h.k))
    with np.errstate(divide="ignore", invalid="ignore"):
        v = h.var_y / np.abs(h.y) ** 2 + h.var_u / np.abs(h.u) ** 2 - 2.0 * np.real(h.cov_yu / (h.y * np.conj(h.u)))
    v = np.where(np.isfinite(v), v, np.inf)
    return np.sqrt(np.clip(v, 0.0, None))


#: Default band rule: harmonics whose measured response has a relative standard
#: deviation below 1 / MIN_SNR (0.1: about 0.6 dB and 4 deg).
MIN_SNR = 10.0


def noise_band(h: Harmonics, min_snr: float = MIN_SNR) -> np.ndarray:
    """Indices of the harmonics to fit: from the first harmonic up to the last one
    before the first whose response's relative sigma exceeds 1 / ``min_snr``
    (a contiguous band: above it the harmonics are at the noise). RunFailed if not
    even the fundamental is above the noise."""
    rel = frf_relative_sigma(h)
    bad = np.flatnonzero(~(rel * min_snr <= 1.0))
    n = int(bad[0]) if bad.size else len(h.k)
    if n == 0:
        raise RunFailed(f"the frequency fit failed: even the fundamental is at the noise (relative sigma {rel[0]:.2g} of Y/U, "
                       f"more than 1/{min_snr:g}): record more periods or a larger amplitude")
    return np.arange(n)


def zoh_factor(w: np.ndarray, ts: float) -> np.ndarray:
    """(1 - e^{-j w ts}) / (j w ts): what holding the input between samples does.

    The sampled response of H(s) to a held input, in periodic steady state, is
    H_d(e^{j w ts}) U = sum_l H(j w_l) zoh(w_l) U over the aliases w_l = w + 2 pi l / ts
    (Franklin, Powell and Workman, *Digital Control of Dynamic Systems*, 3rd ed.,
    sec. 6.3). Keeping the l = 0 term leaves a relative error of order
    |H(j 2 pi / ts)| / |H(j w)| * w ts / 2 pi, below 1e-4 for the servo models
    (relative degree near 3) at w ts < 0.3.
    """
    x = np.asarray(w, dtype=float) * ts
    out = np.ones_like(x, dtype=complex)
    nz = x != 0
    out[nz] = (1 - np.exp(-1j * x[nz])) / (1j * x[nz])
    return out


#: Aliases summed either side by :func:`sampled_response`.
ALIASES = 32


def sampled_response(h_of_w, w: np.ndarray, ts: float, aliases: int = ALIASES, grid=None) -> np.ndarray:
    """The frequency response of the sampled system with a held input, exactly:

        H_d(e^{j w ts}) = sum_l H(j w_l) zoh(w_l),   w_l = w + 2 pi l / ts

    (Franklin, Powell and Workman, sec. 6.3), summed over |l| <= ``aliases``.
    ``h_of_w`` takes positive frequencies (rad/s); negative ones use H(-jw) =
    conj H(jw). The terms fall as |l|^-(r + 1) for a model of relative degree r,
    so the tail left out is below 1e-6 of |H_d| for r >= 2 at w ts < 0.8 (the
    servo models: r = 3 and 1 + q1 >= 2.2). ``grid``: :func:`alias_grid` of the
    same w, ts, aliases, computed once for repeated calls (a fit).
    """
    wl_abs, neg, zoh = alias_grid(w, ts, aliases) if grid is None else grid
    hv = np.asarray(h_of_w(wl_abs.ravel()), dtype=complex).reshape(wl_abs.shape)
    hv = np.where(neg, np.conj(hv), hv)
    return np.sum(hv * zoh, axis=0)


def alias_grid(w: np.ndarray, ts: float, aliases: int = ALIASES):
    """(|w_l|, w_l < 0, zoh(w_l)) for :func:`sampled_response`, shape (2 aliases + 1, len(w))."""
    w = np.asarray(w, dtype=float)
    wl = w[None, :] + (2 * np.pi / ts) * np.arange(-aliases, aliases + 1)[:, None]
    a = np.abs(wl)
    zoh = zoh_factor(wl.ravel(), ts).reshape(wl.shape)
    return np.where(a == 0, 1.0, a), wl < 0, np.where(a == 0, 0.0, zoh)


def periodic_response(h_of_w, u: np.ndarray, ts: float, y_mean: float = 0.0) -> np.ndarray:
    """The sampled periodic steady-state response of a linear model to a periodic input.

    ``u`` covers a whole number of periods, held between samples; every non-zero
    DFT bin m is multiplied by the sampled response H_d at w_m = 2 pi m / (N ts)
    (:func:`sampled_response`; ``h_of_w`` takes rad/s) and transformed back;
    the mean (bin 0, where an integrating model is undefined) is set to
    ``y_mean``. Used for the fit % of frequency-identified models.
    """
    u = np.asarray(u, dtype=float)
    n = len(u)
    uf = np.fft.rfft(u)
    w = 2 * np.pi * np.arange(len(uf)) / (n * ts)
    yf = np.zeros_like(uf)
    a = np.abs(uf[1:])
    nz = np.flatnonzero(a > 1e-14 * a.max(initial=0.0)) + 1  # the bins the input excites (others: rounding)
    yf[nz] = sampled_response(h_of_w, w[nz], ts) * uf[nz]
    yf[0] = y_mean * n
    return np.fft.irfft(yf, n)

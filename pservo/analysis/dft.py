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

The DFT is scaled as the Fourier coefficient: X_k = (2/N) sum x[n] e^{-j 2 pi m n / N}
at bin m = P k, so that a sine of amplitude a has |X_k| = a. Ratios Y_k / U_k
do not depend on the scaling.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pservo.errors import BadInput


@dataclass(frozen=True)
class Harmonics:
    """The non-zero odd harmonics of a periodic record."""

    k: np.ndarray  #: harmonic numbers (odd integers)
    w: np.ndarray  #: angular frequencies (rad/s)
    u: np.ndarray  #: input Fourier coefficients (complex, input units)
    y: np.ndarray  #: output Fourier coefficients (complex, output units)
    period_s: float  #: the period (s)
    n_periods: int  #: whole periods in the record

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
        k=ks, w=2 * np.pi * ks / period, u=uk[keep], y=yk[keep], period_s=period, n_periods=p
    )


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


def periodic_response(h_of_w, u: np.ndarray, ts: float, y_mean: float = 0.0) -> np.ndarray:
    """The sampled periodic steady-state response of a linear model to a periodic input.

    ``u`` covers a whole number of periods, held between samples; every non-zero
    DFT bin m is multiplied by H(j w_m) zoh(w_m), w_m = 2 pi m / (N ts) (``h_of_w``
    takes rad/s; see :func:`zoh_factor` for the accuracy) and transformed back;
    the mean (bin 0, where an integrating model is undefined) is set to
    ``y_mean``. Used for the fit % of frequency-identified models.
    """
    u = np.asarray(u, dtype=float)
    n = len(u)
    uf = np.fft.rfft(u)
    w = 2 * np.pi * np.arange(len(uf)) / (n * ts)
    yf = np.zeros_like(uf)
    yf[1:] = np.asarray(h_of_w(w[1:])) * zoh_factor(w[1:], ts) * uf[1:]
    yf[0] = y_mean * n
    return np.fft.irfft(yf, n)

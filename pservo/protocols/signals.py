"""Reference (set-point) signals, sampled on the loop's grid t_k = k ts.

Pure functions returning float64 arrays of positions (m). Every signal is
sampled exactly (closed form at each t_k), so edges and periods fall on whole
samples where the arguments allow it; :func:`whole_samples` converts a
duration to a whole number of samples and says when that is impossible.
"""

from __future__ import annotations

import math

import numpy as np

from pservo.errors import BadInput

#: relative tolerance for "a duration is a whole number of samples"
_WHOLE_TOL = 1e-9


def whole_samples(duration_s: float, ts_s: float, what: str, *, exact: bool = False) -> int:
    """The number of samples in ``duration_s``; with ``exact`` the duration
    must be a whole multiple of ``ts_s`` (to 1e-9 relative), else BadInput."""
    n = duration_s / ts_s
    k = int(round(n))
    if exact and abs(n - k) > _WHOLE_TOL * max(1.0, n):
        raise BadInput(f"{what} of {duration_s} s is not a whole number of {ts_s} s samples")
    return max(k, 0)


def grid(n: int, ts_s: float) -> np.ndarray:
    """t_k = k ts for k = 0..n-1 (s); computed as a product so it equals the runner's times exactly."""
    return np.arange(n, dtype=np.float64) * ts_s


def constant(n: int, value_m: float) -> np.ndarray:
    return np.full(n, float(value_m))


def ramp_between(start_m: float, end_m: float, speed_m_s: float, ts_s: float) -> np.ndarray:
    """A straight move from start to end at ``speed_m_s``; the samples after
    t = 0 up to and including the arrival (empty when start == end)."""
    distance = abs(end_m - start_m)
    if distance == 0.0:
        return np.empty(0)
    n = max(1, math.ceil(distance / (speed_m_s * ts_s) - 1e-9))
    fraction = np.arange(1, n + 1, dtype=np.float64) / n
    return start_m + (end_m - start_m) * fraction


def sine(n: int, ts_s: float, offset_m: float, amplitude_m: float, frequency_hz: float) -> np.ndarray:
    """offset + amplitude sin(2 pi f t_k). Computed in place (one array of n,
    no temporaries: an endurance run has millions of samples), the same
    operations in the same order as the expression."""
    out = grid(n, ts_s)
    out *= 2.0 * math.pi * frequency_hz
    np.sin(out, out=out)
    out *= amplitude_m
    out += offset_m
    return out


def step(n: int, offset_m: float, amplitude_m: float) -> np.ndarray:
    """offset + amplitude for every test sample (the step is at t = 0: the
    approach before it holds the offset)."""
    return constant(n, offset_m + amplitude_m)


def ramp(n: int, ts_s: float, offset_m: float, amplitude_m: float, duration_s: float) -> np.ndarray:
    """offset + amplitude t_k / duration: rises by ``amplitude_m`` over the test."""
    return offset_m + amplitude_m * grid(n, ts_s) / duration_s


def multistep(n: int, offset_m: float, amplitude_m: float, levels: list[float]) -> np.ndarray:
    """offset + amplitude * levels[j], level j held for samples
    [j n / L, (j + 1) n / L) (integer division), L = len(levels)."""
    levels = np.asarray(levels, dtype=np.float64)
    index = (np.arange(n) * len(levels)) // max(n, 1)
    return offset_m + amplitude_m * levels[index]


def square(n: int, offset_m: float, amplitude_m: float, samples_per_period: int) -> np.ndarray:
    """A square wave: offset + amplitude for the first half of every period,
    offset - amplitude for the second; ``samples_per_period`` even, so that the
    wave is half-wave symmetric on the grid (x[k + N/2] = -x[k] about the offset)."""
    if samples_per_period < 2 or samples_per_period % 2:
        raise BadInput(f"a square-wave period needs an even number of samples, not {samples_per_period}")
    phase = np.arange(n) % samples_per_period
    return offset_m + np.where(phase < samples_per_period // 2, amplitude_m, -amplitude_m)

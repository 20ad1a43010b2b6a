"""Error and timing metrics of a run (pure functions on arrays).

Error integrals (e = reference - position, m; t in s) are computed with the
composite trapezoidal rule on the samples as given (non-uniform spacing
allowed): for a twice continuously differentiable integrand the error is
O(h^2 max|f''|) (e.g. Press et al., Numerical Recipes, 3rd ed., sec. 4.1).
For a sampled-data loop the samples are the truth; the rule then agrees with
the rectangle sum ``ts * sum(e_k^2)`` to within one end-point term.

- ISE  = integral e^2 dt          (m^2 s)
- IAE  = integral |e| dt          (m s)
- ITAE = integral (t - t0) |e| dt (m s^2), t0 the window start

Timing: lateness (s) is each tick's start minus its deadline; an overrun is a
tick that started after the *next* deadline (lateness >= ts). Percentiles use
numpy's default linear interpolation between order statistics (Hyndman and
Fan 1996, definition 7).
"""

from __future__ import annotations

import math

import numpy as np


def _trapezoid(y: np.ndarray, t: np.ndarray) -> float:
    if y.size < 2:
        return 0.0
    return float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(t)))


def window_mask(t: np.ndarray, window: tuple[float, float] | None) -> np.ndarray:
    """Samples with ``window[0] <= t <= window[1]`` (all when ``window`` is None)."""
    t = np.asarray(t, dtype=float)
    if window is None:
        return np.ones(t.shape, dtype=bool)
    t0, t1 = window
    return (t >= t0) & (t <= t1)


def ise(t, e) -> float:
    """Integral of squared error (m^2 s), trapezoidal rule."""
    e = np.asarray(e, dtype=float)
    return _trapezoid(e * e, np.asarray(t, dtype=float))


def iae(t, e) -> float:
    """Integral of absolute error (m s), trapezoidal rule."""
    return _trapezoid(np.abs(np.asarray(e, dtype=float)), np.asarray(t, dtype=float))


def itae(t, e) -> float:
    """Integral of time-weighted absolute error (m s^2), time from the first sample."""
    t = np.asarray(t, dtype=float)
    if t.size == 0:
        return 0.0
    return _trapezoid((t - t[0]) * np.abs(np.asarray(e, dtype=float)), t)


def max_abs_error(e) -> float:
    """Largest |e| (m); NaN for an empty window."""
    e = np.asarray(e, dtype=float)
    return float(np.max(np.abs(e))) if e.size else math.nan


def error_metrics(t, reference, position, window: tuple[float, float] | None = None) -> dict:
    """ISE, IAE, ITAE and max |e| of e = reference - position over ``window`` (s).

    Samples with a non-finite reference or position are left out."""
    t = np.asarray(t, dtype=float)
    e = np.asarray(reference, dtype=float) - np.asarray(position, dtype=float)
    keep = window_mask(t, window) & np.isfinite(e) & np.isfinite(t)
    t, e = t[keep], e[keep]
    return {"ise": ise(t, e), "iae": iae(t, e), "itae": itae(t, e), "max_abs_error": max_abs_error(e)}


def lateness_stats(lateness, ts: float) -> dict:
    """Median, 99th percentile and maximum lateness (s) and the overrun count.

    NaN entries (ticks on a virtual clock, where lateness does not exist) are
    ignored; with no finite entry the statistics are NaN and overruns 0."""
    x = np.asarray(lateness, dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"lateness_p50": math.nan, "lateness_p99": math.nan, "lateness_max": math.nan, "overruns": 0}
    p50, p99 = np.percentile(x, [50.0, 99.0])
    return {
        "lateness_p50": float(p50),
        "lateness_p99": float(p99),
        "lateness_max": float(np.max(x)),
        "overruns": int(np.count_nonzero(x >= ts)),
    }

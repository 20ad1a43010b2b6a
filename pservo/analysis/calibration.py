"""Estimates from the moves of ``pservo calibrate`` (pure: numbers in, numbers out)
and the calibration figure.

- the valve null: the bisection's holds, each (command, drift velocity); the
  null lies between the highest command that drifted towards -x and the lowest
  that drifted towards +x; a hold that did not move (stiction) lies within the
  null's dead band. Estimate: the bracket's midpoint, standard uncertainty its
  half-width / sqrt(3) (uniform within the bracket, GUM 4.3.7), or the dead band's
  when holds stuck.
- the sensor: readings held against both end stops (the piston pressed against
  them by a small command), y_min and y_max, each with the standard error of its
  mean combined with the quantum's q / sqrt(12). With the stroke L from the rig
  file: gain = (y_max - y_min) / L, offset = y_min (the reading at x = 0), and
  their standard uncertainties by first-order propagation. The stroke's own
  tolerance is not in them (it scales the gain: state it with the result).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass(frozen=True)
class Estimate:
    value: float
    u: float  #: standard uncertainty (k = 1)


def stop_reading(readings: list[float], quantum_m: float = 0.0) -> Estimate:
    """Mean of readings held at an end stop, with its standard uncertainty."""
    finite = [y for y in readings if math.isfinite(y)]
    if len(finite) < 2:
        raise ValueError("an end stop needs at least two finite readings")
    n = len(finite)
    mean = sum(finite) / n
    var = sum((y - mean) ** 2 for y in finite) / (n - 1)
    return Estimate(mean, math.sqrt(var / n + quantum_m**2 / 12.0))


def sensor_scale(y_min: Estimate, y_max: Estimate, stroke_m: float) -> tuple[Estimate, Estimate]:
    """(offset, gain) of a sensor reading offset + gain * x, from its readings at x = 0 and x = L."""
    if not stroke_m > 0:
        raise ValueError("the stroke must be positive")
    gain = (y_max.value - y_min.value) / stroke_m
    u_gain = math.hypot(y_min.u, y_max.u) / stroke_m
    return Estimate(y_min.value, y_min.u), Estimate(gain, u_gain)


@dataclass
class NullSearch:
    """The bisection's record: holds (command V, drift m/s, moved?) and the bracket."""

    lo: float
    hi: float
    holds: list[tuple[float, float, bool]] = field(default_factory=list)

    def add(self, command_v: float, velocity_m_s: float, moved: bool) -> None:
        self.holds.append((command_v, velocity_m_s, moved))
        if moved and velocity_m_s > 0:
            self.hi = min(self.hi, command_v)
        elif moved and velocity_m_s < 0:
            self.lo = max(self.lo, command_v)

    def estimate(self) -> Estimate:
        stuck = [c for c, _, moved in self.holds if not moved and self.lo <= c <= self.hi]
        if stuck:  # the null's dead band: between the stuck holds' extremes (and the bracket)
            lo, hi = min(stuck), max(stuck)
            mid = 0.5 * (lo + hi)
            half = max(0.5 * (hi - lo), 0.5 * min(hi - self.lo, self.hi - lo))
            return Estimate(mid, half / math.sqrt(3.0))
        return Estimate(0.5 * (self.lo + self.hi), 0.5 * (self.hi - self.lo) / math.sqrt(3.0))


def calibration_figure(trace: dict, result, path):
    """Position reading and valve command against time over the calibration, with
    the end stops and the null marked. ``trace``: t, y, u lists."""
    from pservo.analysis.figures import _plt, _save

    plt = _plt()
    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(8, 5.5))
    ax1.plot(trace["t"], [y * 1e3 for y in trace["y"]], lw=0.8, label="reading")
    for y, name in ((result.reading_min.value, "retracted stop"), (result.reading_max.value, "extended stop")):
        ax1.axhline(y * 1e3, color="grey", ls="--", lw=0.7)
        ax1.annotate(name, (trace["t"][0], y * 1e3), fontsize=8, va="bottom")
    ax1.set_ylabel("position reading (mm)")
    ax1.legend(loc="best", fontsize=8)
    ax2.plot(trace["t"], trace["u"], lw=0.8, color="C1", label="valve command")
    ax2.axhline(result.valve_centre.value, color="k", ls=":", lw=0.8,
                label=f"null {result.valve_centre.value:.4f} V (u = {result.valve_centre.u * 1e3:.2f} mV)")
    ax2.set_ylabel("valve (V)")
    ax2.set_xlabel("t (s)")
    ax2.legend(loc="best", fontsize=8)
    fig.suptitle("pservo calibrate: valve null, sensor end stops")
    return _save(fig, path)


def stribeck(v, fs: float, fc: float, vs: float, b: float):
    """F(v) = sgn(v) [Fc + (Fs - Fc) exp(-(|v| / vs)^2)] + b v (docs/physics.md)."""
    import numpy as np

    v = np.asarray(v, dtype=float)
    return np.sign(v) * (fc + (fs - fc) * np.exp(-((np.abs(v) / vs) ** 2))) + b * v


def stribeck_fit(velocities, forces) -> dict:
    """Least-squares fit of :func:`stribeck` to (v, F) points of steady moves in both
    directions: Fs, Fc, vs, b with standard uncertainties from the Jacobian
    (residual variance x (J^T J)^-1)."""
    import numpy as np
    from scipy.optimize import least_squares

    v, f = np.asarray(velocities, float), np.asarray(forces, float)
    if v.size < 5 or not (np.any(v > 0) and np.any(v < 0)):
        raise ValueError("a friction map needs at least 5 steady moves in both directions")
    fc0 = float(np.min(np.abs(f)))
    fit = least_squares(lambda q: stribeck(v, *q) - f, [1.2 * fc0, fc0, 0.01, 100.0],
                        bounds=([0.0, 0.0, 1e-4, 0.0], [1e4, 1e4, 1.0, 1e5]))
    dof = max(1, v.size - 4)
    s2 = float(np.sum(fit.fun**2)) / dof
    try:
        cov = np.linalg.inv(fit.jac.T @ fit.jac) * s2
        u = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    except np.linalg.LinAlgError:
        u = np.full(4, np.nan)
    names = ("static_n", "coulomb_n", "stribeck_velocity_m_s", "viscous_n_s_m")
    out = {k: float(x) for k, x in zip(names, fit.x)}
    out.update({f"{k}_u": float(x) for k, x in zip(names, u)})
    out["rms_residual_n"] = float(np.sqrt(np.mean(fit.fun**2)))
    return out


def friction_figure(points, fit: dict, path):
    """The measured (v, F) points and the fitted Stribeck curve."""
    import numpy as np

    from pservo.analysis.figures import _plt, _save

    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    v = np.array([p[0] for p in points])
    f = np.array([p[1] for p in points])
    ax.plot(v * 1e3, f, "o", label="steady moves: A (p1 - p2)")
    grid = np.concatenate([-np.geomspace(abs(v).max(), 1e-4, 200), np.geomspace(1e-4, abs(v).max(), 200)])
    q = (fit["static_n"], fit["coulomb_n"], fit["stribeck_velocity_m_s"], fit["viscous_n_s_m"])
    ax.plot(grid * 1e3, stribeck(grid, *q), "k-", lw=1,
            label=f"Fs {q[0]:.1f} N, Fc {q[1]:.1f} N, vs {q[2] * 1e3:.1f} mm/s, b {q[3]:.0f} N s/m")
    ax.set_xlabel("velocity (mm/s)")
    ax.set_ylabel("friction force (N)")
    ax.legend(fontsize=8)
    ax.set_title("pservo calibrate --friction: Stribeck curve")
    return _save(fig, path)

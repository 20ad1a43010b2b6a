"""Safety, written once for every device (sim, model, can).

Before anything moves, :func:`check_plan` refuses a plan whose set point
leaves the rig's soft limits, or jumps by more than the divergence bound in
one sample (that would stop the run at once), and :func:`check_start`
refuses to start with the piston outside the limits.

While the run goes, :class:`SafetyMonitor` checks every sample and raises
:class:`SafetyStop` with the reason, which stops the run as ``failed``:

- a non-finite position;
- the sensor watchdog: ``Sample.age`` (time since the sensor last sent a
  new value) above ``watchdog_s``;
- the soft position limits;
- divergence: ``|reference - position| > max_error_m``;
- a stuck sensor: the position bit-identical for ``stuck_s`` while the valve
  was commanded at least ``stuck_valve_v`` off centre (a working sensor
  always shows the piston moving, or its noise, under such a command).

Valve saturation is not a fault: the command is clamped to the rig's valve
range (by the device) and the loop records saturated stretches as events.
"""

from __future__ import annotations

import math

import numpy as np

from pservo.devices.base import Sample
from pservo.errors import BadInput
from pservo.store.rigfile import SafetyLimits

#: stuck-sensor detection: a bit-identical position for this long (s) ...
STUCK_S = 1.0
#: ... while the valve is commanded at least this far off centre (V)
STUCK_VALVE_V = 1.5


class SafetyStop(Exception):
    """A safety rule stopped the run; the message is the reason."""


def check_plan(reference: np.ndarray, limits: SafetyLimits, what: str = "the reference") -> None:
    """BadInput if the set point leaves the soft limits, is not finite, or
    jumps by more than ``max_error_m`` between two samples."""
    reference = np.asarray(reference, dtype=float)
    if reference.size == 0:
        raise BadInput(f"{what} is empty")
    if not np.isfinite(reference).all():
        raise BadInput(f"{what} is not finite everywhere")
    lo, hi = float(reference.min()), float(reference.max())
    if lo < limits.position_min_m or hi > limits.position_max_m:
        raise BadInput(
            f"{what} spans {lo:.4f}..{hi:.4f} m, outside the rig's soft limits "
            f"{limits.position_min_m:g}..{limits.position_max_m:g} m; refused before moving"
        )
    if reference.size > 1:
        jump = float(np.max(np.abs(np.diff(reference))))
        if jump > limits.max_error_m:
            raise BadInput(
                f"{what} jumps by {jump:.4f} m in one sample, more than the rig's divergence bound "
                f"max_error_m = {limits.max_error_m:g} m; use a smaller amplitude"
            )


def check_start(position_m: float, limits: SafetyLimits) -> None:
    """BadInput if the piston is not inside the soft limits before the run."""
    if not math.isfinite(position_m) or not limits.contains(position_m):
        raise BadInput(
            f"the piston is at {position_m:.4f} m, outside the soft limits "
            f"{limits.position_min_m:g}..{limits.position_max_m:g} m; refused before moving"
        )


class SafetyMonitor:
    """Per-sample checks (module docstring); :meth:`check` raises SafetyStop."""

    def __init__(self, limits: SafetyLimits, centre_v: float, ts_s: float,
                 stuck_s: float = STUCK_S, stuck_valve_v: float = STUCK_VALVE_V):
        self.limits = limits
        self.centre_v = float(centre_v)
        self.stuck_valve_v = float(stuck_valve_v)
        self.stuck_ticks = max(1, int(round(stuck_s / ts_s)))
        self._last_position = math.nan
        self._same = 0

    def check(self, sample: Sample, reference_m: float, last_valve_v: float) -> None:
        """Check one reading; ``last_valve_v`` the command in force while it was taken (absolute V)."""
        x = sample.position
        lim = self.limits
        if not math.isfinite(x):
            raise SafetyStop(f"the sensor gave a non-finite position ({x!r})")
        if sample.age > lim.watchdog_s:
            raise SafetyStop(f"sensor watchdog: no new position for {sample.age * 1e3:.1f} ms (limit {lim.watchdog_s * 1e3:g} ms)")
        if not lim.position_min_m <= x <= lim.position_max_m:
            raise SafetyStop(
                f"left the soft limits: position {x:.4f} m outside {lim.position_min_m:g}..{lim.position_max_m:g} m"
            )
        error = reference_m - x
        if abs(error) > lim.max_error_m:
            raise SafetyStop(f"diverging loop: |reference - position| = {abs(error):.4f} m > max_error_m = {lim.max_error_m:g} m")
        if x == self._last_position and abs(last_valve_v - self.centre_v) >= self.stuck_valve_v:
            self._same += 1
            if self._same >= self.stuck_ticks:
                raise SafetyStop(
                    f"stuck sensor: position {x:.5f} m unchanged for {self._same} samples "
                    f"with the valve {last_valve_v - self.centre_v:+.2f} V off centre"
                )
        else:
            self._same = 0
        self._last_position = x

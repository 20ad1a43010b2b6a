"""``pservo check``: talk to a device, read its sensors for a while, move nothing.

Works on every back end: a virtual-clock device (sim, model) is advanced with
the valve held at centre; a real one (can) is read at the wall clock, and the
only command it gets is centre (which also keeps a lockstep node stepping and a
node's command timeout quiet).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

from pservo.devices.base import Device, Sample
from pservo.errors import BadInput, DeviceError


@dataclass
class CheckReport:
    """What the sensors showed. Positions in m, pressures in Pa (NaN: not measured), times in s."""

    device: dict
    samples: int
    duration_s: float
    position_m: tuple[float, float, float]  #: min, mean, max
    p1_pa: float  #: mean
    p2_pa: float  #: mean
    age_max_s: float  #: the largest Sample.age seen
    rate_hz: float  #: fresh readings per second (sensor frames for can)
    valve_v: float  #: the command the device holds (centre)
    link: dict = field(default_factory=dict)  #: back-end details (frame counts, node state)

    def as_dict(self) -> dict:
        return dict(vars(self))


def _mean(values: list[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return sum(finite) / len(finite) if finite else math.nan


def check_device(device: Device, duration_s: float = 0.5, period_s: float = 0.01, watchdog_s: float | None = None) -> CheckReport:
    """Read ``device`` every ``period_s`` for ``duration_s`` (device time for a
    virtual clock, wall time otherwise) with the valve at centre.

    Raises DeviceError when the device does not answer: no finite position, or
    a sample older than the watchdog at the end (``watchdog_s``, default the
    device's rig file's ``[limits] watchdog_s`` when it has one)."""
    rig = getattr(device, "rig", None)
    if watchdog_s is None and rig is not None:
        watchdog_s = rig.limits.watchdog_s
    if not (duration_s > 0 and period_s > 0 and period_s <= duration_s):
        raise BadInput(f"check: need 0 < period ({period_s!r} s) <= duration ({duration_s!r} s)")
    samples: list[Sample] = []
    frames_before = device.link_status().get("sensor_frames") if hasattr(device, "link_status") else None
    device.centre()
    begin = time.monotonic()
    n = max(1, int(round(duration_s / period_s)))
    for k in range(n):
        samples.append(device.read())
        device.centre()
        if device.virtual_clock:
            device.advance(period_s)
        else:
            delay = begin + (k + 1) * period_s - time.monotonic()
            if delay > 0:
                time.sleep(delay)
    samples.append(device.read())
    elapsed = samples[-1].t - samples[0].t if device.virtual_clock else time.monotonic() - begin
    positions = [s.position for s in samples if math.isfinite(s.position)]
    if not positions:
        raise DeviceError(f"{device.kind} device gave no position reading in {duration_s:g} s")
    last = samples[-1]
    if watchdog_s is not None and last.age > watchdog_s:
        raise DeviceError(f"{device.kind} device does not answer: its latest sensor value is {last.age:.3f} s old (watchdog {watchdog_s:g} s)")
    link = device.link_status() if hasattr(device, "link_status") else {}
    fresh = link["sensor_frames"] - frames_before if frames_before is not None else None
    rate = (fresh / elapsed if fresh is not None else len(samples) / elapsed) if elapsed > 0 else math.nan
    return CheckReport(
        device=device.describe(),
        samples=len(samples),
        duration_s=elapsed,
        position_m=(min(positions), _mean(positions), max(positions)),
        p1_pa=_mean([s.p1 for s in samples]),
        p2_pa=_mean([s.p2 for s in samples]),
        age_max_s=max(s.age for s in samples),
        rate_hz=rate,
        valve_v=device.last_command_v,
        link=link,
    )

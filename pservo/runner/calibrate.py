"""``pservo calibrate``: find the valve's null and the position sensor's offset
and scale on any device, by moves the runner makes itself (docs/can.md, the
first-day steps in README.md).

1. The valve null (the command at which the piston does not drift): bisection
   on the drift's sign. Each hold starts from rest near mid-stroke (a P loop
   brings it there), holds one command for up to ``hold_s`` and records the
   drift of the reading; the bracket starts at ``centre_v`` +- ``search_v``
   and halves until it is narrower than ``resolution_v``.
2. The sensor: slow moves (``stop_offset_v`` beyond the null) against both end
   stops, holding each until the reading stops changing, then averaging it.
   With the stroke L of the rig file (``[cylinder] stroke_m``, or the sim's
   ``[sim] stroke_m``) the reading is offset + gain * x with offset = y(x=0).
3. The usable range: the stops in corrected coordinates (0 and L) less a margin
   of ``margin_fraction`` of the stroke at each end.

The moves leave the rig's soft limits on purpose (the end stops); they are slow
and the valve is centred at the end and on any error. A virtual-clock device
(sim, model) is stepped; a real one (can) is paced to the wall clock.
Estimates and their uncertainties: :mod:`pservo.analysis.calibration`.
"""

from __future__ import annotations

import datetime as _dt
import math
import time
from dataclasses import dataclass, field

from pservo.analysis.calibration import Estimate, NullSearch, sensor_scale, stop_reading
from pservo.devices.base import Device
from pservo.errors import BadInput, DeviceError


@dataclass(frozen=True)
class CalibrationOptions:
    ts: float = 0.001  #: sample time of the moves (s)
    search_v: float = 0.5  #: the null is searched within centre_v +- this (V)
    resolution_v: float = 0.001  #: bisection until the bracket is this narrow (V)
    hold_s: float = 2.0  #: longest hold of one command (s)
    moved_m: float = 0.3e-3  #: a hold whose reading changed less than this did not move (m)
    band_m: float = 0.03  #: a hold ends early once the reading left the start by this (m)
    stop_offset_v: float = 0.05  #: command beyond the null for the moves to the end stops (V)
    stop_still_m: float = 0.05e-3  #: at a stop: the reading changes less than this ...
    stop_still_s: float = 0.3  #: ... over this long (s)
    stop_average_s: float = 0.3  #: readings averaged at each stop (s)
    stop_timeout_s: float = 30.0  #: a stop not reached within this is an error (s)
    reposition_s: float = 5.0  #: longest P-loop repositioning before a hold (s)
    p_gain_v_m: float = 4.0  #: the P loop that repositions between holds (V/m; the paper's P loop)
    margin_fraction: float = 0.05  #: usable range: the stops less this fraction of the stroke
    friction: bool = False  #: also map friction (steady moves at these offsets from the null, both ways)
    friction_offsets_v: tuple = (0.004, 0.005, 0.006, 0.008, 0.012, 0.02, 0.04, 0.08, 0.15)
    friction_timeout_s: float = 10.0  #: longest steady move (s)


@dataclass
class CalibrationResult:
    stroke_m: float
    valve_centre: Estimate  #: V
    reading_min: Estimate  #: reading held at the retracted stop (x = 0), in the device's units (m)
    reading_max: Estimate  #: at the extended stop (x = L)
    sensor_offset: Estimate  #: m: reading = offset + gain * x
    sensor_gain: Estimate
    usable_min_m: float
    usable_max_m: float
    friction: dict | None = None  #: Stribeck fit (static_n, coulomb_n, ...), with its points
    holds: list = field(default_factory=list)  #: (command V, drift m/s, moved)
    trace: dict = field(default_factory=dict)  #: t, y, u of every sample
    device: dict = field(default_factory=dict)

    def rows(self) -> list[tuple[str, str, str, str]]:
        """(quantity, value, standard uncertainty, unit) for the table."""
        return [
            ("valve null (centre_v)", f"{self.valve_centre.value:.4f}", f"{self.valve_centre.u * 1e3:.2f} mV", "V"),
            ("reading at retracted stop", f"{self.reading_min.value * 1e3:.3f}", f"{self.reading_min.u * 1e6:.1f} um", "mm"),
            ("reading at extended stop", f"{self.reading_max.value * 1e3:.3f}", f"{self.reading_max.u * 1e6:.1f} um", "mm"),
            ("sensor offset", f"{self.sensor_offset.value * 1e3:.3f}", f"{self.sensor_offset.u * 1e6:.1f} um", "mm"),
            ("sensor gain", f"{self.sensor_gain.value:.5f}", f"{self.sensor_gain.u:.1e}", "-"),
            ("stroke (rig file)", f"{self.stroke_m * 1e3:.1f}", "not measured", "mm"),
            ("usable range", f"{self.usable_min_m * 1e3:.1f} .. {self.usable_max_m * 1e3:.1f}", "", "mm"),
        ] + ([] if self.friction is None else [
            ("static friction Fs", f"{self.friction['static_n']:.1f}", f"{self.friction['static_n_u']:.1f}", "N"),
            ("Coulomb friction Fc", f"{self.friction['coulomb_n']:.1f}", f"{self.friction['coulomb_n_u']:.1f}", "N"),
            ("Stribeck velocity vs", f"{self.friction['stribeck_velocity_m_s'] * 1e3:.1f}",
             f"{self.friction['stribeck_velocity_m_s_u'] * 1e3:.1f}", "mm/s"),
            ("viscous b", f"{self.friction['viscous_n_s_m']:.0f}", f"{self.friction['viscous_n_s_m_u']:.0f}", "N s/m"),
        ])


class _Mover:
    """One command per tick, one reading per tick, recorded; virtual or wall clock."""

    def __init__(self, device: Device, ts: float, watchdog_s: float | None):
        self.device, self.ts, self.watchdog_s = device, ts, watchdog_s
        self.t = 0.0
        self.trace = {"t": [], "y": [], "u": []}
        self._next = time.monotonic()
        # a lockstep node steps its plant one sample per command: its time is the ticks, no pacing
        step = getattr(device, "lockstep_step_s", None)
        if step is not None and abs(step - ts) > 1e-9 * ts:
            raise BadInput(f"the device steps {step:g} s per sample (lockstep), the calibration's sample time is {ts:g} s")
        self.paced = not device.virtual_clock and step is None

    def tick(self, command_v: float) -> float:
        dev = self.device
        sent = dev.command(command_v)
        if dev.virtual_clock:
            dev.advance(self.ts)
        elif self.paced:
            self._next += self.ts
            delay = self._next - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.5:
                self._next = time.monotonic()
        sample = dev.read()
        if self.watchdog_s is not None and sample.age > self.watchdog_s:
            raise DeviceError(f"calibration stopped: the sensor reading is {sample.age:.3f} s old (watchdog {self.watchdog_s:g} s)")
        if not math.isfinite(sample.position):
            raise DeviceError("calibration stopped: the position reading is not a number")
        self.t += self.ts
        tr = self.trace
        tr["t"].append(self.t)
        tr["y"].append(sample.position)
        tr["u"].append(sent)
        return sample.position


def stroke_of(rig) -> float:
    """The stroke the calibration measures against: ``[cylinder] stroke_m``, else ``[sim] stroke_m``."""
    for section in ("cylinder", "sim"):
        value = rig.section(section).get("stroke_m")
        if value is not None:
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
                raise BadInput(f"rig file {rig.path} [{section}]: stroke_m must be a positive length (m), not {value!r}")
            return float(value)
    if rig.kind == "sim":
        from pservo.devices.sim.params import SimParams

        return SimParams().stroke_m
    raise BadInput(f"rig file {rig.path}: calibration needs the cylinder's stroke: add [cylinder] stroke_m = ... (m, from its data sheet)")


def calibrate(device: Device, rig, options: CalibrationOptions | None = None) -> CalibrationResult:
    """Calibrate ``device`` (open; left open, valve centred) described by ``rig``."""
    o = options or CalibrationOptions()
    stroke = stroke_of(rig)
    mover = _Mover(device, o.ts, rig.limits.watchdog_s if not device.virtual_clock else None)
    centre = rig.valve.centre_v
    mid = 0.5 * (rig.limits.position_min_m + rig.limits.position_max_m)
    quantum = getattr(getattr(device, "params", None), "sensor_quantum_m", 0.0)
    try:
        search = NullSearch(centre - o.search_v, centre + o.search_v)
        y = mover.tick(centre)
        while search.hi - search.lo > o.resolution_v:
            guess = 0.5 * (search.lo + search.hi)
            y = _reposition(mover, mid, guess, o)
            c = guess
            start, n, moved = y, 0, False
            for n in range(1, int(round(o.hold_s / o.ts)) + 1):
                y = mover.tick(c)
                if abs(y - start) > o.band_m:
                    break
            moved = abs(y - start) >= o.moved_m
            search.add(c, (y - start) / (n * o.ts), moved)
            if not moved:
                stuck = [h for h in search.holds if not h[2]]
                if len(stuck) >= 3:
                    break  # within the dead band: the holds cannot split it further
                # narrow around the dead band from both sides
                width = search.hi - search.lo
                search.holds.append((c, 0.0, False))
                search.lo, search.hi = max(search.lo, c - width / 4), min(search.hi, c + width / 4)
        null = search.estimate()
        if not (centre - o.search_v < null.value < centre + o.search_v):
            raise DeviceError(f"the valve null is not within {centre:g} +- {o.search_v:g} V: is the valve connected the right way round?")
        y_min = _to_stop(mover, null.value - o.stop_offset_v, o, quantum)
        y_max = _to_stop(mover, null.value + o.stop_offset_v, o, quantum)
        friction = None
        if o.friction:
            friction = _friction_map(mover, rig, null.value, y_min.value, y_max.value, stroke, o)
        _reposition(mover, 0.5 * (y_min.value + y_max.value), null.value, o)
    finally:
        try:
            device.centre()
        except Exception:  # the caller closes the device, which centres again
            pass
    if not y_max.value > y_min.value:
        raise DeviceError("the position reading does not grow towards the extended stop: check the sensor's wiring and sign")
    offset, gain = sensor_scale(y_min, y_max, stroke)
    margin = o.margin_fraction * stroke
    return CalibrationResult(
        stroke_m=stroke, valve_centre=null, reading_min=y_min, reading_max=y_max, sensor_offset=offset,
        sensor_gain=gain, usable_min_m=margin, usable_max_m=stroke - margin, holds=search.holds, friction=friction,
        trace=mover.trace, device=device.describe(),
    )


def _reposition(mover: _Mover, target: float, null_v: float, o: CalibrationOptions) -> float:
    """P loop to ``target`` (readings), then the null held for a moment: the piston at rest."""
    y = mover.trace["y"][-1] if mover.trace["y"] else mover.tick(null_v)
    for _ in range(int(round(o.reposition_s / o.ts))):
        error = target - y
        y = mover.tick(null_v + max(-1.0, min(1.0, o.p_gain_v_m * error)))
        # at the target and at rest: a hold from there starts with the chambers settled
        if abs(error) < 2e-3 and len(mover.trace["y"]) > 50 and abs(mover.trace["y"][-50] - y) < 0.2e-3:
            break
    for _ in range(int(round(0.1 / o.ts))):
        y = mover.tick(null_v + max(-1.0, min(1.0, o.p_gain_v_m * (target - y))))
    return y


def piston_area_of(rig) -> float:
    """The piston's area (m^2) from ``[cylinder] bore_m``, else ``[sim] bore_m``, else the sim's."""
    for section in ("cylinder", "sim"):
        bore = rig.section(section).get("bore_m")
        if bore is not None:
            if isinstance(bore, bool) or not isinstance(bore, (int, float)) or not bore > 0:
                raise BadInput(f"rig file {rig.path} [{section}]: bore_m must be a positive length (m), not {bore!r}")
            return math.pi * float(bore) ** 2 / 4.0
    if rig.kind == "sim":
        from pservo.devices.sim.params import SimParams

        return SimParams().area_m2
    raise BadInput(f"rig file {rig.path}: a friction map needs the piston's bore: add [cylinder] bore_m = ... (m)")


def _friction_map(mover: _Mover, rig, null_v: float, y_lo: float, y_hi: float, stroke: float, o: CalibrationOptions) -> dict:
    """Steady moves at constant valve offsets, both ways: in steady motion the
    pressure force A (p1 - p2) is the friction at that velocity (the load is
    rig.raw's concern: none on the shipped rigs). Fits the Stribeck curve."""
    from pservo.analysis.calibration import stribeck_fit

    area = piston_area_of(rig)
    span = y_hi - y_lo
    gain = span / stroke
    points = []
    for d in o.friction_offsets_v:
        for sign in (1.0, -1.0):
            start, end = (y_lo + 0.1 * span, y_lo + 0.9 * span) if sign > 0 else (y_lo + 0.9 * span, y_lo + 0.1 * span)
            _reposition(mover, start, null_v, o)
            ys, forces = [], []
            for _ in range(int(round(o.friction_timeout_s / o.ts))):
                y = mover.tick(null_v + sign * d)
                sample = mover.device.read()
                ys.append(y)
                forces.append(area * (sample.p1 - sample.p2))
                if sign * (y - end) > 0:
                    break
            half = len(ys) // 2
            if half < 10 or not all(math.isfinite(f) for f in forces[half:]):
                if not all(math.isfinite(f) for f in forces):
                    raise BadInput("a friction map needs the chamber pressures p1 and p2 (not measured on this rig)")
                continue
            n = len(ys) - half
            t = [k * o.ts for k in range(n)]
            tm, ym = sum(t) / n, sum(ys[half:]) / n
            slope = sum((tk - tm) * (yk - ym) for tk, yk in zip(t, ys[half:])) / sum((tk - tm) ** 2 for tk in t)
            points.append((slope / gain, sum(forces[half:]) / n, null_v + sign * d))
    fit = stribeck_fit([p[0] for p in points], [p[1] for p in points])
    fit["points"] = [[round(v, 6), round(f, 4), round(c, 5)] for v, f, c in points]
    fit["piston_area_m2"] = area
    return fit


def _to_stop(mover: _Mover, command_v: float, o: CalibrationOptions, quantum: float) -> Estimate:
    """Hold ``command_v`` until the reading stops changing (an end stop); its mean there."""
    window = max(2, int(round(o.stop_still_s / o.ts)))
    ys: list[float] = []
    for _ in range(int(round(o.stop_timeout_s / o.ts))):
        ys.append(mover.tick(command_v))
        if len(ys) > window and max(ys[-window:]) - min(ys[-window:]) < o.stop_still_m + 2 * quantum:
            break
    else:
        raise DeviceError(f"calibration: the piston did not reach an end stop within {o.stop_timeout_s:g} s at {command_v:.3f} V")
    held = [mover.tick(command_v) for _ in range(max(2, int(round(o.stop_average_s / o.ts))))]
    return stop_reading(held, quantum)


def calibrated_rig(rig, result: CalibrationResult, source: str) -> dict:
    """The rig file's tables with the calibration applied: [valve] centre_v, the
    position scaling ([can.signals.position] for CAN, [sensor] otherwise),
    [limits] within the usable range, and a [calibration] record."""
    import copy

    raw = copy.deepcopy(rig.raw)
    raw.setdefault("valve", {})["centre_v"] = round(result.valve_centre.value, 5)
    off, gain = result.sensor_offset.value, result.sensor_gain.value
    if rig.kind == "can":
        pos = raw["can"]["signals"]["position"]
        # physical = (offset + g0 * node - off) / gain
        g0, o0 = float(pos.get("gain", 1.0)), float(pos.get("offset", 0.0))
        pos["gain"] = g0 / gain
        pos["offset"] = (o0 - off) / gain
        applied = "[can.signals.position] gain and offset"
    else:
        before_off, before_gain = (float(raw.get("sensor", {}).get(k, d)) for k, d in (("position_offset_m", 0.0), ("position_gain", 1.0)))
        # the device reported (reading - before_off) / before_gain; the reading is before_off + before_gain * reported
        raw["sensor"] = {"position_offset_m": before_off + before_gain * off, "position_gain": before_gain * gain}
        applied = "[sensor] position_offset_m and position_gain"
    limits = raw.setdefault("limits", {})
    lo = max(float(limits.get("position_min_m", rig.limits.position_min_m)), result.usable_min_m)
    hi = min(float(limits.get("position_max_m", rig.limits.position_max_m)), result.usable_max_m)
    limits["position_min_m"], limits["position_max_m"] = lo, hi
    raw.setdefault("cylinder", {})["stroke_m"] = result.stroke_m
    raw["calibration"] = {
        "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "source_rig": source,
        "device": str(result.device.get("kind", "?")),
        "valve_centre_v": result.valve_centre.value,
        "valve_centre_u_v": result.valve_centre.u,
        "sensor_offset_m": off,
        "sensor_offset_u_m": result.sensor_offset.u,
        "sensor_gain": gain,
        "sensor_gain_u": result.sensor_gain.u,
        "usable_min_m": result.usable_min_m,
        "usable_max_m": result.usable_max_m,
        "applied": f"[valve] centre_v, {applied}, [limits] within the usable range",
        "note": "uncertainties: standard (k = 1); the stroke's tolerance is not included",
    }
    if result.friction is not None:
        raw["calibration"]["friction"] = {k: v for k, v in result.friction.items()}
    return raw


def needs_calibration(rig) -> str | None:
    """Why a rig file should be calibrated before a run, or None: a CAN rig file
    without a [calibration] record, or a sim rig whose [sim] hides a valve null or
    sensor offset its [valve]/[sensor] do not account for."""
    if "calibration" in rig.raw:
        return None
    if rig.kind == "can":
        return "it was never calibrated (no [calibration] section)"
    if rig.kind == "sim":
        sim = rig.section("sim")
        hidden = []
        if float(sim.get("valve_centre_v", 5.0)) != rig.valve.centre_v:
            hidden.append("valve null")
        if float(sim.get("sensor_offset_m", 0.0)) != 0.0 or float(sim.get("sensor_gain", 1.0)) != 1.0:
            hidden.append("sensor offset/gain")
        if hidden:
            return f"it was never calibrated and its simulated rig has a {' and '.join(hidden)} of its own"
    return None

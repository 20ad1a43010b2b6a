"""Rig files (TOML, docs/CONTRACTS.md): device kind and connection, signal scaling,
valve centre, soft limits, watchdog.

Common sections, read here::

    [device]  kind = "sim" | "can"; name = "..."
    [valve]   centre_v = 5.0, min_v = 0.0, max_v = 10.0      (absolute volts)
    [limits]  position_min_m, position_max_m  (soft limits; leaving them stops a run)
              watchdog_s    (sensor silent longer than this stops a run)
              max_error_m   (|reference - position| above this is a diverging loop)
              stuck_vs, stuck_deadband_v  (stuck sensor: net valve command, V s beyond
                            a dead-band in V, under an unchanged reading; pservo.runner.safety)

Back-end sections (``[sim]``, ``[can]``, ...) are kept in :attr:`Rig.raw` and
read by their back ends.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

from pservo.errors import BadInput
from pservo.paths import calibrations_dir
from pservo.store.schema import InputWarning, Num, Text, check_keys, check_table, read_toml, shown, table

@dataclass(frozen=True)
class ValveRange:
    """Absolute valve command range and centre (V)."""

    centre_v: float = 5.0
    min_v: float = 0.0
    max_v: float = 10.0

    def clamp(self, volts: float) -> float:
        if not math.isfinite(volts):
            return self.centre_v
        return min(self.max_v, max(self.min_v, volts))



#: The shipped rig description used when --rig is not given, per device kind.
DEFAULT_RIGS = {"sim": "laski/rig-sim.toml", "model": "laski/rig-sim.toml", "can": "laski/rig-can-dbc.toml"}


@dataclass(frozen=True)
class SafetyLimits:
    position_min_m: float = 0.05
    position_max_m: float = 0.55
    watchdog_s: float = 0.05
    max_error_m: float = 0.25
    #: stuck sensor: trip at this much net valve command (V s, beyond the dead-band) under an
    #: unchanged reading; measured on the laski sim (pservo.runner.safety)
    stuck_vs: float = 0.02
    #: ... not counting this much of each sample's command offset (V)
    stuck_deadband_v: float = 0.01

    def contains(self, position_m: float) -> bool:
        return self.position_min_m <= position_m <= self.position_max_m


@dataclass
class Rig:
    kind: str
    name: str
    valve: ValveRange
    limits: SafetyLimits
    raw: dict = field(default_factory=dict)
    path: Path | None = None

    def section(self, name: str) -> dict:
        value = self.raw.get(name, {})
        if not isinstance(value, dict):
            raise BadInput(f"rig file {self.path}: [{name}] must be a table")
        return value


#: valve commands (V, absolute): analogue valves take 0..10 V or -10..+10 V
VALVE_FIELDS = {
    "centre_v": Num("V", -15.0, 15.0),
    "min_v": Num("V", -15.0, 15.0),
    "max_v": Num("V", -15.0, 15.0),
}
#: soft limits and the safety thresholds of pservo.runner.safety; a value that would
#: turn a check off (nan, inf, 0, negative, a bound nothing can reach) is refused
LIMIT_FIELDS = {
    "position_min_m": Num("m", -5.0, 5.0),
    "position_max_m": Num("m", -5.0, 5.0),
    "watchdog_s": Num("s", 0.0, 1.0, low_open=True,
                      why="the sensor watchdog must trip on a sensor silent for a second at the slowest sample time"),
    "max_error_m": Num("m", 0.0, 5.0, low_open=True),
    "stuck_vs": Num("V s", 0.0, 1.0, low_open=True,
                    why="above 1 V s a stuck sensor goes unnoticed for a second at full opening"),
    "stuck_deadband_v": Num("V", 0.0, 1.0, high_open=True,
                            why="the stuck-sensor check counts offsets up to 1 V; a dead-band that wide turns it off"),
}
#: [device] keys (the back ends read their own sections)
DEVICE_FIELDS = {"kind": Text(choices=("sim", "can")), "name": Text(required=False, max_length=200)}
#: keys a CAN rig must give (the stuck-sensor thresholds have measured defaults)
CAN_REQUIRED = {"valve": ("centre_v", "min_v", "max_v"),
                "limits": ("position_min_m", "position_max_m", "watchdog_s", "max_error_m")}
#: top-level tables of a rig file (cylinder, sensor, calibration: `pservo calibrate`, docs/can.md)
SECTIONS = ("device", "valve", "limits", "sim", "model", "can", "cylinder", "sensor", "calibration")


def load_rig(path: Path) -> Rig:
    """Read and check a rig file; BadInput naming the problem.

    A missing [valve] or [limits] table takes the defaults with an
    :class:`~pservo.store.schema.InputWarning` for a simulated rig, and is
    refused for a CAN rig (a real rig's limits cannot be guessed)."""
    data = read_toml(path, "rig")
    where = f"rig file {path}"
    check_keys(data, SECTIONS, where)
    for name in SECTIONS:
        table(data, name, where)  # each present section is a table
    device = table(data, "device", where) or {}
    if device.get("kind") not in ("sim", "can"):
        raise BadInput(f"{where}: [device] kind must be 'sim' or 'can', not {shown(device.get('kind'))}")
    device = check_table(device, DEVICE_FIELDS, f"{where} [device]")
    kind = device["kind"]
    sections = {}
    for name, fields, default in (("valve", VALVE_FIELDS, ValveRange()), ("limits", LIMIT_FIELDS, SafetyLimits())):
        section = table(data, name, where)
        if section is None:
            defaults = ", ".join(f"{k} = {v:g}" for k, v in vars(default).items())
            if kind == "can":
                raise BadInput(f"{where}: a CAN rig needs a [{name}] table (a real rig's {name} cannot be guessed)")
            warnings.warn(f"{where} has no [{name}] table: using the defaults {defaults}", InputWarning, stacklevel=2)
            section = {}
        sections[name] = check_table(section, fields, f"{where} [{name}]", partial=True)
        missing = [k for k in CAN_REQUIRED.get(name, ()) if k not in section]
        if kind == "can" and missing:
            raise BadInput(f"{where} [{name}]: a CAN rig must give {', '.join(missing)} (a real rig's cannot be guessed)")
    valve = ValveRange(**sections["valve"])
    if not valve.min_v < valve.centre_v < valve.max_v:
        raise BadInput(f"{where} [valve]: need min_v < centre_v < max_v, not {valve.min_v:g}, {valve.centre_v:g}, {valve.max_v:g} V")
    limits = SafetyLimits(**sections["limits"])
    span = limits.position_max_m - limits.position_min_m
    if not span > 0:
        raise BadInput(f"{where} [limits]: need position_min_m < position_max_m, not "
                       f"{limits.position_min_m:g} and {limits.position_max_m:g} m")
    if limits.max_error_m >= span:
        raise BadInput(f"{where} [limits]: max_error_m = {limits.max_error_m:g} m must be below the soft-limit span "
                       f"{span:g} m (position_max_m - position_min_m), else the divergence check can never trip")
    return Rig(kind=kind, name=device.get("name", Path(path).stem), valve=valve, limits=limits, raw=data, path=Path(path))


def default_rig_path(device_kind: str) -> Path:
    return calibrations_dir() / DEFAULT_RIGS[device_kind]


def resolve_rig(rig_path: Path | None, device_kind: str) -> Rig:
    """The rig named by --rig, or the shipped default for the device kind."""
    return load_rig(rig_path if rig_path is not None else default_rig_path(device_kind))

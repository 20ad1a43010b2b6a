"""Rig files (TOML, design.md): device kind and connection, signal scaling,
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

from dataclasses import dataclass, field
from pathlib import Path

from pservo.devices.base import ValveRange
from pservo.errors import BadInput
from pservo.paths import calibrations_dir
from pservo.store.modelfile import read_toml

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


def _floats(table: dict, where: str, allowed: set[str]) -> dict:
    unknown = set(table) - allowed
    if unknown:
        raise BadInput(f"{where}: unknown key(s) {', '.join(sorted(unknown))}")
    out = {}
    for key, value in table.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise BadInput(f"{where}: {key} must be a number, not {value!r}")
        out[key] = float(value)
    return out


def load_rig(path: Path) -> Rig:
    """Read and check a rig file; BadInput naming the problem."""
    data = read_toml(path, "rig")
    where = f"rig file {path}"
    device = data.get("device", {})
    kind = device.get("kind")
    if kind not in ("sim", "can"):
        raise BadInput(f"{where}: [device] kind must be 'sim' or 'can', not {kind!r}")
    valve = ValveRange(**_floats(data.get("valve", {}), f"{where} [valve]", {"centre_v", "min_v", "max_v"}))
    if not valve.min_v < valve.centre_v < valve.max_v:
        raise BadInput(f"{where} [valve]: need min_v < centre_v < max_v")
    limits = SafetyLimits(
        **_floats(
            data.get("limits", {}),
            f"{where} [limits]",
            {"position_min_m", "position_max_m", "watchdog_s", "max_error_m", "stuck_vs", "stuck_deadband_v"},
        )
    )
    if not limits.position_min_m < limits.position_max_m:
        raise BadInput(f"{where} [limits]: need position_min_m < position_max_m")
    if limits.watchdog_s <= 0 or limits.max_error_m <= 0:
        raise BadInput(f"{where} [limits]: watchdog_s and max_error_m must be positive")
    if limits.stuck_vs <= 0 or not 0 <= limits.stuck_deadband_v < 1.0:
        raise BadInput(f"{where} [limits]: need stuck_vs > 0 (V s) and 0 <= stuck_deadband_v < 1 V")
    return Rig(kind=kind, name=device.get("name", Path(path).stem), valve=valve, limits=limits, raw=data, path=Path(path))


def default_rig_path(device_kind: str) -> Path:
    return calibrations_dir() / DEFAULT_RIGS[device_kind]


def resolve_rig(rig_path: Path | None, device_kind: str) -> Rig:
    """The rig named by --rig, or the shipped default for the device kind."""
    return load_rig(rig_path if rig_path is not None else default_rig_path(device_kind))

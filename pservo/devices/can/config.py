"""The ``[can]`` section of a rig file: bus, frame layout, timing, signal scaling.

Read from :attr:`pservo.store.rigfile.Rig.raw` (the common ``[device]``,
``[valve]`` and ``[limits]`` sections are read by ``load_rig``)::

    [can]
    interface = "udp_multicast"     # any python-can interface: virtual, socketcan, pcan, ...
    channel = "239.74.163.2"
    bitrate = 500000                # bit/s; passed to interfaces that take one
    layout = "dbc"                  # or "canopen" (CiA 401)
    mode = "free"                   # or "lockstep" (SYNC-driven, deterministic)
    sample_time_s = 0.001           # node's sensor period / physics step per SYNC
                                    # (lockstep: must equal the loop's sample time)
    heartbeat_period_s = 0.1        # node heartbeat (NODE_STATUS / 0x700 + node id)
    command_timeout_s = 0.1         # node centres its valve when commands stop this long
    reply_timeout_s = 0.05          # lockstep: longest wait for the tick's sensor frame
    open_timeout_s = 1.0            # first sensor frame must arrive within this
    max_delay_s = 0.025             # a measured command-to-sensor delay above this stops the run
    bus_options = { port = 43113 }  # extra keyword arguments for can.Bus

    [can.dbc]                       # layout = "dbc"
    file = "../can/analog-io-node.dbc"   # relative to the rig file
    command_message = "VALVE_CMD"   sensor_message = "AI_FRAME"
    sync_message = "SYNC"           control_message = "NODE_CTRL"
    status_message = "NODE_STATUS"

    [can.canopen]                   # layout = "canopen"
    eds = "../can/analog-io-node.eds"
    node_id = 5
    profile = 401                   # refused: a node whose 0x1000 low word differs
    vendor_id = 0x0                 # optional: refused, a node whose 0x1018 differs
    product_code = 0x1              #   (also revision)
    tpdo_mapping = [0x64010110, ...] # optional: written by SDO at connect (also rpdo_mapping)
    sdo_timeout_s = 0.5             # an SDO answer must come within this
    heartbeat_timeout_s = 0.35      # default 3 x heartbeat_period_s + 50 ms

    [can.signals.valve]             # physical = offset + gain * node value
    signal = "AO1_Voltage"          # (dbc)  or  index = 0x6411, subindex = 1 (canopen)
    gain = 1.0                      # V per node unit
    offset = 0.0
    [can.signals.position]  ...     # m per node unit
    [can.signals.p1] / [can.signals.p2]   (optional; Pa absolute per node unit)

"Node value" is what the layout carries: the DBC signal's physical value (its
DBC factor applied), or the CANopen object's raw integer.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from pservo.errors import BadInput
from pservo.store.schema import Num

LAYOUTS = ("dbc", "canopen")
MODES = ("free", "lockstep")
#: The quantities a rig maps to signals; valve and position are required.
QUANTITIES = ("valve", "position", "p1", "p2")
SENSORS = ("position", "p1", "p2")

_TOP_KEYS = {
    "interface", "channel", "bitrate", "layout", "mode", "sample_time_s", "heartbeat_period_s",
    "command_timeout_s", "reply_timeout_s", "open_timeout_s", "bus_options", "dbc", "canopen", "signals",
    "max_delay_s",
}


@dataclass(frozen=True)
class Scaling:
    """Linear map between a node value and a physical value: ``physical = offset + gain * node``."""

    gain: float = 1.0
    offset: float = 0.0

    def to_physical(self, node_value: float) -> float:
        return self.offset + self.gain * node_value

    def to_node(self, physical: float) -> float:
        return (physical - self.offset) / self.gain


@dataclass(frozen=True)
class SignalSpec:
    """Where one quantity travels: a DBC signal name or a CANopen object, and its scaling."""

    quantity: str
    scaling: Scaling
    signal: str | None = None  #: DBC signal name
    index: int | None = None  #: CANopen object index
    subindex: int = 0


@dataclass(frozen=True)
class CanConfig:
    interface: str
    channel: str
    layout: str
    mode: str = "free"
    bitrate: int = 500_000
    sample_time_s: float = 0.001
    heartbeat_period_s: float = 0.1
    command_timeout_s: float = 0.1
    reply_timeout_s: float = 0.05
    open_timeout_s: float = 1.0
    max_delay_s: float | None = 0.025  #: a measured command-to-sensor delay above this fails the device (None: not checked)
    bus_options: dict = field(default_factory=dict)
    signals: dict = field(default_factory=dict)  #: quantity -> SignalSpec
    dbc: dict = field(default_factory=dict)  #: the [can.dbc] table, with ``file`` resolved
    canopen: dict = field(default_factory=dict)  #: the [can.canopen] table, with ``eds`` resolved
    where: str = "[can]"  #: for messages: which file and section

    @property
    def lockstep(self) -> bool:
        return self.mode == "lockstep"

    def bus_kwargs(self) -> dict:
        """Keyword arguments for ``can.Bus``."""
        kwargs = {"interface": self.interface, "channel": self.channel, **self.bus_options}
        if self.interface not in ("virtual", "udp_multicast"):
            kwargs.setdefault("bitrate", self.bitrate)
        return kwargs


def _number(table: dict, key: str, where: str, default: float, positive: bool = True, high: float | None = None,
            unit: str = "") -> float:
    # through pservo.store.schema: finite, and a huge TOML integer is out of range, not an OverflowError
    spec = Num(unit, 0.0, high, low_open=True) if positive else Num(unit, None, high)
    return float(spec.check(table.get(key, default), key, where))


def _string(table: dict, key: str, where: str, default: str | None = None) -> str:
    value = table.get(key, default)
    if not isinstance(value, str) or not value:
        raise BadInput(f"{where}: {key} must be a non-empty string, not {value!r}")
    return value


def _table(table: dict, key: str, where: str) -> dict:
    value = table.get(key, {})
    if not isinstance(value, dict):
        raise BadInput(f"{where}: {key} must be a table")
    return value


def _signal(quantity: str, table: dict, layout: str, where: str) -> SignalSpec:
    where = f"{where} [can.signals.{quantity}]"
    allowed = {"gain", "offset", "signal"} if layout == "dbc" else {"gain", "offset", "index", "subindex"}
    unknown = set(table) - allowed
    if unknown:
        raise BadInput(f"{where}: unknown key(s) {', '.join(sorted(unknown))} for layout {layout!r}")
    gain = _number(table, "gain", where, 1.0, positive=False)
    if gain == 0:
        raise BadInput(f"{where}: gain must not be zero")
    scaling = Scaling(gain=gain, offset=_number(table, "offset", where, 0.0, positive=False))
    if layout == "dbc":
        return SignalSpec(quantity, scaling, signal=_string(table, "signal", where))
    index, subindex = table.get("index"), table.get("subindex", 0)
    for key, value, top in (("index", index, 0xFFFF), ("subindex", subindex, 0xFF)):
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= top:
            raise BadInput(f"{where}: {key} must be an integer 0..{top:#x}, not {value!r}")
    return SignalSpec(quantity, scaling, index=index, subindex=subindex)


def _resolve(base: Path | None, text: str) -> Path:
    path = Path(text).expanduser()
    if not path.is_absolute() and base is not None:
        path = base / path
    return path.resolve()


def parse_can_section(raw: dict, rig_path: Path | None = None) -> CanConfig:
    """Check the ``[can]`` table of a rig file (``raw`` is the whole file) and
    return a :class:`CanConfig`; BadInput naming the file, the key and the problem."""
    where = f"rig file {rig_path}" if rig_path is not None else "rig"
    section = raw.get("can")
    if not isinstance(section, dict):
        raise BadInput(f"{where}: a CAN rig needs a [can] section")
    unknown = set(section) - _TOP_KEYS
    if unknown:
        raise BadInput(f"{where} [can]: unknown key(s) {', '.join(sorted(unknown))}")
    here = f"{where} [can]"
    layout = section.get("layout")
    if layout not in LAYOUTS:
        raise BadInput(f"{here}: layout must be one of {', '.join(LAYOUTS)}, not {layout!r}")
    mode = section.get("mode", "free")
    if mode not in MODES:
        raise BadInput(f"{here}: mode must be one of {', '.join(MODES)}, not {mode!r}")
    bitrate = section.get("bitrate", 500_000)
    if isinstance(bitrate, bool) or not isinstance(bitrate, int) or bitrate <= 0:
        raise BadInput(f"{here}: bitrate must be a positive integer (bit/s), not {bitrate!r}")
    bus_options = _table(section, "bus_options", here)
    for key, value in bus_options.items():
        if key in ("interface", "channel") or not isinstance(value, (str, int, float, bool)):
            raise BadInput(f"{here}: bus_options.{key} must be a plain value and not interface/channel")
    channel = section.get("channel")
    if isinstance(channel, int) and not isinstance(channel, bool):
        channel = str(channel)
    base = rig_path.parent if rig_path is not None else None

    signals_table = _table(section, "signals", here)
    unknown = set(signals_table) - set(QUANTITIES)
    if unknown:
        raise BadInput(f"{here}: unknown signal(s) {', '.join(sorted(unknown))} (valid: {', '.join(QUANTITIES)})")
    signals = {}
    for quantity in QUANTITIES:
        if quantity in signals_table:
            entry = signals_table[quantity]
            if not isinstance(entry, dict):
                raise BadInput(f"{here}: signals.{quantity} must be a table")
            signals[quantity] = _signal(quantity, entry, layout, where)
        elif quantity in ("valve", "position"):
            raise BadInput(f"{here}: [can.signals.{quantity}] is required")

    dbc, canopen = {}, {}
    if layout == "dbc":
        dbc = dict(_table(section, "dbc", here))
        dbc["file"] = _resolve(base, _string(dbc, "file", f"{here} [can.dbc]"))
    else:
        canopen = dict(_table(section, "canopen", here))
        canopen["eds"] = _resolve(base, _string(canopen, "eds", f"{here} [can.canopen]"))
        node_id = canopen.get("node_id")
        if isinstance(node_id, bool) or not isinstance(node_id, int) or not 1 <= node_id <= 127:
            raise BadInput(f"{here} [can.canopen]: node_id must be an integer 1..127, not {node_id!r}")

    return CanConfig(
        interface=_string(section, "interface", here),
        channel=_string({"channel": channel}, "channel", here),
        layout=layout,
        mode=mode,
        bitrate=bitrate,
        sample_time_s=_number(section, "sample_time_s", here, 0.001, high=0.1, unit="s"),
        heartbeat_period_s=_number(section, "heartbeat_period_s", here, 0.1, high=10.0, unit="s"),
        command_timeout_s=_number(section, "command_timeout_s", here, 0.1, high=10.0, unit="s"),
        reply_timeout_s=_number(section, "reply_timeout_s", here, 0.05, high=10.0, unit="s"),
        open_timeout_s=_number(section, "open_timeout_s", here, 1.0, high=60.0, unit="s"),
        max_delay_s=_number(section, "max_delay_s", here, 0.025, high=10.0, unit="s"),
        bus_options=dict(bus_options),
        signals=signals,
        dbc=dbc,
        canopen=canopen,
        where=where,
    )

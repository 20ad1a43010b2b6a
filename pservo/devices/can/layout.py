"""Frame layouts: which CAN frames carry the valve command, the sensors, SYNC,
the start request and the node's heartbeat, and how their bytes encode values.

Like python-can's ``BusABC``: the public methods (physical units, scaling,
classification of received frames) are written once here; a layout fills in the
narrow byte-level hooks. Both the device (master side) and the emulator (node
side) use the same layout object, so the two ends cannot disagree.

Node states in heartbeats use the CANopen NMT codes for both layouts
(CiA 301: 0 boot-up, 4 stopped, 5 operational, 127 pre-operational).

Numbers: physical -> node value is the rig's linear scaling inverted; the
layout then rounds to the nearest count of the signal (cantools for DBC, Python
``round`` for CANopen integers) and clamps to what the signal can carry, so a
value within range comes back with an error of at most half a count (e.g. 6 um
of position for the shipped DBC rig, 9.4 um for the CANopen one) and an out of
range value saturates instead of wrapping.

References: CiA 301 v4.2 (CANopen application layer: NMT, SYNC, PDO mapping,
heartbeat), CiA 401 v3.0 (generic I/O modules: 0x6401, 0x6411, 0x6443/0x6444),
CiA 306 (EDS files), Vector's "DBC File Format Documentation" v1.0.5,
linux/can/error.h (SocketCAN error frames).
"""

from __future__ import annotations

import math
import struct
from abc import ABC, abstractmethod
from typing import NamedTuple

import can

from pservo.devices.can.config import SENSORS, CanConfig, SignalSpec
from pservo.errors import BadInput

NMT_STATES = {0: "boot-up", 4: "stopped", 5: "operational", 127: "pre-operational"}
OPERATIONAL = 5
#: NMT command specifiers (CiA 301), also the DBC layout's NODE_CTRL commands
NMT_START, NMT_STOP, NMT_PRE_OPERATIONAL, NMT_RESET_NODE, NMT_RESET_COMMUNICATION = 0x01, 0x02, 0x80, 0x81, 0x82
#: frame kinds a master sends, and the ones a node sends
MASTER_KINDS = ("command", "sync", "start", "sdo_request")
NODE_KINDS = ("sensors", "heartbeat", "emcy", "sdo_response")

#: SocketCAN error-frame class bit for bus-off (linux/can/error.h, CAN_ERR_BUSOFF).
CAN_ERR_BUSOFF = 0x00000040


class Received(NamedTuple):
    """A classified frame. ``kind``: command, sync, start (an NMT command: ``counter``
    is its specifier), sensors, heartbeat (``state`` 0 is a boot-up), emcy and
    sdo_request/sdo_response (``data`` the 8 bytes), bus_off, error, malformed."""

    kind: str
    counter: int = 0
    valve_v: float = math.nan  #: command: valve (V)
    values: dict | None = None  #: sensors: physical values (m, Pa)
    state: int = -1  #: heartbeat: NMT state
    data: bytes = b""  #: emcy, sdo_*: the frame's bytes


def bus_off_frame() -> can.Message:
    """An error frame reporting bus-off, as SocketCAN delivers it to every listener."""
    return can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, is_extended_id=False, dlc=8, data=bytes(8))


class Layout(ABC):
    """Encode and decode the frames of one I/O node in physical units (V, m, Pa)."""

    name = "layout"

    def __init__(self, config: CanConfig):
        self.config = config
        self.signals: dict[str, SignalSpec] = config.signals
        #: the sensor quantities this rig measures (position, and p1/p2 if mapped)
        self.sensor_quantities = tuple(q for q in SENSORS if q in self.signals)
        self._kinds: dict[int, str] = {}  # arbitration id -> frame kind, filled by subclasses
        self._extended: set[int] = set()  # ids sent as 29-bit (extended) frames

    # ids -------------------------------------------------------------------
    def _register(self, frame_id: int | None, kind: str, extended: bool = False) -> None:
        if frame_id is None:
            return
        if extended or frame_id > 0x7FF:
            self._extended.add(frame_id)
        if frame_id in self._kinds and self._kinds[frame_id] != kind:
            raise BadInput(f"{self.config.where} [can]: frame id {frame_id:#x} used for both {self._kinds[frame_id]} and {kind}")
        self._kinds[frame_id] = kind

    @property
    def has_start(self) -> bool:
        return self._start_id() is not None

    @property
    def has_sync(self) -> bool:
        return self._sync_id() is not None

    def ids_of(self, *kinds: str) -> frozenset[int]:
        """The arbitration ids of these kinds of frame, e.g. a side's own frames
        echoed back to it, which it can drop without decoding them."""
        return frozenset(fid for fid, kind in self._kinds.items() if kind in kinds)

    def frame_ids(self) -> dict[str, int]:
        """kind -> arbitration id, for descriptions."""
        return {kind: fid for fid, kind in self._kinds.items()}

    # master -> node ----------------------------------------------------------
    def command_frame(self, valve_v: float, counter: int = 0) -> can.Message:
        spec = self.signals["valve"]
        return self._message(self._command_id(), self._encode_command(spec.scaling.to_node(valve_v), counter & 0xFF))

    def sync_frame(self, counter: int) -> can.Message:
        return self._message(self._sync_id(), self._encode_sync(counter & 0xFF))

    def start_frame(self) -> can.Message:
        return self.nmt_frame(NMT_START)

    def nmt_frame(self, command: int) -> can.Message:
        """An NMT command (start, stop, pre-operational, resets) to this node."""
        return self._message(self._start_id(), self._encode_nmt(command))

    # node -> master ----------------------------------------------------------
    def sensor_frame(self, values: dict, counter: int = 0) -> can.Message:
        """values: quantity -> physical value (m, Pa); NaN is sent as the node's zero."""
        node = {}
        for quantity in self.sensor_quantities:
            value = values.get(quantity, math.nan)
            node[quantity] = self.signals[quantity].scaling.to_node(value) if math.isfinite(value) else 0.0
        return self._message(self._sensor_id(), self._encode_sensors(node, counter & 0xFF))

    def heartbeat_frame(self, state: int = OPERATIONAL, counter: int = 0) -> can.Message | None:
        fid = self._heartbeat_id()
        return None if fid is None else self._message(fid, self._encode_heartbeat(state, counter & 0xFF))

    # both sides ----------------------------------------------------------------
    def classify(self, msg: can.Message) -> Received | None:
        """What a received frame is, or None for frames of other ids (ignored)."""
        if msg.is_error_frame:
            return Received("bus_off" if msg.arbitration_id & CAN_ERR_BUSOFF else "error")
        if msg.is_remote_frame:
            return None
        kind = self._kinds.get(msg.arbitration_id)
        if kind is None or msg.is_extended_id != (msg.arbitration_id in self._extended):
            return None  # not ours: another id, or the same number in the other id format
        data = bytes(msg.data)
        try:
            if kind == "command":
                node_value, counter = self._decode_command(data)
                return Received(kind, counter=counter, valve_v=self.signals["valve"].scaling.to_physical(node_value))
            if kind == "sensors":
                values, counter = self._sensor_values(data)
                return Received(kind, counter=counter, values=values)
            if kind == "sync":
                return Received(kind, counter=self._decode_sync(data))
            if kind == "start":
                command = self._decode_nmt(data)
                return None if command is None else Received(kind, counter=command)
            if kind in ("emcy", "sdo_request", "sdo_response"):
                return Received(kind, data=data)
            if kind == "heartbeat":
                state, counter = self._decode_heartbeat(data)
                return Received(kind, counter=counter, state=state)
        except Exception:  # bytes from the bus are outside input: a frame we cannot read never stops us
            return Received("malformed")
        return None

    def _sensor_values(self, data: bytes) -> tuple[dict, int]:
        """Sensor frame -> (physical values, counter); layouts with a packed fast path override it."""
        node, counter = self._decode_sensors(data)
        return {q: self.signals[q].scaling.to_physical(v) for q, v in node.items()}, counter

    def _message(self, frame_id: int | None, data: bytes) -> can.Message:
        if frame_id is None:
            raise RuntimeError(f"layout {self.name} has no such frame")  # callers check has_sync/has_start
        return can.Message(arbitration_id=frame_id, data=data, is_extended_id=frame_id in self._extended)

    # hooks -------------------------------------------------------------------
    @abstractmethod
    def _command_id(self) -> int: ...

    @abstractmethod
    def _sensor_id(self) -> int: ...

    def _sync_id(self) -> int | None:
        return None

    def _start_id(self) -> int | None:
        return None

    def _heartbeat_id(self) -> int | None:
        return None

    @abstractmethod
    def _encode_command(self, node_value: float, counter: int) -> bytes: ...

    @abstractmethod
    def _decode_command(self, data: bytes) -> tuple[float, int]: ...

    @abstractmethod
    def _encode_sensors(self, node_values: dict, counter: int) -> bytes: ...

    @abstractmethod
    def _decode_sensors(self, data: bytes) -> tuple[dict, int]: ...

    def _encode_sync(self, counter: int) -> bytes:
        return bytes([counter])

    def _decode_sync(self, data: bytes) -> int:
        return data[0] if data else 0

    def _encode_nmt(self, command: int) -> bytes:
        raise NotImplementedError

    def _decode_nmt(self, data: bytes) -> int | None:
        """The NMT command a frame carries if it is addressed to this node, else None."""
        return None

    def _encode_heartbeat(self, state: int, counter: int) -> bytes:
        raise NotImplementedError

    def _decode_heartbeat(self, data: bytes) -> tuple[int, int]:
        raise NotImplementedError

    def describe(self) -> dict:
        return {"layout": self.name, "frame_ids": {k: hex(v) for k, v in self.frame_ids().items()}}


_CODES = {(1, False): "B", (1, True): "b", (2, False): "H", (2, True): "h", (4, False): "I", (4, True): "i",
          (8, False): "Q", (8, True): "q"}


class Packed:
    """Byte-aligned little-endian integer fields of one frame, packed and unpacked
    with one precompiled ``struct`` (no per-field Python objects on the hot path).
    ``fields``: (byte offset, byte size, signed) in the caller's order; :meth:`unpack`
    returns the raw integers in that order. ``Packed.of(...)`` is None when the
    fields do not fit that shape (the layout then uses its general codec)."""

    def __init__(self, frame_size: int, fields: list[tuple[int, int, bool]]):
        order = sorted(range(len(fields)), key=lambda i: fields[i][0])
        fmt, pos = "<", 0
        for i in order:
            offset, size, signed = fields[i]
            if offset < pos or (size, signed) not in _CODES:
                raise ValueError("fields overlap or have no struct code")
            fmt += "x" * (offset - pos) + _CODES[(size, signed)]
            pos = offset + size
        if pos > frame_size:
            raise ValueError("fields beyond the frame")
        fmt += "x" * (frame_size - pos)
        self.struct = struct.Struct(fmt)
        self.size = frame_size
        self._order = order
        self._inverse = [order.index(i) for i in range(len(fields))]
        self.bounds = [(-(1 << (8 * size - 1)), (1 << (8 * size - 1)) - 1) if signed else (0, (1 << (8 * size)) - 1)
                       for _, size, signed in fields]

    @classmethod
    def of(cls, frame_size: int, fields) -> "Packed | None":
        try:
            return cls(frame_size, list(fields))
        except ValueError:
            return None

    def unpack(self, data: bytes) -> list[int]:
        raw = self.struct.unpack_from(data)  # struct.error (a ValueError... no: its own) if too short
        return [raw[j] for j in self._inverse]

    def pack(self, values: list[int]) -> bytes:
        return self.struct.pack(*[values[i] for i in self._order])


def make_layout(config: CanConfig) -> Layout:
    """The layout the rig file names (``dbc`` or ``canopen``)."""
    if config.layout == "dbc":
        from pservo.devices.can.dbc import DbcLayout

        return DbcLayout(config)
    from pservo.devices.can.cia401 import Cia401Layout

    return Cia401Layout(config)

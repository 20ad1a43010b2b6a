"""The DBC layout: a generic analog I/O node described by a DBC file, read with cantools.

The rig file's ``[can.dbc]`` table names the messages (defaults match the shipped
``calibrations/can/analog-io-node.dbc``) and ``[can.signals.*]`` name the
signals; the DBC's own factor/offset turn raw counts into node units (V), the
rig's gain/offset turn those into physical units. Values outside a signal's
DBC range are clamped to it before encoding (cantools rounds to the nearest
count: quantisation is half a count).
"""

from __future__ import annotations

import cantools

from pservo.devices.can.config import CanConfig
from pservo.devices.can.layout import Layout, Packed
from pservo.errors import BadInput

MESSAGE_KEYS = {
    "command_message": "VALVE_CMD",
    "sensor_message": "AI_FRAME",
    "sync_message": "SYNC",
    "control_message": "NODE_CTRL",
    "status_message": "NODE_STATUS",
}
SIGNAL_KEYS = {"counter_signal": "Counter", "control_signal": "Command", "state_signal": "State"}
START = 1  #: NODE_CTRL Command value: start (the NMT command specifiers: 2 stop, 128 pre-operational, 129/130 resets)


def load_dbc(path):
    """cantools database from a DBC file; BadInput if missing or unreadable."""
    if not path.is_file():
        raise BadInput(f"DBC file {path} not found")
    try:
        return cantools.database.load_file(str(path), database_format="dbc", strict=True)
    except Exception as exc:  # cantools raises several parser error types
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise BadInput(f"DBC file {path} could not be read: {first}") from None


class DbcLayout(Layout):
    name = "dbc"

    def __init__(self, config: CanConfig):
        super().__init__(config)
        table = config.dbc
        where = f"{config.where} [can.dbc]"
        unknown = set(table) - set(MESSAGE_KEYS) - set(SIGNAL_KEYS) - {"file"}
        if unknown:
            raise BadInput(f"{where}: unknown key(s) {', '.join(sorted(unknown))}")
        self.path = table["file"]
        db = load_dbc(self.path)
        names = {key: table.get(key, default) for key, default in MESSAGE_KEYS.items()}
        self._sig = {key: table.get(key, default) for key, default in SIGNAL_KEYS.items()}

        def message(key: str, required: bool):
            name = names[key]
            try:
                return db.get_message_by_name(name)
            except KeyError:
                if required:
                    raise BadInput(f"DBC file {self.path}: no message {name!r} ({key} of the rig file)") from None
                return None

        self.command = message("command_message", True)
        self.sensors = message("sensor_message", True)
        lockstep = config.lockstep
        self.sync = message("sync_message", lockstep)
        self.control = message("control_message", lockstep)
        self.status = message("status_message", False)

        def require(msg, signal: str, what: str):
            if signal not in [s.name for s in msg.signals]:
                raise BadInput(f"DBC file {self.path}: message {msg.name} has no signal {signal!r} ({what})")
            return msg.get_signal_by_name(signal)

        self._valve_signal = require(self.command, self.signals["valve"].signal, "the valve")
        self._sensor_signals = {q: require(self.sensors, self.signals[q].signal, q).name for q in self.sensor_quantities}
        counter = self._sig["counter_signal"]
        if lockstep:
            require(self.sensors, counter, "the sample counter lockstep needs")
            require(self.sync, counter, "the SYNC counter lockstep needs")
        if self.control is not None:
            require(self.control, self._sig["control_signal"], "the node command")
        if self.status is not None:
            require(self.status, self._sig["state_signal"], "the node state")
        # every other signal of our messages is sent as its DBC initial value (or 0)
        # the values each signal can carry: its raw bits, narrowed by the DBC's [min|max]
        self._ranges = {}
        for msg in (self.command, self.sensors, self.sync, self.control, self.status):
            if msg is None:
                continue
            for s in msg.signals:
                if s.is_float:
                    raw_lo, raw_hi = -float("inf"), float("inf")
                else:
                    raw = (-(2 ** (s.length - 1)), 2 ** (s.length - 1) - 1) if s.is_signed else (0, 2**s.length - 1)
                    a, b = (s.conversion.raw_to_scaled(r, decode_choices=False) for r in raw)
                    raw_lo, raw_hi = min(a, b), max(a, b)
                lo = raw_lo if s.minimum is None else max(raw_lo, s.minimum)
                hi = raw_hi if s.maximum is None else min(raw_hi, s.maximum)
                self._ranges[(msg.name, s.name)] = (lo, hi)
        self._fast_command = self._packed(self.command)
        self._fast_sensors = self._packed(self.sensors)
        if self._fast_sensors is not None:
            names = [sig.name for sig in self.sensors.signals]
            self._sensor_fast = []
            for q, name in self._sensor_signals.items():
                sig, sc = self.sensors.get_signal_by_name(name), self.signals[q].scaling
                # physical = rig offset + rig gain * (DBC offset + DBC scale * raw)
                self._sensor_fast.append((q, names.index(name), sc.offset + sc.gain * sig.offset, sc.gain * sig.scale))
            counter = self._sig["counter_signal"]
            self._sensor_counter = names.index(counter) if counter in names else None
        for msg, kind in ((self.command, "command"), (self.sensors, "sensors"), (self.sync, "sync"), (self.control, "start"), (self.status, "heartbeat")):
            if msg is not None:
                self._register(msg.frame_id, kind, extended=msg.is_extended_frame)

    # encoding helpers ----------------------------------------------------------
    def _packed(self, msg):
        """(Packed, per-signal (name, scale, offset, lo, hi, default)) when every signal of ``msg``
        is a byte-aligned little-endian integer, else None (cantools does the work)."""
        fields, info = [], []
        for sig in msg.signals:
            if (sig.is_float or sig.byte_order != "little_endian" or sig.start % 8 or sig.length not in (8, 16, 32, 64)
                    or getattr(sig, "multiplexer_ids", None) or getattr(sig, "is_multiplexer", False)):
                return None
            fields.append((sig.start // 8, sig.length // 8, sig.is_signed))
            lo, hi = self._ranges[(msg.name, sig.name)]
            info.append((sig.name, sig.scale, sig.offset, lo, hi, sig.initial if sig.initial is not None else 0))
        packed = Packed.of(msg.length, fields)
        return None if packed is None else (packed, info)

    @staticmethod
    def _pack_fast(fast, values: dict) -> bytes:
        packed, info = fast
        raw = []
        for (name, scale, offset, lo, hi, default), (rlo, rhi) in zip(info, packed.bounds):
            value = min(hi, max(lo, values.get(name, default)))
            raw.append(min(rhi, max(rlo, round((value - offset) / scale))))
        return packed.pack(raw)

    def _encode(self, msg, values: dict) -> bytes:
        data = {}
        for s in msg.signals:
            lo, hi = self._ranges[(msg.name, s.name)]
            value = values.get(s.name, s.initial if s.initial is not None else 0)
            data[s.name] = min(hi, max(lo, value))
        # every signal is given and clamped to its range above, so cantools' strict
        # checks (which double the cost of an encode) can be left out
        return msg.encode(data, scaling=True, strict=False)

    def _decode(self, msg, data: bytes) -> dict:
        return msg.decode(data, decode_choices=False, scaling=True)

    def _counter(self, decoded: dict) -> int:
        return int(decoded.get(self._sig["counter_signal"], 0))

    # hooks ---------------------------------------------------------------------
    def _command_id(self) -> int:
        return self.command.frame_id

    def _sensor_id(self) -> int:
        return self.sensors.frame_id

    def _sync_id(self):
        return None if self.sync is None else self.sync.frame_id

    def _start_id(self):
        return None if self.control is None else self.control.frame_id

    def _heartbeat_id(self):
        return None if self.status is None else self.status.frame_id

    def _encode_command(self, node_value: float, counter: int) -> bytes:
        if self._fast_command is not None:
            return self._pack_fast(self._fast_command, {self._valve_signal.name: node_value, self._sig["counter_signal"]: counter})
        return self._encode(self.command, {self._valve_signal.name: node_value, self._sig["counter_signal"]: counter})

    def _decode_command(self, data: bytes) -> tuple[float, int]:
        decoded = self._decode(self.command, data)
        return float(decoded[self._valve_signal.name]), self._counter(decoded)

    def _encode_sensors(self, node_values: dict, counter: int) -> bytes:
        values = {self._sensor_signals[q]: v for q, v in node_values.items()}
        values[self._sig["counter_signal"]] = counter
        if self._fast_sensors is not None:
            return self._pack_fast(self._fast_sensors, values)
        return self._encode(self.sensors, values)

    def _sensor_values(self, data: bytes) -> tuple[dict, int]:
        if self._fast_sensors is None:
            return super()._sensor_values(data)
        raw = self._fast_sensors[0].unpack(data)
        values = {q: off + k * raw[i] for q, i, off, k in self._sensor_fast}
        return values, (int(raw[self._sensor_counter]) if self._sensor_counter is not None else 0)

    def _decode_sensors(self, data: bytes) -> tuple[dict, int]:
        decoded = self._decode(self.sensors, data)
        return {q: float(decoded[name]) for q, name in self._sensor_signals.items()}, self._counter(decoded)

    def _encode_sync(self, counter: int) -> bytes:
        return self._encode(self.sync, {self._sig["counter_signal"]: counter})

    def _decode_sync(self, data: bytes) -> int:
        if not data:  # a SYNC without its counter byte (CiA 301 allows both): counter 0
            return 0
        return self._counter(self._decode(self.sync, data))

    def _encode_nmt(self, command: int) -> bytes:
        return self._encode(self.control, {self._sig["control_signal"]: command})

    def _decode_nmt(self, data: bytes) -> int | None:
        return int(self._decode(self.control, data)[self._sig["control_signal"]])

    def _encode_heartbeat(self, state: int, counter: int) -> bytes:
        return self._encode(self.status, {self._sig["state_signal"]: state, self._sig["counter_signal"]: counter})

    def _decode_heartbeat(self, data: bytes) -> tuple[int, int]:
        decoded = self._decode(self.status, data)
        return int(decoded[self._sig["state_signal"]]), self._counter(decoded)

    def describe(self) -> dict:
        return {**super().describe(), "dbc": str(self.path)}

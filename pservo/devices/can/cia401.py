"""The CANopen layout: a CiA 401 analog I/O node, its object dictionary read from
an EDS file with the canopen library.

Objects (CiA 401): 0x6411 "write analogue output 16-bit" carries the valve,
0x6401 "read analogue input 16-bit" the position and pressures. The PDOs are
encoded here from the EDS's own mapping parameters (CiA 301 section 7.5.2.36:
each mapping entry is ``index << 16 | subindex << 8 | bit length``, objects packed
little-endian from bit 0 in entry order): the RPDO (default 1: COB-IDs from
0x1400/0x1600) carries the valve to the node, the TPDO (default 1: 0x1800/0x1A00)
the inputs to the master. Also CiA 301: SYNC (COB-ID from 0x1005, one counter
byte), NMT start (COB-ID 0, ``[0x01, node id]``), heartbeat (0x700 + node id,
the NMT state). Lockstep needs a sample counter in the TPDO (``counter_index``,
default 0x2001, a manufacturer object of the shipped EDS) echoing the SYNC counter.

We encode the PDOs ourselves rather than running canopen's ``Network`` (a
notifier thread per bus and SDO machinery) so that both ends are thread-free,
fast, and driven frame by frame; the object dictionary, data types and
``encode_raw``/``decode_raw`` are canopen's.
"""

from __future__ import annotations

import canopen
from canopen.objectdictionary import ODArray, ODRecord, ODVariable

from pservo.devices.can.config import CanConfig
from pservo.devices.can.layout import Layout, Packed
from pservo.errors import BadInput

NMT_START = 0x01
_KEYS = {"eds", "node_id", "rpdo", "tpdo", "counter_index", "profile", "vendor_id", "product_code", "revision",
         "rpdo_mapping", "tpdo_mapping", "sdo_timeout_s", "heartbeat_timeout_s"}
#: what a rig file may require of the node's identity (0x1018 sub 1..3)
IDENTITY_KEYS = {"vendor_id": 1, "product_code": 2, "revision": 3}


def load_eds(path, node_id: int):
    """canopen ObjectDictionary from an EDS/DCF file; BadInput if missing or unreadable."""
    if not path.is_file():
        raise BadInput(f"EDS file {path} not found")
    try:
        return canopen.objectdictionary.import_od(str(path), node_id)
    except Exception as exc:  # configparser, KeyError and ValueError from the EDS parser
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise BadInput(f"EDS file {path} could not be read: {first}") from None


def _variable(od, index: int, subindex: int, where: str) -> ODVariable:
    try:
        obj = od[index]
        var = obj[subindex] if isinstance(obj, (ODRecord, ODArray)) else obj
    except KeyError:
        raise BadInput(f"{where}: no object {index:#06x} sub {subindex} in the object dictionary") from None
    if not isinstance(var, ODVariable):
        raise BadInput(f"{where}: object {index:#06x} sub {subindex} is not a variable")
    return var


def _default(od, index: int, subindex: int, where: str) -> int:
    var = _variable(od, index, subindex, where)
    value = var.value if var.value is not None else var.default
    if not isinstance(value, int):
        raise BadInput(f"{where}: object {index:#06x} sub {subindex} has no integer value")
    return value


class _Pdo:
    """One PDO: its COB-ID and its mapped variables with their byte offsets."""

    def __init__(self, od, comm: int, mapping: int, where: str, *, entries: list[int] | None = None, cob_id: int | None = None):
        """The PDO as the EDS defines it, or with the given mapping ``entries`` and ``cob_id``."""
        cob_id = _default(od, comm, 1, where) if cob_id is None else cob_id
        if cob_id & 0x80000000:
            raise BadInput(f"{where}: PDO {comm:#06x} is disabled (COB-ID bit 31 set)")
        self.comm, self.mapping = comm, mapping
        self.cob_id = cob_id & 0x1FFFFFFF
        self.entries: list[tuple[ODVariable, int, int]] = []  # (variable, byte offset, byte size)
        if entries is None:
            entries = [_default(od, mapping, sub, where) for sub in range(1, _default(od, mapping, 0, where) + 1)]
        self.raw_entries = list(entries)
        offset = 0
        for entry in entries:
            if isinstance(entry, bool) or not isinstance(entry, int) or not 0 <= entry <= 0xFFFFFFFF:
                raise BadInput(f"{where}: PDO mapping entry {entry!r} is not a 32-bit integer")
            index, subindex, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
            var = _variable(od, index, subindex, where)
            if bits % 8 or bits != len(var):
                raise BadInput(f"{where}: mapping {entry:#010x} of {mapping:#06x} is not a whole object of whole bytes")
            self.entries.append((var, offset, bits // 8))
            offset += bits // 8
        if offset > 8:
            raise BadInput(f"{where}: PDO {mapping:#06x} maps {offset} bytes, more than a CAN frame's 8")
        self.size = offset
        self._where = {(v.index, v.subindex): i for i, (v, _, _) in enumerate(self.entries)}

    def position(self, index: int, subindex: int) -> int | None:
        return self._where.get((index, subindex))

    def encode(self, values: dict) -> bytes:
        """values: (index, subindex) -> raw integer; unmapped ones are sent as 0."""
        out = bytearray(self.size)
        for var, offset, size in self.entries:
            out[offset : offset + size] = var.encode_raw(values.get((var.index, var.subindex), 0))
        return bytes(out)

    def decode(self, data: bytes) -> dict:
        if len(data) < self.size:
            raise ValueError(f"PDO of {len(data)} bytes, expected {self.size}")
        return {(var.index, var.subindex): var.decode_raw(data[o : o + s]) for var, o, s in self.entries}


def _int_range(var: ODVariable) -> tuple[int, int]:
    bits = len(var)
    if var.data_type in canopen.objectdictionary.datatypes.SIGNED_TYPES:
        return -(2 ** (bits - 1)), 2 ** (bits - 1) - 1
    return 0, 2**bits - 1


class Cia401Layout(Layout):
    name = "canopen"

    def __init__(self, config: CanConfig):
        super().__init__(config)
        table = config.canopen
        where = f"{config.where} [can.canopen]"
        unknown = set(table) - _KEYS
        if unknown:
            raise BadInput(f"{where}: unknown key(s) {', '.join(sorted(unknown))}")
        self.path = table["eds"]
        self.node_id = table["node_id"]
        numbers = {}
        for key in ("rpdo", "tpdo"):
            n = table.get(key, 1)
            if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= 512:
                raise BadInput(f"{where}: {key} must be a PDO number 1..512, not {n!r}")
            numbers[key] = n
        od = load_eds(self.path, self.node_id)
        here = f"EDS file {self.path}"
        maps = {}
        for key in ("rpdo_mapping", "tpdo_mapping"):
            value = table.get(key)
            if value is not None and (not isinstance(value, list) or not value or len(value) > 8):
                raise BadInput(f"{where}: {key} must be a list of 1..8 mapping entries (index << 16 | sub << 8 | bits)")
            maps[key] = value
        self.profile = table.get("profile", 401)
        if isinstance(self.profile, bool) or not isinstance(self.profile, int) or not 0 <= self.profile <= 0xFFFF:
            raise BadInput(f"{where}: profile must be a CiA profile number (e.g. 401), not {self.profile!r}")
        self.identity = {}
        for key in IDENTITY_KEYS:
            value = table.get(key)
            if value is not None:
                if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= 0xFFFFFFFF:
                    raise BadInput(f"{where}: {key} must be a 32-bit integer, not {value!r}")
                self.identity[key] = value
        self.sdo_timeout_s = table.get("sdo_timeout_s", 0.5)
        self.heartbeat_timeout_s = table.get("heartbeat_timeout_s")
        for key in ("sdo_timeout_s", "heartbeat_timeout_s"):
            value = getattr(self, key)
            if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0):
                raise BadInput(f"{where}: {key} must be a positive time (s), not {value!r}")
        self.rpdo = _Pdo(od, 0x1400 + numbers["rpdo"] - 1, 0x1600 + numbers["rpdo"] - 1, here + f" / {where} rpdo_mapping", entries=maps["rpdo_mapping"])
        self.tpdo = _Pdo(od, 0x1800 + numbers["tpdo"] - 1, 0x1A00 + numbers["tpdo"] - 1, here + f" / {where} tpdo_mapping", entries=maps["tpdo_mapping"])
        self.mapping_given = {k: v is not None for k, v in maps.items()}
        self.sync_id = _default(od, 0x1005, 0, here) & 0x7FF if 0x1005 in od else 0x80
        self.heartbeat_id = 0x700 + self.node_id

        def mapped(pdo: _Pdo, quantity: str, what: str):
            spec = self.signals[quantity]
            if pdo.position(spec.index, spec.subindex) is None:
                raise BadInput(f"{here}: object {spec.index:#06x} sub {spec.subindex} ({quantity}) is not mapped in the {what}")
            var = _variable(od, spec.index, spec.subindex, here)
            if var.data_type not in canopen.objectdictionary.datatypes.INTEGER_TYPES:
                raise BadInput(f"{here}: object {spec.index:#06x} sub {spec.subindex} ({quantity}) is not an integer")
            return (spec.index, spec.subindex), _int_range(var)

        self._valve_key, self._valve_range = mapped(self.rpdo, "valve", "RPDO")
        self._sensor_keys = {q: mapped(self.tpdo, q, "TPDO") for q in self.sensor_quantities}
        counter = table.get("counter_index", 0x2001)
        self._counter_key = (counter, 0) if self.tpdo.position(counter, 0) is not None else None
        if config.lockstep and self._counter_key is None:
            raise BadInput(f"{here}: lockstep needs the sample counter object {counter:#06x} mapped in the TPDO")
        self._build_packed()
        self._register(self.rpdo.cob_id, "command")
        self._register(self.tpdo.cob_id, "sensors")
        self._register(self.sync_id, "sync")
        self._register(0x000, "start")
        self._register(self.heartbeat_id, "heartbeat")
        self.emcy_id = (_default(od, 0x1014, 0, here) & 0x7FF) if 0x1014 in od else 0x80 + self.node_id
        self._register(self.emcy_id, "emcy")
        self._register(0x600 + self.node_id, "sdo_request")
        self._register(0x580 + self.node_id, "sdo_response")
        self.od = od

    def _build_packed(self) -> None:
        """The PDOs' precompiled structs (None where a mapping does not fit one)."""
        def packed(pdo: _Pdo):
            fields = [(offset, size, var.data_type in canopen.objectdictionary.datatypes.SIGNED_TYPES)
                      for var, offset, size in pdo.entries]
            ok = all(var.data_type in canopen.objectdictionary.datatypes.INTEGER_TYPES for var, _, _ in pdo.entries)
            return Packed.of(pdo.size, fields) if ok else None

        self._tp, self._rp = packed(self.tpdo), packed(self.rpdo)
        self._tp_sensors = [(q, self.tpdo.position(*key), self.signals[q].scaling) for q, (key, _) in self._sensor_keys.items()]
        self._tp_counter = self.tpdo.position(*self._counter_key) if self._counter_key is not None else None
        self._rp_valve = self.rpdo.position(*self._valve_key)

    @staticmethod
    def _raw(value: float, bounds: tuple[int, int]) -> int:
        lo, hi = bounds
        return min(hi, max(lo, round(value)))

    # hooks -----------------------------------------------------------------
    def _command_id(self) -> int:
        return self.rpdo.cob_id

    def _sensor_id(self) -> int:
        return self.tpdo.cob_id

    def _sync_id(self) -> int:
        return self.sync_id

    def _start_id(self) -> int:
        return 0x000

    def _heartbeat_id(self) -> int:
        return self.heartbeat_id

    def _encode_command(self, node_value: float, counter: int) -> bytes:
        if self._rp is not None:
            raw = [0] * len(self.rpdo.entries)
            raw[self._rp_valve] = self._raw(node_value, self._valve_range)
            return self._rp.pack(raw)
        return self.rpdo.encode({self._valve_key: self._raw(node_value, self._valve_range)})

    def _decode_command(self, data: bytes) -> tuple[float, int]:
        if self._rp is not None:
            return float(self._rp.unpack(data)[self._rp_valve]), 0
        return float(self.rpdo.decode(data)[self._valve_key]), 0

    def _sensor_values(self, data: bytes) -> tuple[dict, int]:
        if self._tp is None:
            return super()._sensor_values(data)
        raw = self._tp.unpack(data)
        values = {q: sc.offset + sc.gain * raw[i] for q, i, sc in self._tp_sensors}
        return values, (raw[self._tp_counter] if self._tp_counter is not None else 0)

    def _encode_sensors(self, node_values: dict, counter: int) -> bytes:
        if self._tp is not None:
            raw = [0] * len(self.tpdo.entries)
            for q, i, _ in self._tp_sensors:
                raw[i] = self._raw(node_values[q], self._sensor_keys[q][1])
            if self._tp_counter is not None:
                raw[self._tp_counter] = counter
            return self._tp.pack(raw)
        raw = {key: self._raw(node_values[q], bounds) for q, (key, bounds) in self._sensor_keys.items()}
        if self._counter_key is not None:
            raw[self._counter_key] = counter
        return self.tpdo.encode(raw)

    def _decode_sensors(self, data: bytes) -> tuple[dict, int]:
        raw = self.tpdo.decode(data)
        counter = int(raw[self._counter_key]) if self._counter_key is not None else 0
        return {q: float(raw[key]) for q, (key, _) in self._sensor_keys.items()}, counter

    def _encode_nmt(self, command: int) -> bytes:
        return bytes([command, self.node_id])

    def _decode_nmt(self, data: bytes) -> int | None:
        # an NMT command addressed to this node or to all nodes (node id 0)
        return data[0] if len(data) >= 2 and data[1] in (0, self.node_id) else None

    def _encode_heartbeat(self, state: int, counter: int) -> bytes:
        return bytes([state & 0x7F])

    def _decode_heartbeat(self, data: bytes) -> tuple[int, int]:
        return data[0] & 0x7F, 0

    def remap(self, which: str, entries: list[int], cob_id: int) -> None:
        """Use the node's present mapping and COB-ID of its RPDO or TPDO (the node
        side after a master remapped it by SDO). BadInput if the pservo signals are
        no longer in it."""
        old = getattr(self, which)
        new = _Pdo(self.od, old.comm, old.mapping, f"node {self.node_id} {which}", entries=entries, cob_id=cob_id)
        if which == "rpdo" and new.position(*self._valve_key) is None:
            raise BadInput(f"node {self.node_id}: the RPDO no longer maps the valve")
        if which == "tpdo" and any(new.position(*key) is None for key, _ in self._sensor_keys.values()):
            raise BadInput(f"node {self.node_id}: the TPDO no longer maps every sensor")
        if which == "tpdo" and self._counter_key is not None and new.position(*self._counter_key) is None:
            self._counter_key = None
        kind = "command" if which == "rpdo" else "sensors"
        setattr(self, which, new)
        self._build_packed()
        if new.cob_id != old.cob_id:
            self._kinds.pop(old.cob_id, None)
            self._extended.discard(old.cob_id)
            self._register(new.cob_id, kind)
        setattr(self, which, new)

    def describe(self) -> dict:
        return {**super().describe(), "eds": str(self.path), "node_id": self.node_id,
                "rpdo_mapping": [hex(e) for e in self.rpdo.raw_entries], "tpdo_mapping": [hex(e) for e in self.tpdo.raw_entries]}

"""The node side of CANopen (CiA 301): an object dictionary with live values,
the NMT state machine, an SDO server (expedited and segmented) and the EMCY
producer, for the emulated CiA 401 I/O node.

Written from CiA 301 v4.2 (sections 7.2.4 SDO, 7.2.7 EMCY, 7.2.8 NMT, 7.5.2
object dictionary); the object dictionary itself (indices, data types, access,
defaults) is the shipped EDS read by the ``canopen`` library. No threads: the
emulator hands every received frame to :meth:`CanopenNode.handle` and sends
what it returns through ``send``.

NMT (CiA 301 7.3.2): power-on and both resets send the boot-up frame
(0x700 + id, one byte 0x00) and enter PRE-OPERATIONAL; "start" enters
OPERATIONAL (PDOs run), "stop" STOPPED (only NMT and heartbeat), "enter
pre-operational" PRE-OPERATIONAL (SDO, SYNC, EMCY, no PDO). Reset node restores
every object to its EDS default, reset communication the communication profile
area 0x1000..0x1FFF.

SDO server (client -> node on 0x600 + id, answers on 0x580 + id): initiate
upload/download expedited (up to 4 bytes) and segmented (7 bytes a segment,
toggle bit checked), abort both ways. Block transfer is not offered (abort
0x05040001). Writes to the PDO parameters (0x1400..0x1BFF) are refused outside
PRE-OPERATIONAL (0x08000022), as CiA 301 allows a node to.

EMCY (0x80 + id, 8 bytes): error code (u16), error register 0x1001 (u8), five
manufacturer bytes; each error is pushed onto the pre-defined error field 0x1003
(newest at sub 1, at most its highest sub). An EMCY with code 0x0000 ("error
reset") is sent when the last error clears.
"""

from __future__ import annotations

import struct

import canopen
from canopen.objectdictionary import ODArray, ODRecord, ODVariable
from canopen.objectdictionary import datatypes as dt

# NMT states (heartbeat byte) and commands (CiA 301 7.2.8.3.1)
BOOT_UP, STOPPED, OPERATIONAL, PRE_OPERATIONAL = 0, 4, 5, 127
NMT_START, NMT_STOP, NMT_PRE_OPERATIONAL, NMT_RESET_NODE, NMT_RESET_COMMUNICATION = 0x01, 0x02, 0x80, 0x81, 0x82
NMT_COMMANDS = {
    NMT_START: "start", NMT_STOP: "stop", NMT_PRE_OPERATIONAL: "enter pre-operational",
    NMT_RESET_NODE: "reset node", NMT_RESET_COMMUNICATION: "reset communication",
}

# SDO abort codes (CiA 301 table 22)
ABORT_TOGGLE = 0x05030000
ABORT_TIMEOUT = 0x05040000
ABORT_COMMAND = 0x05040001
ABORT_UNSUPPORTED_ACCESS = 0x06010000
ABORT_WRITE_ONLY = 0x06010001
ABORT_READ_ONLY = 0x06010002
ABORT_NO_OBJECT = 0x06020000
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_PDO_LENGTH = 0x06040042
ABORT_LENGTH = 0x06070010
ABORT_LENGTH_HIGH = 0x06070012
ABORT_LENGTH_LOW = 0x06070013
ABORT_NO_SUBINDEX = 0x06090011
ABORT_VALUE = 0x06090030
ABORT_GENERAL = 0x08000000
ABORT_STATE = 0x08000022
ABORT_TEXT = {
    ABORT_TOGGLE: "toggle bit not alternated", ABORT_TIMEOUT: "SDO protocol timed out",
    ABORT_COMMAND: "command specifier not valid or unknown", ABORT_UNSUPPORTED_ACCESS: "unsupported access to an object",
    ABORT_WRITE_ONLY: "attempt to read a write-only object", ABORT_READ_ONLY: "attempt to write a read-only object",
    ABORT_NO_OBJECT: "object does not exist in the object dictionary",
    ABORT_NOT_MAPPABLE: "object cannot be mapped to the PDO",
    ABORT_PDO_LENGTH: "the mapped objects would exceed the PDO length",
    ABORT_LENGTH: "data type does not match, length of service parameter does not match",
    ABORT_LENGTH_HIGH: "length of service parameter too high", ABORT_LENGTH_LOW: "length of service parameter too low",
    ABORT_NO_SUBINDEX: "sub-index does not exist", ABORT_VALUE: "invalid value for parameter",
    ABORT_GENERAL: "general error", ABORT_STATE: "data cannot be transferred because of the present device state",
}

# EMCY error codes (CiA 301 table 21, CiA 401) and error register bits (0x1001)
EMCY_ERROR_RESET = 0x0000
EMCY_SENSOR = 0x7300  # additional modules: sensor
EMCY_COMMUNICATION = 0x8100
EMCY_ERROR_PASSIVE = 0x8120
EMCY_HEARTBEAT = 0x8130
EMCY_BUS_OFF_RECOVERED = 0x8140
EMCY_RPDO_TIMEOUT = 0x8250
EMCY_TEXT = {
    EMCY_ERROR_RESET: "error reset / no error", 0x1000: "generic error", 0x5000: "device hardware",
    EMCY_SENSOR: "sensor", EMCY_COMMUNICATION: "communication", 0x8110: "CAN overrun (objects lost)",
    EMCY_ERROR_PASSIVE: "CAN in error passive mode", EMCY_HEARTBEAT: "life guard or heartbeat error",
    EMCY_BUS_OFF_RECOVERED: "recovered from bus off", 0x8210: "PDO not processed due to length error",
    EMCY_RPDO_TIMEOUT: "RPDO timeout",
}
REG_GENERIC, REG_COMMUNICATION, REG_PROFILE = 0x01, 0x10, 0x20


def emcy_text(code: int) -> str:
    """The CiA 301 name of an EMCY error code (by its exact code, else its class)."""
    for key in (code, code & 0xFF00, code & 0xF000):
        if key in EMCY_TEXT and (key or not code):
            return EMCY_TEXT[key]
    return "unknown error"


def abort_text(code: int) -> str:
    return ABORT_TEXT.get(code, "unknown abort code")


class SdoAbort(Exception):
    def __init__(self, code: int):
        super().__init__(f"{code:#010x} {abort_text(code)}")
        self.code = code


def variables(od):
    """Every variable of an object dictionary, (index, subindex) -> ODVariable."""
    out = {}
    for index in sorted(od.indices if hasattr(od, "indices") else od):
        obj = od[index]
        if isinstance(obj, ODVariable):
            out[(obj.index, 0)] = obj
        else:
            for sub in sorted(obj.subindices):
                out[(obj.index, sub)] = obj[sub]
    return out


def _is_integer(var: ODVariable) -> bool:
    return var.data_type in dt.INTEGER_TYPES or var.data_type == dt.BOOLEAN


def _default_bytes(var: ODVariable) -> bytes:
    value = var.value if var.value is not None else var.default
    if value is None:
        return b"" if var.data_type in (dt.VISIBLE_STRING, dt.OCTET_STRING, dt.UNICODE_STRING, dt.DOMAIN) else var.encode_raw(0)
    return var.encode_raw(value)


class CanopenNode:
    """A CANopen slave's state and protocols over ``od`` (a canopen ObjectDictionary).

    ``send(arbitration_id, data)`` puts one frame on the bus. ``on_state(old, new)``
    is called on every NMT state change; ``on_written(index, subindex)`` after
    every successful SDO download."""

    def __init__(self, od, node_id: int, send, *, on_state=None, on_written=None, on_read=None):
        self.od = od
        self.on_read = on_read
        self.node_id = node_id
        self._send = send
        self.on_state = on_state
        self.on_written = on_written
        self.vars = variables(od)
        self.values: dict[tuple[int, int], bytes] = {}
        self.state = BOOT_UP
        self._transfer = None  # ongoing segmented transfer: dict
        self._errors: dict[int, int] = {}  # active error code -> register bits
        self.stats = {"sdo_requests": 0, "sdo_aborts": 0, "emcy": 0, "nmt": 0}
        self._reset(range(0x0000, 0x10000))

    # ids ------------------------------------------------------------------
    @property
    def sdo_rx_id(self) -> int:
        return 0x600 + self.node_id

    @property
    def sdo_tx_id(self) -> int:
        return 0x580 + self.node_id

    @property
    def heartbeat_id(self) -> int:
        return 0x700 + self.node_id

    @property
    def emcy_id(self) -> int:
        return self.get(0x1014, 0) & 0x7FF if (0x1014, 0) in self.vars else 0x80 + self.node_id

    # values -----------------------------------------------------------------
    def get(self, index: int, subindex: int = 0):
        """The decoded value of an object (int, bool, str or bytes)."""
        var = self.vars[(index, subindex)]
        raw = self.values[(index, subindex)]
        if var.data_type in (dt.OCTET_STRING, dt.DOMAIN):
            return raw
        if var.data_type == dt.VISIBLE_STRING:
            return raw.decode("ascii", "replace")
        return var.decode_raw(raw)

    def set(self, index: int, subindex: int, value) -> None:
        """Set an object's value from the application (no access check)."""
        var = self.vars[(index, subindex)]
        if isinstance(value, (bytes, bytearray)):
            self.values[(index, subindex)] = bytes(value)
        elif isinstance(value, str):
            self.values[(index, subindex)] = value.encode("ascii")
        else:
            self.values[(index, subindex)] = var.encode_raw(value)

    def _reset(self, area) -> None:
        for key, var in self.vars.items():
            if key[0] in area:
                self.values[key] = _default_bytes(var)

    # NMT ---------------------------------------------------------------------
    @property
    def operational(self) -> bool:
        return self.state == OPERATIONAL

    def _enter(self, state: int) -> None:
        old, self.state = self.state, state
        if self.on_state is not None and old != state:
            self.on_state(old, state)

    def power_on(self) -> None:
        """Initialisation: every object to its default, boot-up frame, PRE-OPERATIONAL."""
        self._reset(range(0x0000, 0x10000))
        self._boot()

    def _boot(self) -> None:
        self._transfer = None
        self._enter(BOOT_UP)
        self._send(self.heartbeat_id, bytes([BOOT_UP]))
        self._enter(PRE_OPERATIONAL)

    def nmt(self, command: int) -> None:
        """An NMT command addressed to this node (or to all)."""
        self.stats["nmt"] += 1
        if command == NMT_START:
            self._enter(OPERATIONAL)
        elif command == NMT_STOP:
            self._transfer = None
            self._enter(STOPPED)
        elif command == NMT_PRE_OPERATIONAL:
            self._enter(PRE_OPERATIONAL)
        elif command == NMT_RESET_NODE:
            self._reset(range(0x0000, 0x10000))
            self._boot()
        elif command == NMT_RESET_COMMUNICATION:
            self._reset(range(0x1000, 0x2000))
            self._boot()

    def heartbeat_frame(self) -> bytes:
        return bytes([self.state & 0x7F])

    def handle_nmt_frame(self, data: bytes) -> bool:
        """COB-ID 0: [command, node id]; True if it was addressed to us."""
        if len(data) < 2 or data[1] not in (0, self.node_id) or data[0] not in NMT_COMMANDS:
            return False
        self.nmt(data[0])
        return True

    # EMCY --------------------------------------------------------------------
    def raise_error(self, code: int, register_bits: int, info: bytes = b"") -> None:
        """An error occurred: error register, pre-defined error field, EMCY (not when STOPPED)."""
        if code in self._errors:
            return
        self._errors[code] = register_bits | REG_GENERIC
        self._update_register()
        self._push_history(code, info)
        self._emcy(code, info)

    def clear_error(self, code: int) -> None:
        if self._errors.pop(code, None) is None:
            return
        self._update_register()
        if not self._errors:
            self._emcy(EMCY_ERROR_RESET, b"")

    def has_error(self, code: int) -> bool:
        return code in self._errors

    @property
    def active_errors(self) -> dict:
        return dict(self._errors)

    def _update_register(self) -> None:
        register = 0
        for bits in self._errors.values():
            register |= bits
        if (0x1001, 0) in self.vars:
            self.set(0x1001, 0, register)

    def _push_history(self, code: int, info: bytes) -> None:
        if (0x1003, 0) not in self.vars:
            return
        slots = max(sub for (i, sub) in self.vars if i == 0x1003)
        entries = [self.get(0x1003, s) for s in range(1, min(self.get(0x1003, 0), slots) + 1)]
        extra = int.from_bytes(info[:2].ljust(2, b"\0"), "little")
        entries = [(extra << 16) | code, *entries][:slots]
        for s, value in enumerate(entries, start=1):
            self.set(0x1003, s, value)
        self.set(0x1003, 0, len(entries))

    def _emcy(self, code: int, info: bytes) -> None:
        if self.state == STOPPED:
            return
        register = self.get(0x1001, 0) if (0x1001, 0) in self.vars else 0
        self.stats["emcy"] += 1
        self._send(self.emcy_id, struct.pack("<HB", code, register) + info[:5].ljust(5, b"\0"))

    # SDO server ------------------------------------------------------------------
    def handle_sdo_frame(self, data: bytes) -> None:
        """One SDO request (0x600 + id); answers or aborts. Not served when STOPPED."""
        if self.state not in (PRE_OPERATIONAL, OPERATIONAL):
            return
        if len(data) != 8:
            return  # CiA 301: SDO frames have 8 bytes; a shorter one is not a request
        self.stats["sdo_requests"] += 1
        index, sub = struct.unpack_from("<HB", data, 1)
        if (data[0] >> 5) in (0, 3):  # a segment carries data, not an index: name the transfer's object
            index, sub = (self._transfer["index"], self._transfer["sub"]) if self._transfer else (0, 0)
        try:
            reply = self._sdo(data)
        except SdoAbort as abort:
            self._transfer = None
            self.stats["sdo_aborts"] += 1
            index, sub = getattr(abort, "where", (index, sub))
            reply = struct.pack("<BHBI", 0x80, index, sub, abort.code)
        if reply is not None:
            self._send(self.sdo_tx_id, reply)

    def _sdo(self, data: bytes) -> bytes | None:
        ccs = data[0] >> 5
        if data[0] == 0x80:  # abort from the client
            self._transfer = None
            return None
        if ccs == 2:  # initiate upload
            return self._initiate_upload(*struct.unpack_from("<HB", data, 1))
        if ccs == 3:  # upload segment
            return self._upload_segment(data)
        if ccs == 1:  # initiate download
            return self._initiate_download(data)
        if ccs == 0:  # download segment
            return self._download_segment(data)
        raise SdoAbort(ABORT_COMMAND)

    def _lookup(self, index: int, sub: int) -> ODVariable:
        if (index, sub) in self.vars:
            return self.vars[(index, sub)]
        if any(i == index for (i, _) in self.vars):
            raise SdoAbort(ABORT_NO_SUBINDEX)
        raise SdoAbort(ABORT_NO_OBJECT)

    def _initiate_upload(self, index: int, sub: int) -> bytes:
        self._transfer = None
        var = self._lookup(index, sub)
        if "r" not in var.access_type and var.access_type != "const":
            raise SdoAbort(ABORT_WRITE_ONLY)
        if self.on_read is not None:
            self.on_read(index, sub)
        raw = self.values[(index, sub)]
        if 0 < len(raw) <= 4:
            n = 4 - len(raw)
            return struct.pack("<BHB", 0x43 | (n << 2), index, sub) + raw.ljust(4, b"\0")
        self._transfer = {"up": True, "index": index, "sub": sub, "data": raw, "pos": 0, "toggle": 0}
        return struct.pack("<BHBI", 0x41, index, sub, len(raw))

    def _segment_toggle(self, data: bytes) -> int:
        t = self._transfer
        toggle = (data[0] >> 4) & 1
        if toggle != t["toggle"]:
            abort = SdoAbort(ABORT_TOGGLE)
            abort.where = (t["index"], t["sub"])
            raise abort
        t["toggle"] ^= 1
        return toggle

    def _upload_segment(self, data: bytes) -> bytes:
        t = self._transfer
        if t is None or not t["up"]:
            raise SdoAbort(ABORT_COMMAND)
        toggle = self._segment_toggle(data)
        chunk = t["data"][t["pos"] : t["pos"] + 7]
        t["pos"] += len(chunk)
        last = t["pos"] >= len(t["data"])
        if last:
            self._transfer = None
        return bytes([(toggle << 4) | ((7 - len(chunk)) << 1) | int(last)]) + chunk.ljust(7, b"\0")

    def _check_write(self, index: int, sub: int, var: ODVariable) -> None:
        if "w" not in var.access_type:
            raise SdoAbort(ABORT_READ_ONLY)
        if 0x1400 <= index <= 0x1BFF and self.state != PRE_OPERATIONAL:
            raise SdoAbort(ABORT_STATE)

    def _initiate_download(self, data: bytes) -> bytes:
        self._transfer = None
        index, sub = struct.unpack_from("<HB", data, 1)
        var = self._lookup(index, sub)
        self._check_write(index, sub, var)
        expedited, sized = data[0] & 0x02, data[0] & 0x01
        if expedited:
            size = 4 - ((data[0] >> 2) & 0x3) if sized else len(_default_bytes(var)) or 4
            self._store(index, sub, var, bytes(data[4 : 4 + size]))
            return struct.pack("<BHB", 0x60, index, sub) + bytes(4)
        size = struct.unpack_from("<I", data, 4)[0] if sized else None
        if size is not None and _is_integer(var) and size != len(var) // 8:
            raise SdoAbort(ABORT_LENGTH_HIGH if size > len(var) // 8 else ABORT_LENGTH_LOW)
        self._transfer = {"up": False, "index": index, "sub": sub, "data": b"", "size": size, "toggle": 0}
        return struct.pack("<BHB", 0x60, index, sub) + bytes(4)

    def _download_segment(self, data: bytes) -> bytes:
        t = self._transfer
        if t is None or t["up"]:
            raise SdoAbort(ABORT_COMMAND)
        toggle = self._segment_toggle(data)
        n = (data[0] >> 1) & 0x7
        t["data"] += bytes(data[1 : 8 - n])
        if data[0] & 0x01:  # last segment
            self._transfer = None
            index, sub = t["index"], t["sub"]
            if t["size"] is not None and len(t["data"]) != t["size"]:
                abort = SdoAbort(ABORT_LENGTH)
                abort.where = (index, sub)
                raise abort
            try:
                self._store(index, sub, self.vars[(index, sub)], t["data"])
            except SdoAbort as abort:
                abort.where = (index, sub)
                raise
        return bytes([0x20 | (toggle << 4)]) + bytes(7)

    def _store(self, index: int, sub: int, var: ODVariable, raw: bytes) -> None:
        if _is_integer(var):
            size = len(var) // 8
            if len(raw) != size:
                raise SdoAbort(ABORT_LENGTH_HIGH if len(raw) > size else ABORT_LENGTH_LOW)
            value = var.decode_raw(raw)
            if var.data_type == dt.BOOLEAN and raw[0] > 1:
                raise SdoAbort(ABORT_VALUE)
            self._validate(index, sub, value)
        self.values[(index, sub)] = bytes(raw)
        if index == 0x1003 and sub == 0:  # 0 written: the error history is cleared
            for key in self.vars:
                if key[0] == 0x1003 and key[1] > 0:
                    self.values[key] = bytes(len(self.values[key]))
        if self.on_written is not None:
            self.on_written(index, sub)

    def _validate(self, index: int, sub: int, value: int) -> None:
        """CiA 301's rules for the PDO parameters: mapping only while the PDO is
        disabled and sub 0 = 0, entries of existing mappable objects, at most 64 bits."""
        if 0x1600 <= index <= 0x17FF or 0x1A00 <= index <= 0x1BFF:
            comm = index - 0x200
            if (comm, 1) in self.vars and not self.get(comm, 1) & 0x80000000:
                raise SdoAbort(ABORT_STATE)  # the PDO must be disabled to change its mapping
            if sub == 0:
                entries = [self.get(index, s) for s in range(1, value + 1) if (index, s) in self.vars]
                if len(entries) != value:
                    raise SdoAbort(ABORT_VALUE)
                bits = 0
                for entry in entries:
                    target = self.vars.get((entry >> 16, (entry >> 8) & 0xFF))
                    if target is None or not target.pdo_mappable or len(target) != (entry & 0xFF):
                        raise SdoAbort(ABORT_NOT_MAPPABLE)
                    bits += entry & 0xFF
                if bits > 64:
                    raise SdoAbort(ABORT_PDO_LENGTH)
            elif self.get(index, 0) != 0:
                raise SdoAbort(ABORT_STATE)  # sub 0 must be 0 while entries change
        if index == 0x1003 and sub == 0 and value != 0:
            raise SdoAbort(ABORT_VALUE)  # only 0 (clear the history) may be written

    def pdo_entries(self, mapping_index: int) -> list[int]:
        """The mapping entries of a PDO as they are now."""
        return [self.get(mapping_index, s) for s in range(1, self.get(mapping_index, 0) + 1)]


def load_node_od(path, node_id: int):
    """canopen ObjectDictionary from the EDS (see cia401.load_eds for the checked version)."""
    return canopen.objectdictionary.import_od(str(path), node_id)

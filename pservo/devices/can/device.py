"""``can``: a rig over python-can (the master side of the I/O node).

Two modes, named by the rig file's ``[can] mode``:

- ``free`` (real rigs, the separate-process emulator): the node sends a sensor
  frame every sample period; :meth:`read` drains the bus without blocking and
  returns the latest values, ``Sample.age`` = wall time since the latest sensor
  frame was received (the interface's receive timestamp when it is on the wall
  clock, else the time we took it off the bus).
- ``lockstep`` (deterministic tests): like a SYNC-driven CANopen node.
  :meth:`command` sends the valve frame and a SYNC with counter k; the node
  applies the command, steps one sample time and answers with a sensor frame
  whose counter echoes k. :meth:`read` waits (at most ``reply_timeout_s``) for
  that frame; a missing or late one leaves the previous values, and
  ``Sample.age`` = (ticks since the last fresh frame) x ``sample_time_s``, so
  the watchdog sees the same ages on every run. ``Sample.t`` = tick x sample time.

Opening sends the layout's start request (NMT start / NODE_CTRL), repeated
every 50 ms, and waits up to ``open_timeout_s`` for the first sensor frame:
DeviceError if none comes. A lockstep tick whose answer is lost costs
``reply_timeout_s`` of wall time, so keep it short where frames may be lost.

Another master on the bus (a second pservo driving the same rig) is caught by
its command or SYNC frames: any frame of those ids whose bytes are not among
the last ``_SENT_KEPT`` we sent (echoes of ours are) counts, and
``_OTHER_MASTER_FRAMES`` of them fail the device (DeviceError: the run stops
as failed). From then on this client sends nothing, not even the centre
command: the other master is driving the valve, and a second voice would
fight it.

Only frames with the layout's ids are used; others are ignored (counted). A
bus-off error frame (SocketCAN's CAN_ERR_BUSOFF) or a failing send raises
DeviceError. The valve-centre command is sent on every close (the base class's
``close`` calls ``centre``), and before giving up when the node never answers.
"""

from __future__ import annotations

import math
import time
from collections import Counter, deque

import can

from pservo.devices.base import Device, Sample, ValveRange
from pservo.devices.can.config import CanConfig, parse_can_section
from pservo.devices.can.layout import (
    MASTER_KINDS, NMT_PRE_OPERATIONAL, NMT_RESET_COMMUNICATION, NMT_STATES, OPERATIONAL, Layout, Received, make_layout,
)
from pservo.errors import BadInput, DeviceError

_START_RETRY_S = 0.05  # start request repeated this often while the node has not answered
_DRAIN_MAX = 10_000  # frames taken off the bus per read at most (a flood cannot hang the loop)
_SENT_KEPT = 512  # our latest command/SYNC frames remembered, to recognise their echoes
_OTHER_MASTER_FRAMES = 3  # frames of another master that fail the device
_RESET_RETRY_S = 0.3  # NMT reset communication repeated this often until the boot-up comes
_PROBE_S = 0.1  # free mode: a delay probe (SYNC) this often
_LATE_PROBES = 3  # delay measurements in a row above max_delay_s that fail the device


# Linux socket options (linux/in.h, linux/in6.h): with them at 0 a socket bound to
# INADDR_ANY:port hears only the multicast groups it joined itself, not every group
# any socket of the host joined on that port (the default, 1).
_IP_MULTICAST_ALL = 49
_IPV6_MULTICAST_ALL = 29


def _only_own_group(bus: can.BusABC) -> None:
    """udp_multicast on Linux: make the channel (the group) what separates two buses
    on one port, as one would expect, rather than the port alone. Best effort: the
    socket is python-can's private attribute, and other systems lack the option."""
    import socket

    sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    if sock is None:
        return
    try:
        if sock.family == socket.AF_INET6:
            sock.setsockopt(socket.IPPROTO_IPV6, _IPV6_MULTICAST_ALL, 0)
        else:
            sock.setsockopt(socket.IPPROTO_IP, _IP_MULTICAST_ALL, 0)
    except OSError:
        pass


def open_bus(config: CanConfig) -> can.BusABC:
    """``can.Bus`` for the rig; BadInput for an unknown interface, DeviceError if it cannot be opened.
    A ``udp_multicast`` bus hears only its own group (see :func:`_only_own_group`)."""
    kwargs = config.bus_kwargs()
    try:
        bus = can.Bus(**kwargs)
        if config.interface == "udp_multicast":
            _only_own_group(bus)
        return bus
    except NotImplementedError as exc:  # can.CanInterfaceNotImplementedError is one
        if "unknown interface" in str(exc).lower():
            raise BadInput(f"{config.where} [can]: python-can has no interface {config.interface!r}") from None
        raise DeviceError(f"CAN interface {config.interface!r} is not usable here: {exc}") from None
    except ImportError as exc:
        raise DeviceError(f"CAN interface {config.interface!r} cannot be loaded: {exc}") from None
    except (can.CanError, OSError, ValueError, TypeError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise DeviceError(f"CAN interface {config.interface!r} channel {config.channel!r} cannot be opened: {first}") from None


class SdoError(DeviceError):
    """An SDO transfer the node aborted (``code``) or did not answer."""

    def __init__(self, message: str, code: int | None = None, timeout: bool = False):
        super().__init__(message)
        self.code = code
        self.timeout = timeout


class CanDevice(Device):
    """The rig's I/O node on a CAN bus. ``bus``: an open python-can bus to use
    (not shut down on close), else one is opened from the config."""

    kind = "can"
    virtual_clock = False

    def __init__(
        self,
        config: CanConfig,
        valve: ValveRange | None = None,
        *,
        bus: can.BusABC | None = None,
        layout: Layout | None = None,
        rig=None,
    ):
        super().__init__(valve)
        self.rig = rig  #: the rig description it was opened from, if any
        self.config = config
        self.layout = layout if layout is not None else make_layout(config)
        # our own frames, which udp_multicast (and a loopback interface) hands back to us:
        # dropped before decoding (a few us each, one per tick)
        self._own_ids = self.layout.ids_of(*MASTER_KINDS)
        self._yielded = False  # another master drives the rig: this client sends nothing more
        self._master_ids = self.layout.ids_of("command", "sync")
        # the command and SYNC frames we sent lately, to tell their echoes from another master's
        self._sent: deque[tuple[int, bytes]] = deque()
        self._sent_count: Counter = Counter()
        self._own_bus = bus is None
        self._bus = bus if bus is not None else open_bus(config)
        self._ts = config.sample_time_s
        self._t0 = time.monotonic()
        self._values = {q: math.nan for q in ("position", "p1", "p2")}
        self._have = False
        self._last_fresh = -math.inf  # monotonic time of the latest sensor frame (free mode)
        self._tick = 0  # lockstep: SYNCs sent
        self._fresh_tick = -1  # lockstep: tick of the latest fresh frame
        self._failure: str | None = None  # a bus failure already reported
        self._cmd_counter = 0
        self.stats = {"frames": 0, "sensor_frames": 0, "ignored": 0, "foreign": 0, "malformed": 0, "stale": 0,
                      "error_frames": 0, "other_master": 0}
        # foreign: ignored frames of other ids; other_master: command/SYNC frames we did not send
        self.node_state: int | None = None
        self._node_seen = -math.inf
        self.node_info: dict = {}  #: what the node said about itself (SDO, CANopen): recorded in describe()
        self._booted = False  # a boot-up frame came (after our reset)
        self._started = False  # the node answered the start: from here on heartbeat and EMCY are watched
        self._sdo_reply: bytes | None = None
        self._sync_sent: dict[int, float] = {}  # SYNC counter -> monotonic send time (delay measurement)
        self._next_probe = 0.0
        self._probe_counter = 0
        self.delay_s = math.nan  #: the latest measured command-to-sensor delay (s)
        self.delay_max_s = math.nan  #: the largest one
        self._late_probes = 0
        self.emcy: list[tuple[float, int, int]] = []  #: EMCY received: (monotonic time, code, error register)
        self._hb_timeout = self._heartbeat_timeout()
        self._startup_frames: tuple = ()
        self.trace = None  #: the CAN trace writer (start_trace), if any
        self.trace_path = None
        # the frames of the start-up (reset, boot-up, SDO, start): the head of every trace
        self._startup: list[can.Message] | None = []
        try:
            self._connect()
        except BaseException:
            self._abandon()
            raise

    # opening and closing ------------------------------------------------------
    def _heartbeat_timeout(self) -> float | None:
        """Longest gap between node heartbeats before the link counts as lost (None: not watched)."""
        if self.layout._heartbeat_id() is None:
            return None
        given = getattr(self.layout, "heartbeat_timeout_s", None)
        return given if given is not None else 3.0 * self.config.heartbeat_period_s + 0.05

    def _connect(self) -> None:
        """CANopen: reset the node's communication and wait for its boot-up, read and
        check who it is, configure it by SDO; then (both layouts) ask it to start
        and wait for its first sensor frame (tick 0)."""
        if self.layout.name == "canopen":
            self._boot_node()
            self._identify()
            self._configure()
        deadline = time.monotonic() + self.config.open_timeout_s
        next_start = time.monotonic()
        while not self._have:
            now = time.monotonic()
            if self.layout.has_start and now >= next_start:  # again until answered: a frame may be lost
                self._send(self.layout.start_frame())
                next_start = now + _START_RETRY_S
            remaining = min(deadline, next_start) - now if self.layout.has_start else deadline - now
            if now >= deadline:
                where = f"{self.config.interface} {self.config.channel!r}"
                if self.stats["foreign"] or self.stats["malformed"]:  # a node talks, in another layout
                    raise DeviceError(
                        f"frames arrive on {where} ({self.stats['foreign']} of other ids, {self.stats['malformed']} "
                        f"malformed) but none is a sensor frame of this rig's layout within "
                        f"{self.config.open_timeout_s:g} s: do the node (or `pservo emulate --rig`) and --rig "
                        "describe the same frames?"
                    )
                raise DeviceError(
                    f"no sensor frame from the CAN node on {where} "
                    f"within {self.config.open_timeout_s:g} s (is the rig or `pservo emulate` running?)"
                )
            self._take(self._recv(max(0.0, remaining)))
            self._check_bus()
        self._fresh_tick = 0
        self._started = True
        self._startup_frames = tuple(self._startup or ())
        self._startup = None
        self._node_seen = time.monotonic()  # heartbeats are watched from here on
        self._next_probe = time.monotonic()

    def _boot_node(self) -> None:
        """NMT reset communication until the node's boot-up frame (0x700 + id, 0x00) comes."""
        deadline = time.monotonic() + self.config.open_timeout_s
        next_reset = time.monotonic()
        while not self._booted:
            now = time.monotonic()
            if now >= deadline:
                where = f"{self.config.interface} {self.config.channel!r}"
                if self.stats["foreign"] or self.stats["malformed"]:
                    raise DeviceError(
                        f"frames arrive on {where} but no boot-up from CANopen node {self.layout.node_id} within "
                        f"{self.config.open_timeout_s:g} s of NMT reset communication: do the node (or `pservo "
                        "emulate --rig`) and --rig describe the same node id and layout?"
                    )
                raise DeviceError(
                    f"no sensor frame and no boot-up from CANopen node {self.layout.node_id} on {where} within "
                    f"{self.config.open_timeout_s:g} s of NMT reset communication "
                    "(is the rig or `pservo emulate` running?)"
                )
            if now >= next_reset:
                self._send(self.layout.nmt_frame(NMT_RESET_COMMUNICATION))
                next_reset = now + _RESET_RETRY_S
            self._take(self._recv(max(0.0, min(deadline, next_reset) - now)))
            self._check_bus()

    def _identify(self) -> None:
        """SDO: device type and identity; refuse a node the rig file does not name."""
        lay = self.layout
        info = self.node_info
        device_type = int.from_bytes(self.sdo_upload(0x1000, 0)[:4], "little")
        info["device_type"] = f"{device_type:#010x}"
        profile = device_type & 0xFFFF
        info["profile"] = profile
        identity = {}
        highest = self.sdo_upload(0x1018, 0)[0]
        for key, sub in (("vendor_id", 1), ("product_code", 2), ("revision", 3), ("serial", 4)):
            if sub <= highest:
                identity[key] = int.from_bytes(self.sdo_upload(0x1018, sub)[:4], "little")
        info["identity"] = {k: f"{v:#010x}" for k, v in identity.items()}
        for index, key in ((0x1008, "device_name"), (0x1009, "hardware_version"), (0x100A, "software_version")):
            try:
                info[key] = self.sdo_upload(index, 0).decode("ascii", "replace").rstrip("\0")
            except SdoError:
                pass  # optional objects
        where = f"CANopen node {lay.node_id} on {self.config.interface} {self.config.channel!r}"
        if profile != lay.profile:
            raise DeviceError(
                f"{where} is a CiA {profile} device (0x1000 = {device_type:#010x}); the rig file names a CiA "
                f"{lay.profile} node: refusing to drive it"
            )
        for key, want in lay.identity.items():
            if identity.get(key) != want:
                got = identity.get(key)
                raise DeviceError(
                    f"{where}: identity {key} is {'missing' if got is None else f'{got:#010x}'}, the rig file "
                    f"names {want:#010x}: refusing to drive it"
                )

    def _configure(self) -> None:
        """SDO: what the run relies on (docs/can.md): PDO mapping if the rig file gives
        one, transmission types (SYNC in lockstep, event timer in free mode), heartbeat
        producer time, analogue input interrupts, output error mode = centre value."""
        lay = self.layout
        od = lay.od
        ts_ms = self.config.sample_time_s * 1e3
        for which in ("rpdo", "tpdo"):
            pdo = getattr(lay, which)
            if lay.mapping_given[f"{which}_mapping"]:
                self._sdo_write(pdo.comm, 1, pdo.cob_id | 0x80000000)  # disabled while it is remapped
                self._sdo_write(pdo.mapping, 0, 0)
                for sub, entry in enumerate(pdo.raw_entries, start=1):
                    self._sdo_write(pdo.mapping, sub, entry)
                self._sdo_write(pdo.mapping, 0, len(pdo.raw_entries))
                self._sdo_write(pdo.comm, 1, pdo.cob_id)
            self._sdo_write(pdo.comm, 2, 1 if self.config.lockstep else 0xFF)
        if not self.config.lockstep:
            if abs(ts_ms - round(ts_ms)) > 1e-9 or round(ts_ms) < 1:
                raise BadInput(f"{self.config.where} [can]: sample_time_s {self.config.sample_time_s:g} s is not a whole number "
                               "of ms, which a CANopen event timer (0x1800 sub 5) needs")
            self._sdo_write(lay.tpdo.comm, 5, round(ts_ms), optional=True)
        self._sdo_write(0x1017, 0, round(self.config.heartbeat_period_s * 1e3))
        self._sdo_write(0x6423, 0, 0 if self.config.lockstep else 1, optional=True)
        centre = lay.signals["valve"].scaling.to_node(self.valve.centre_v)
        self._sdo_write(0x6443, 1, 1, optional=True)  # 1: switch to the error value on a communication fault
        self._sdo_write(0x6444, 1, round(centre), optional=True)
        self.node_info["configured"] = True

    def _sdo_write(self, index: int, sub: int, value, *, optional: bool = False):
        """SDO download of one object, encoded by its EDS data type; ``optional``
        objects missing from the EDS are skipped."""
        from pservo.devices.can.cia401 import _variable

        try:
            var = _variable(self.layout.od, index, sub, "EDS")
        except BadInput:
            if optional:
                return None
            raise
        self.sdo_download(index, sub, var.encode_raw(value))
        return None

    # SDO client -----------------------------------------------------------------------
    def _sdo_exchange(self, request: bytes, what: str) -> bytes:
        """Send one SDO request, wait for the node's answer (SdoError on abort or timeout)."""
        self._sdo_reply = None
        self._send(can.Message(arbitration_id=0x600 + self.layout.node_id, data=request, is_extended_id=False))
        timeout = self.layout.sdo_timeout_s
        deadline = time.monotonic() + timeout
        while self._sdo_reply is None:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                abort = bytes([0x80]) + request[1:4] + (0x05040000).to_bytes(4, "little")
                self._send(can.Message(arbitration_id=0x600 + self.layout.node_id, data=abort, is_extended_id=False))
                raise SdoError(f"SDO {what}: no answer from node {self.layout.node_id} within {timeout:g} s", timeout=True)
            self._take(self._recv(remaining))
            self._check_bus()
        reply = self._sdo_reply
        if reply[0] == 0x80:
            from pservo.devices.can.node import abort_text

            code = int.from_bytes(reply[4:8], "little")
            raise SdoError(f"SDO {what}: node {self.layout.node_id} aborted with {code:#010x} ({abort_text(code)})", code=code)
        return reply

    def sdo_upload(self, index: int, sub: int) -> bytes:
        """Read one object by SDO (expedited or segmented); its bytes."""
        what = f"upload of {index:#06x} sub {sub}"
        head = index.to_bytes(2, "little") + bytes([sub])
        reply = self._sdo_exchange(bytes([0x40]) + head + bytes(4), what)
        if reply[0] >> 5 != 2 or reply[1:4] != head:
            raise SdoError(f"SDO {what}: unexpected answer {reply.hex()}")
        if reply[0] & 0x02:  # expedited
            n = (reply[0] >> 2) & 0x3 if reply[0] & 0x01 else 0
            return bytes(reply[4 : 8 - n])
        size = int.from_bytes(reply[4:8], "little") if reply[0] & 0x01 else None
        data, toggle = b"", 0
        while True:
            seg = self._sdo_exchange(bytes([0x60 | toggle << 4]) + bytes(7), what)
            if seg[0] >> 5 != 0 or (seg[0] >> 4) & 1 != toggle:
                raise SdoError(f"SDO {what}: segment out of order {seg.hex()}")
            data += seg[1 : 8 - ((seg[0] >> 1) & 0x7)]
            if seg[0] & 0x01:
                break
            toggle ^= 1
        if size is not None and len(data) != size:
            raise SdoError(f"SDO {what}: {len(data)} bytes, the node announced {size}")
        return data

    def sdo_download(self, index: int, sub: int, data: bytes) -> None:
        """Write one object by SDO (expedited up to 4 bytes, else segmented)."""
        what = f"download of {index:#06x} sub {sub}"
        head = index.to_bytes(2, "little") + bytes([sub])
        if len(data) <= 4:
            reply = self._sdo_exchange(bytes([0x23 | (4 - len(data)) << 2]) + head + data.ljust(4, b"\0"), what)
            if reply[0] >> 5 != 3:
                raise SdoError(f"SDO {what}: unexpected answer {reply.hex()}")
            return
        reply = self._sdo_exchange(bytes([0x21]) + head + len(data).to_bytes(4, "little"), what)
        if reply[0] >> 5 != 3:
            raise SdoError(f"SDO {what}: unexpected answer {reply.hex()}")
        toggle = 0
        for pos in range(0, len(data), 7):
            chunk = data[pos : pos + 7]
            last = pos + 7 >= len(data)
            cmd = toggle << 4 | (7 - len(chunk)) << 1 | int(last)
            reply = self._sdo_exchange(bytes([cmd]) + chunk.ljust(7, b"\0"), what)
            if reply[0] >> 5 != 1 or (reply[0] >> 4) & 1 != toggle:
                raise SdoError(f"SDO {what}: unexpected segment answer {reply.hex()}")
            toggle ^= 1

    def _abandon(self) -> None:
        """Opening failed: still send the centre command (unless another master
        drives the rig), then release the bus."""
        if not self._yielded:
            try:
                self._bus.send(self.layout.command_frame(self.valve.centre_v), timeout=self.config.command_timeout_s)
            except Exception:  # the bus may be the reason we are here
                pass
        self._closed = True
        self.stop_trace()
        self._close()

    # the CAN trace -------------------------------------------------------------------
    def start_trace(self, run_path, suffix: str = ".blf"):
        """Record every frame sent and received from now on in a python-can log
        beside ``run_path`` (BLF for ``.blf``, ASC for ``.asc``), until
        :meth:`stop_trace` or close. Returns the trace's path."""
        from pathlib import Path

        self.stop_trace()
        path = Path(run_path).with_suffix(suffix)
        self.trace = can.Logger(str(path))
        self.trace_path = str(path)
        for msg in self._startup_frames:  # the connection's frames first: reset, boot-up, SDO, start
            self._log(msg)
        return path

    def _keep(self, msg: can.Message) -> None:
        """A start-up frame, kept for the head of the trace (until the start, at most 5000)."""
        if self._started or len(self._startup) >= 5000:
            self._startup = None if self._started else self._startup
            return
        self._startup.append(msg)

    def _log(self, msg: can.Message) -> None:
        """One frame into the trace. BLF numbers channels (a name's trailing digits, which
        for e.g. a test bus's name overflow its 16 bits): frames go in on channel 0. A
        frame the writer refuses is counted, never a reason to stop the run."""
        if msg.channel is not None and not isinstance(msg.channel, int):
            msg.channel = None
        try:
            self.trace.on_message_received(msg)
        except Exception:
            self.stats["trace_errors"] = self.stats.get("trace_errors", 0) + 1

    def stop_trace(self) -> None:
        if self.trace is not None:
            trace, self.trace = self.trace, None
            try:
                trace.stop()
            except Exception:  # the trace is a record: losing its tail must not fail the run
                pass

    def _close(self) -> None:
        if self._own_bus:
            try:
                self._bus.shutdown()
            except Exception:  # shutting down a failed bus must not hide why it failed
                pass

    def close(self) -> None:
        if self._closed:
            return
        try:
            try:
                self.centre()
                if self.layout.name == "canopen" and not self._yielded and self._failure is None:
                    # the node's outputs go to their error value (centre) and its PDOs stop
                    self._send(self.layout.nmt_frame(NMT_PRE_OPERATIONAL))
            finally:
                self._closed = True
                self.stop_trace()
                self._close()
        except DeviceError:
            if self._failure is None:  # a new failure while centring: report it
                raise

    # bus I/O --------------------------------------------------------------------
    def _send(self, msg: can.Message) -> None:
        if msg.arbitration_id in self._master_ids:
            key = (msg.arbitration_id, bytes(msg.data))
            self._sent.append(key)
            self._sent_count[key] += 1
            if len(self._sent) > _SENT_KEPT:
                old = self._sent.popleft()
                self._sent_count[old] -= 1
                if not self._sent_count[old]:
                    del self._sent_count[old]
        if self.trace is not None:
            msg.timestamp = time.time()
            self._log(msg)
        elif self._startup is not None:
            msg.timestamp = time.time()
            self._keep(msg)
        try:
            # A send blocked longer than the node's command timeout is a failed bus:
            # by then the node has centred the valve by itself.
            self._bus.send(msg, timeout=self.config.command_timeout_s)
        except (can.CanError, OSError) as exc:
            self._failure = self._failure or f"CAN send failed: {exc}"
            raise DeviceError(f"CAN bus {self.config.channel!r}: send failed: {exc}") from None

    def _recv(self, timeout: float) -> can.Message | None:
        try:
            msg = self._bus.recv(timeout)
            if msg is not None:
                if self.trace is not None:
                    self._log(msg)
                elif self._startup is not None:
                    self._keep(msg)
            return msg
        except (can.CanError, OSError) as exc:
            self._failure = self._failure or f"CAN receive failed: {exc}"
            raise DeviceError(f"CAN bus {self.config.channel!r}: receive failed: {exc}") from None

    def _arrival(self, msg: can.Message) -> float:
        """Monotonic time the frame arrived: from its receive timestamp if that is on the
        wall clock (virtual, udp_multicast, socketcan), else now."""
        now_wall, now = time.time(), time.monotonic()
        ts = msg.timestamp
        if ts and 0.0 <= now_wall - ts < 60.0:
            return now - (now_wall - ts)
        return now

    def _take(self, msg: can.Message | None) -> None:
        if msg is None:
            return
        self.stats["frames"] += 1
        if msg.arbitration_id in self._own_ids and not msg.is_error_frame:
            self.stats["ignored"] += 1  # our own frame echoed back (or the same id in the other format)
            if msg.arbitration_id in self._master_ids and (msg.arbitration_id, bytes(msg.data)) not in self._sent_count:
                self._other_master()
            return
        got: Received | None = self.layout.classify(msg)
        if got is None or got.kind in MASTER_KINDS:  # others' frames, or our own echoed back
            self.stats["ignored"] += 1
            if got is None:
                self.stats["foreign"] += 1
            return
        if got.kind == "bus_off":
            self.stats["error_frames"] += 1
            self._failure = self._failure or "bus-off"
            return
        if got.kind == "error":
            self.stats["error_frames"] += 1
            return
        if got.kind == "malformed":
            self.stats["malformed"] += 1
            return
        if got.kind == "heartbeat":
            self._heartbeat(got.state, self._arrival(msg))
            return
        if got.kind == "sdo_response":
            self._sdo_reply = got.data
            return
        if got.kind == "emcy":
            self._emergency(got.data)
            return
        # sensors
        arrival = self._arrival(msg)
        sent = self._sync_sent.pop(got.counter, None) if got.counter else None
        if sent is not None:
            self._measured_delay(arrival - sent)
        if self.config.lockstep and self._have:
            if got.counter != self._counter(self._tick):
                self.stats["stale"] += 1  # an answer to an earlier SYNC, arriving late
                return
            self._fresh_tick = self._tick
        self._values.update(got.values)
        self._have = True
        self._last_fresh = arrival
        self.stats["sensor_frames"] += 1

    def _heartbeat(self, state: int, arrival: float) -> None:
        self.node_state = state
        self._node_seen = max(self._node_seen, arrival)
        if state == 0:
            self._booted = True
            if self._started:
                self._fail("the node sent a boot-up frame during the run (it was reset: power, its watchdog, or another master)")
        elif self._started and state != OPERATIONAL:
            self._fail(f"the node left OPERATIONAL: its heartbeat says {NMT_STATES.get(state, str(state))}")

    def _emergency(self, data: bytes) -> None:
        from pservo.devices.can.node import emcy_text

        if len(data) < 3:
            return
        code, register = int.from_bytes(data[:2], "little"), data[2]
        self.emcy.append((time.monotonic(), code, register))
        if code != 0 and self._booted:
            self._fail(f"the node sent EMCY {code:#06x} ({emcy_text(code)}), error register {register:#04x}")

    def _measured_delay(self, delay: float) -> None:
        self.delay_s = delay
        if not delay <= self.delay_max_s:
            self.delay_max_s = delay
        limit = self.config.max_delay_s
        if limit is None:
            return
        # a dead time shows in every probe; one late frame of a busy host does not fail the run
        self._late_probes = self._late_probes + 1 if delay > limit else 0
        if self._late_probes >= _LATE_PROBES:
            self._fail(f"command-to-sensor delay {delay * 1e3:.1f} ms ({_LATE_PROBES} measurements in a row) exceeds "
                       f"the rig file's max_delay_s {limit * 1e3:g} ms")

    def _fail(self, reason: str) -> None:
        if self._failure is None:
            self._failure = reason

    def _other_master(self) -> None:
        """A command or SYNC frame that is not one of ours: another client drives this rig."""
        self.stats["other_master"] += 1
        if self.stats["other_master"] >= _OTHER_MASTER_FRAMES and self._failure is None:
            self._yielded = True  # from now on send nothing, not even centre: the other master drives
            self._failure = (
                f"another client is commanding this rig ({self.stats['other_master']} command/SYNC frames "
                "this one did not send): only one pservo may drive a rig"
            )

    def _check_heartbeat(self) -> None:
        """After the bus was drained: the latest heartbeat's arrival no older than the timeout."""
        if self._started and self._hb_timeout is not None and self._failure is None:
            gap = time.monotonic() - self._node_seen
            if gap > self._hb_timeout:
                self._fail(f"heartbeat lost: none from the node for {gap:.2f} s (timeout {self._hb_timeout:g} s)")

    def _check_bus(self) -> None:
        if self._failure is not None:
            raise DeviceError(f"CAN bus {self.config.channel!r}: {self._failure}")

    @staticmethod
    def _counter(tick: int) -> int:
        """SYNC counter of a tick: 1..255 (0 is the answer to the start request)."""
        return 0 if tick == 0 else (tick - 1) % 255 + 1

    # Device hooks -------------------------------------------------------------------
    def _read(self) -> Sample:
        self._check_bus()
        if self.config.lockstep:
            deadline = time.monotonic() + self.config.reply_timeout_s
            while self._fresh_tick < self._tick:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self._take(self._recv(remaining))
                self._check_bus()
            self._drain()
            self._check_heartbeat()
            age = (self._tick - self._fresh_tick) * self._ts
            t = self._tick * self._ts
        else:
            self._drain()
            self._check_heartbeat()
            now = time.monotonic()
            age = now - self._last_fresh
            t = now - self._t0
        self._check_bus()
        v = self._values
        return Sample(t=t, position=v["position"], p1=v["p1"], p2=v["p2"], age=age)

    def _drain(self) -> None:
        for _ in range(_DRAIN_MAX):
            msg = self._recv(0.0)
            if msg is None:
                return
            self._take(msg)

    def _write(self, valve_v: float) -> None:
        if self._yielded:  # another master drives the rig: centring from here would fight it
            if valve_v == self.valve.centre_v:
                return  # deliberately not sent (module docstring)
            self._check_bus()
        if self._failure is not None and valve_v != self.valve.centre_v:
            self._check_bus()  # a failed bus: refuse anything but centre
        self._cmd_counter = (self._cmd_counter + 1) & 0xFF
        self._send(self.layout.command_frame(valve_v, self._cmd_counter))
        if self.config.lockstep:
            self._tick += 1
            counter = self._counter(self._tick)
            self._sync_sent[counter] = time.monotonic()
            self._send(self.layout.sync_frame(counter))
        elif self._started and self.layout.has_sync:
            now = time.monotonic()
            if now >= self._next_probe:  # a delay probe: the node's next sensor frame echoes this SYNC counter
                self._next_probe = now + _PROBE_S
                self._probe_counter = self._probe_counter % 255 + 1
                if len(self._sync_sent) > 32:  # answers lost: forget the oldest probes
                    self._sync_sent = {k: v for k, v in self._sync_sent.items() if now - v < 2.0}
                self._sync_sent[self._probe_counter] = now
                self._send(self.layout.sync_frame(self._probe_counter))

    @property
    def lockstep_step_s(self) -> float | None:
        """In lockstep mode the time (s) the node steps per SYNC, i.e. per command:
        a loop must run at this sample time for the plant's time to be the loop's.
        None in free-running mode (the node runs on the wall clock)."""
        return self._ts if self.config.lockstep else None

    # reporting -----------------------------------------------------------------------
    def link_status(self) -> dict:
        """What the link looks like: frame counts, node state, heartbeat age (s)."""
        state = self.node_state
        return {
            **self.stats,
            "node_state": NMT_STATES.get(state, str(state)) if state is not None else None,
            "heartbeat_age_s": time.monotonic() - self._node_seen if math.isfinite(self._node_seen) else None,
            "delay_max_ms": self.delay_max_s * 1e3 if math.isfinite(self.delay_max_s) else None,
            "emcy": len(self.emcy),
        }

    def describe(self) -> dict:
        c = self.config
        return {
            "kind": self.kind,
            "interface": c.interface,
            "channel": c.channel,
            "bitrate": c.bitrate,
            "mode": c.mode,
            "sample_time_s": c.sample_time_s,
            **self.layout.describe(),
            "node": dict(self.node_info),
            "max_delay_s": c.max_delay_s,
            "trace": self.trace_path,
            "valve": vars(self.valve),
            "rig": str(self.rig.path) if self.rig is not None and self.rig.path is not None else None,
        }


def open_can_device(rig, seed: int | None = None, *, bus: can.BusABC | None = None) -> CanDevice:
    """The CAN device a rig file describes (``--device can``). ``seed`` is unused
    (a real rig has no randomness of ours); ``bus``: use this open bus instead of
    opening the rig's interface (tests)."""
    if rig.kind != "can":
        raise BadInput(f"rig file {rig.path} describes a {rig.kind!r} rig, not a CAN one")
    config = parse_can_section(rig.raw, rig.path)
    return CanDevice(config, rig.valve, bus=bus, rig=rig)

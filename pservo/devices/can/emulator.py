"""``pservo emulate``: the simulated rig served on a CAN bus as its I/O node,
frame for frame as the rig file describes the real one, with faults on demand.

The node (node side of the same :class:`~pservo.devices.can.layout.Layout` the
device uses) drives a *plant*: any virtual-clock :class:`~pservo.devices.base.Device`,
by default the ``sim`` physics from the rig file's ``[sim]`` section.

- ``lockstep``: on SYNC k the node applies the latest valve command, advances
  the plant one ``sample_time_s`` and sends the sensor frame with counter k. On
  a start request it sends the current sample with counter 0, without stepping.
- ``free``: the plant is paced to the wall clock; every ``sample_time_s`` the
  node advances it one step and sends a sensor frame; commands apply at once.

Like a real I/O node it sends a heartbeat every ``heartbeat_period_s`` and
centres the valve by itself when no command frame arrived for
``command_timeout_s`` (wall clock, in both modes; CiA 401's output error mode).

Faults (:class:`Faults`, changeable while it runs with :meth:`Emulator.inject`):
a fraction of sensor frames dropped (seeded), every sensor frame delayed, the
position sensor stuck (value frozen) from a plant time on, sensor silence (no
sensor frames; the heartbeat goes on) from a plant time on, bus-off from a plant
time on (one bus-off error frame, then the node neither sends nor hears).
"""

from __future__ import annotations

import heapq
import itertools
import math
import threading
import time
from dataclasses import dataclass, replace

import can
import numpy as np

from pservo.devices.base import Device
from pservo.devices.can.config import CanConfig, parse_can_section
from pservo.devices.can.device import open_bus
from pservo.devices.can.layout import (
    MASTER_KINDS, NMT_PRE_OPERATIONAL, NMT_RESET_COMMUNICATION, NMT_RESET_NODE, NMT_START, NMT_STOP, NODE_KINDS,
    OPERATIONAL, Layout, bus_off_frame, make_layout,
)
from pservo.devices.can.node import (
    BOOT_UP, EMCY_ERROR_PASSIVE, EMCY_RPDO_TIMEOUT, EMCY_SENSOR, PRE_OPERATIONAL, REG_COMMUNICATION, REG_PROFILE,
    STOPPED, CanopenNode,
)
from pservo.errors import BadInput

_CATCH_UP_MAX = 100  # free mode: steps made at once when behind, before giving up on that time


@dataclass(frozen=True)
class Faults:
    """Faults the node injects. Times are plant time (s) from the run's start: the
    first NMT start or valve command the node receives (not the emulator's start)."""

    drop_fraction: float = 0.0  #: fraction of sensor frames not sent (0..1)
    delay_s: float = 0.0  #: every sensor frame sent this much later (s, wall clock)
    stuck_after_s: float | None = None  #: position frozen from this plant time on
    silence_after_s: float | None = None  #: no sensor frames from this plant time on
    bus_off_after_s: float | None = None  #: bus-off from this plant time on
    sensor_fail_after_s: float | None = None  #: a detected sensor failure (EMCY 0x7300, no sensor frames) from then on

    def __post_init__(self):
        if not (isinstance(self.drop_fraction, (int, float)) and 0.0 <= self.drop_fraction <= 1.0):
            raise BadInput(f"emulator: drop fraction must be within 0..1, not {self.drop_fraction!r}")
        if not (isinstance(self.delay_s, (int, float)) and 0.0 <= self.delay_s <= 10.0):
            raise BadInput(f"emulator: delay must be within 0..10 s, not {self.delay_s!r}")
        for name in ("stuck_after_s", "silence_after_s", "bus_off_after_s", "sensor_fail_after_s"):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise BadInput(f"emulator: {name} must be a time >= 0 s, not {value!r}")


def default_plant(rig, seed: int | None) -> Device:
    """The ``sim`` physics from the rig file's ``[sim]`` section (defaults: the ``laski`` set)."""
    from pservo.devices.sim import SimDevice, params_from_section

    params, options = params_from_section(rig.section("sim"), f"rig file {rig.path} [sim]")
    return SimDevice(params, seed, rig=rig, **options)


def rig_for_emulation(rig_path=None, *, mode: str | None = None, interface: str | None = None, channel: str | None = None):
    """The CAN rig file to serve (default: the shipped one for ``--device can``),
    with its ``[can]`` mode, interface or channel overridden where given."""
    import copy

    from pservo.store.rigfile import resolve_rig

    rig = resolve_rig(rig_path, "can")
    if rig.kind != "can":
        raise BadInput(f"rig file {rig.path} describes a {rig.kind!r} rig, not a CAN one")
    raw = copy.deepcopy(rig.raw)
    section = raw.get("can")
    if not isinstance(section, dict):
        raise BadInput(f"rig file {rig.path}: a CAN rig needs a [can] section")
    for key, value in (("mode", mode), ("interface", interface), ("channel", channel)):
        if value is not None:
            section[key] = value
    return replace(rig, raw=raw)


class Emulator:
    """The I/O node of a CAN rig, serving ``plant`` on a bus.

    ``bus``: an open python-can bus (kept open on stop), else the rig's interface
    is opened. Run it in a thread (:meth:`start`/:meth:`stop`, or as a context
    manager) or in the caller's thread (:meth:`run`).

    The node behaves as a CiA 301 node (docs/can.md): it boots (boot-up frame,
    PRE-OPERATIONAL) when it starts serving, sends PDOs only in OPERATIONAL,
    honours NMT stop, pre-operational and both resets, serves SDO over the EDS's
    object dictionary (layout ``canopen``) and sends EMCY on faults. The DBC
    layout has the same NMT states through NODE_CTRL and NODE_STATUS."""

    def __init__(
        self,
        rig,
        plant: Device | None = None,
        faults: Faults | None = None,
        seed: int | None = None,
        *,
        bus: can.BusABC | None = None,
        config: CanConfig | None = None,
    ):
        if rig.kind != "can":
            raise BadInput(f"rig file {rig.path} describes a {rig.kind!r} rig, not a CAN one")
        self.rig = rig
        self.config = config if config is not None else parse_can_section(rig.raw, rig.path)
        self.layout: Layout = make_layout(self.config)
        self._own_ids = self.layout.ids_of(*NODE_KINDS)  # ours echoed back: dropped undecoded
        if plant is None:
            plant = default_plant(rig, seed)
            # its compiled kernel loaded now (seconds on a busy host), not at the first SYNC a master waits on:
            # a node frozen that long would miss its heartbeats
            default_plant(rig, seed).advance(self.config.sample_time_s)
        self.plant = plant
        if not self.plant.virtual_clock:
            raise BadInput("emulator: the plant must be a virtual-clock device (sim or model)")
        self.faults = faults or Faults()
        self._rng = np.random.default_rng(seed)
        self._own_bus = bus is None
        self._bus = bus if bus is not None else open_bus(self.config)
        self._ts = self.config.sample_time_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._latched_v = self.rig.valve.centre_v  # command received, applied at the next SYNC (lockstep)
        self._last_command = -math.inf  # monotonic time of the latest command frame
        self._pending: list = []  # (due time, sequence, message): delayed frames
        self._seq = itertools.count()
        self._stuck_position: float | None = None
        self._bus_off = False
        self._sync_echo = 0  # free mode: the latest SYNC counter, echoed in the sensor frames
        self._syncs_seen = 0  # SYNCs without a counter byte: the node counts them itself
        self._hb_counter = 0
        self._fault_t0: float | None = None  # plant time of the run's start (NMT start or first command)
        self._sensor_failed = False
        self._ticks_since_report = 0
        self.error: BaseException | None = None  #: what stopped the thread, if anything did
        self.stats = {
            "syncs": 0, "commands": 0, "starts": 0, "sensor_frames": 0, "dropped": 0, "delayed": 0,
            "heartbeats": 0, "command_timeouts": 0, "ignored": 0, "overruns": 0, "nmt": 0, "emcy": 0,
            "sdo_requests": 0, "boot_ups": 0,
        }
        self.node: CanopenNode | None = None  #: the CANopen protocol state (layout canopen)
        self._dbc_state = BOOT_UP  # the DBC layout's NMT state
        if self.layout.name == "canopen":
            self.node = CanopenNode(self.layout.od, self.layout.node_id, self._send_raw,
                                    on_state=self._state_changed, on_read=self._refresh_od, on_written=self._written)
        self.plant.command(self.rig.valve.centre_v)
        self._booted = False
        self._pdo_modes = None  # (TPDO on SYNC, RPDO on SYNC, TPDO every n ticks): cached from the OD

    # state seen from outside --------------------------------------------------
    @property
    def valve_v(self) -> float:
        """The node's valve output now (V absolute)."""
        return self.plant.last_command_v

    @property
    def t(self) -> float:
        """Plant time (s)."""
        return self.plant.read().t

    @property
    def bus_off(self) -> bool:
        return self._bus_off

    @property
    def state(self) -> int:
        """The NMT state (0 boot-up, 4 stopped, 5 operational, 127 pre-operational)."""
        return self.node.state if self.node is not None else self._dbc_state

    @property
    def operational(self) -> bool:
        return self.state == OPERATIONAL

    def inject(self, **changes) -> Faults:
        """Change faults while running, e.g. ``inject(silence_after_s=0.0)``."""
        self.faults = replace(self.faults, **changes)
        return self.faults

    # running ---------------------------------------------------------------------
    def start(self) -> "Emulator":
        if self._thread is not None:
            raise RuntimeError("emulator already started")
        self._stop.clear()
        self._thread = threading.Thread(target=self._thread_main, name="pservo-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 15.0) -> None:
        """Stop serving, join the thread, centre the plant's valve, release the bus.
        (The first step of the sim plant may load its compiled kernel: seconds under load.)"""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                raise RuntimeError("emulator thread did not stop")
            self._thread = None
        self.plant.command(self.rig.valve.centre_v)
        if self._own_bus:
            self._bus.shutdown()
            self._own_bus = False

    def __enter__(self) -> "Emulator":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _thread_main(self) -> None:
        try:
            self.run()
        except BaseException as exc:  # kept for the test or CLI that joins us
            self.error = exc

    def power_on(self) -> None:
        """Boot: every object at its default, the boot-up frame, PRE-OPERATIONAL."""
        self._booted = True
        if self.node is not None:
            self.node.power_on()
        else:
            self._dbc_boot()

    def _heartbeat_period(self) -> float | None:
        if self.node is not None:
            ms = self.node.get(0x1017, 0) if (0x1017, 0) in self.node.vars else round(self.config.heartbeat_period_s * 1e3)
            return ms / 1000.0 if ms > 0 else None
        return self.config.heartbeat_period_s

    def run(self, duration_s: float | None = None, stop: threading.Event | None = None) -> None:
        """Serve until :meth:`stop`, ``stop`` is set, or ``duration_s`` (wall clock) has passed."""
        begin = time.monotonic()
        end = begin + duration_s if duration_s is not None else math.inf
        if not self._booted:
            self.power_on()
        next_tick = begin + self._ts
        next_heartbeat = begin
        while not self._stop.is_set() and not (stop is not None and stop.is_set()):
            now = time.monotonic()
            if now >= end:
                return
            period = self._heartbeat_period()
            if period is not None and now >= next_heartbeat:
                self._heartbeat()
                next_heartbeat += period
                if next_heartbeat < now:
                    next_heartbeat = now + period
            elif period is None:
                next_heartbeat = now + 0.05
            self._send_due(now)
            if not self.config.lockstep and now >= next_tick:
                steps = 0
                while now >= next_tick and steps < _CATCH_UP_MAX:
                    self._free_tick()
                    next_tick += self._ts
                    steps += 1
                if now >= next_tick:  # too far behind: drop that time rather than spiral
                    self.stats["overruns"] += 1
                    next_tick = now + self._ts
            wake = min(end, next_heartbeat)
            if self.operational and self.valve_v != self._error_value():  # the command timeout may come due
                wake = min(wake, self._last_command + self.config.command_timeout_s)
            if not self.config.lockstep:
                wake = min(wake, next_tick)
            if self._pending:
                wake = min(wake, self._pending[0][0])
            timeout = min(0.05, max(0.0, wake - time.monotonic()))
            try:
                msg = self._bus.recv(timeout)
                while msg is not None:  # every frame that has arrived, before judging the master silent
                    self._handle(msg)
                    msg = self._bus.recv(0.0)
            except (can.CanError, OSError):
                if self._stop.is_set():
                    return
                raise
            self._watch_commands(time.monotonic())

    # NMT ----------------------------------------------------------------------------
    def _dbc_boot(self) -> None:
        self._dbc_enter(BOOT_UP)
        self.stats["boot_ups"] += 1
        msg = self.layout.heartbeat_frame(BOOT_UP, 0)
        if msg is not None:
            self._send(msg)
        self._dbc_enter(PRE_OPERATIONAL)

    def _dbc_enter(self, state: int) -> None:
        old, self._dbc_state = self._dbc_state, state
        if old != state:
            self._state_changed(old, state)

    def _nmt(self, command: int) -> None:
        self.stats["nmt"] += 1
        if self.node is not None:
            if command in (NMT_RESET_NODE, NMT_RESET_COMMUNICATION):
                self.stats["boot_ups"] += 1
            self.node.nmt(command)
        elif command == NMT_START:
            self._dbc_enter(OPERATIONAL)
        elif command == NMT_STOP:
            self._dbc_enter(STOPPED)
        elif command == NMT_PRE_OPERATIONAL:
            self._dbc_enter(PRE_OPERATIONAL)
        elif command in (NMT_RESET_NODE, NMT_RESET_COMMUNICATION):
            self._dbc_boot()
        if command == NMT_START and self.operational:
            self.stats["starts"] += 1
            self._run_starts()
            self._report(0)  # the answer to the start request: the sample now, counter 0

    def _state_changed(self, old: int, new: int) -> None:
        self._pdo_modes = None
        if new == OPERATIONAL and self.node is not None:
            self._apply_mapping()
        if old == OPERATIONAL and new != OPERATIONAL:
            # CiA 401: leaving OPERATIONAL is a communication fault for the outputs
            self._to_error_value()
        if new in (BOOT_UP, PRE_OPERATIONAL, STOPPED):
            self._last_command = -math.inf
        if new == BOOT_UP:
            self._latched_v = self._error_value()
            self.plant.command(self._latched_v)

    def _apply_mapping(self) -> None:
        """At NMT start: the PDOs as the master left the node's mapping parameters."""
        node, lay = self.node, self.layout
        for which in ("rpdo", "tpdo"):
            pdo = getattr(lay, which)
            try:
                lay.remap(which, node.pdo_entries(pdo.mapping), node.get(pdo.comm, 1))
            except BadInput:
                pass  # the node still runs; pservo's frames are then not in its PDOs
        self._own_ids = lay.ids_of(*NODE_KINDS)

    def _run_starts(self) -> None:
        """The run's clock for the faults starts at the first NMT start or command."""
        if self._fault_t0 is None:
            self._fault_t0 = self.plant.read().t

    def _error_value(self) -> float:
        """The output on a communication fault (0x6443/0x6444; centre for the DBC node)."""
        centre = self.rig.valve.centre_v
        node = self.node
        if node is None or (0x6443, 1) not in node.vars:
            return centre
        if node.get(0x6443, 1) == 0:
            return self.valve_v  # error mode 0: keep the output
        return self.layout.signals["valve"].scaling.to_physical(node.get(0x6444, 1))

    def _to_error_value(self) -> None:
        value = self._error_value()
        self._latched_v = value
        self.plant.command(value)

    # SDO hooks --------------------------------------------------------------------
    def _refresh_od(self, index: int, sub: int) -> None:
        """Before an SDO upload: 0x6401 and 0x6411 as the I/O stands now."""
        node = self.node
        if index == 0x6401 and sub > 0:
            sample = self.plant.read()
            values = {"position": sample.position, "p1": sample.p1, "p2": sample.p2}
            for q, spec in self.layout.signals.items():
                if q in values and spec.index == 0x6401 and spec.subindex == sub and math.isfinite(values[q]):
                    var = node.vars[(0x6401, sub)]
                    lo, hi = -(2 ** (len(var) - 1)), 2 ** (len(var) - 1) - 1
                    node.set(0x6401, sub, min(hi, max(lo, round(spec.scaling.to_node(values[q])))))
        elif index == 0x6411 and sub == 1:
            raw = round(self.layout.signals["valve"].scaling.to_node(self.valve_v))
            node.set(0x6411, 1, min(32767, max(-32768, raw)))

    def _written(self, index: int, sub: int) -> None:
        self._pdo_modes = None
        if index == 0x6411 and sub == self.layout.signals["valve"].subindex and self.operational:
            self._accept_command(self.layout.signals["valve"].scaling.to_physical(self.node.get(index, sub)))

    # node behaviour -------------------------------------------------------------
    def _handle(self, msg: can.Message) -> None:
        if self._bus_off:
            return  # a bus-off node hears nothing
        if msg.arbitration_id in self._own_ids and not msg.is_error_frame:
            self.stats["ignored"] += 1
            return
        got = self.layout.classify(msg)
        if got is None or got.kind not in MASTER_KINDS:
            self.stats["ignored"] += 1  # our own frames echoed back, or other nodes'
            return
        if got.kind == "start":
            self._nmt(got.counter)
        elif got.kind == "sdo_request":
            self.stats["sdo_requests"] += 1
            self.node.handle_sdo_frame(got.data)
        elif got.kind == "command":
            if not self.operational:
                self.stats["ignored"] += 1  # PDOs only in OPERATIONAL
                return
            self.stats["commands"] += 1
            self._accept_command(got.valve_v)
        elif got.kind == "sync":
            self.stats["syncs"] += 1
            counter = got.counter if msg.dlc else self._sync_count()
            if self.config.lockstep:
                self.plant.command(self._latched_v)
                self.plant.advance(self._ts)
                if self.operational and self._tpdo_synchronous():
                    self._report(counter)
            else:
                self._sync_echo = counter
                if self._rpdo_synchronous():
                    self.plant.command(self._latched_v)
                if self.operational and self._tpdo_synchronous():
                    self._report(counter)

    def _sync_count(self) -> int:
        self._syncs_seen = self._syncs_seen % 255 + 1
        return self._syncs_seen

    def _transmission_type(self, which: str) -> int | None:
        if self.node is None:
            return None
        comm = getattr(self.layout, which).comm
        return self.node.get(comm, 2) if (comm, 2) in self.node.vars else None

    def _tpdo_synchronous(self) -> bool:
        """CANopen: TPDO on SYNC for transmission types 0..240; the DBC node per its mode."""
        if self._pdo_modes is None:
            self._cache_pdo_modes()
        return self._pdo_modes[0]

    def _rpdo_synchronous(self) -> bool:
        if self._pdo_modes is None:
            self._cache_pdo_modes()
        return self._pdo_modes[1]

    def _tpdo_event_ticks(self) -> int | None:
        """Free mode: a TPDO every this many ticks, or None (not event-driven)."""
        if self._pdo_modes is None:
            self._cache_pdo_modes()
        return self._pdo_modes[2]

    def _cache_pdo_modes(self) -> None:
        """The PDO behaviour from the object dictionary, read once per change (SDO write, NMT)."""
        kinds = [self._transmission_type(w) for w in ("tpdo", "rpdo")]
        sync = [self.config.lockstep if k is None else k <= 240 for k in kinds]
        self._pdo_modes = (sync[0], sync[1], self._event_ticks())

    def _event_ticks(self) -> int | None:
        if self.node is None:
            return 1
        kind = self._transmission_type("tpdo")
        if kind is not None and kind <= 240:
            return None
        if (0x6423, 0) in self.node.vars and not self.node.get(0x6423, 0):
            return None  # analogue input interrupts (event-driven transmission) disabled
        comm = self.layout.tpdo.comm
        timer_ms = self.node.get(comm, 5) if (comm, 5) in self.node.vars else round(self._ts * 1e3)
        if timer_ms <= 0:
            return None
        return max(1, round(timer_ms * 1e-3 / self._ts))

    def _accept_command(self, valve_v: float) -> None:
        self._run_starts()
        self._last_command = time.monotonic()
        self._latched_v = valve_v
        if self.node is not None and self.node.has_error(EMCY_RPDO_TIMEOUT):
            self.node.clear_error(EMCY_RPDO_TIMEOUT)
        if not (self._rpdo_synchronous()):
            self.plant.command(valve_v)

    def _free_tick(self) -> None:
        self.plant.advance(self._ts)
        if not self.operational:
            return
        every = self._tpdo_event_ticks()
        if every is None:
            return
        self._ticks_since_report += 1
        if self._ticks_since_report >= every:
            self._ticks_since_report = 0
            self._report(self._sync_echo)

    def _fault_time(self, t: float) -> float:
        return -math.inf if self._fault_t0 is None else t - self._fault_t0

    def _report(self, counter: int) -> None:
        """Send the current sample as a sensor frame, through the faults."""
        sample = self.plant.read()
        f = self.faults
        t = self._fault_time(sample.t)
        if f.bus_off_after_s is not None and t >= f.bus_off_after_s:
            self._go_bus_off()
            return
        if f.sensor_fail_after_s is not None and t >= f.sensor_fail_after_s:
            if not self._sensor_failed:
                self._sensor_failed = True
                self._emcy(EMCY_SENSOR, REG_PROFILE, b"\x01")
            return
        if f.silence_after_s is not None and t >= f.silence_after_s:
            return
        position = sample.position
        if f.stuck_after_s is not None and t >= f.stuck_after_s:
            if self._stuck_position is None:
                self._stuck_position = position
            position = self._stuck_position
        if f.drop_fraction > 0 and self._rng.random() < f.drop_fraction:
            self.stats["dropped"] += 1
            return
        msg = self.layout.sensor_frame({"position": position, "p1": sample.p1, "p2": sample.p2}, counter)
        if f.delay_s > 0:
            self.stats["delayed"] += 1
            heapq.heappush(self._pending, (time.monotonic() + f.delay_s, next(self._seq), msg))
            return
        self._send(msg)
        self.stats["sensor_frames"] += 1

    def _emcy(self, code: int, register: int, info: bytes = b"") -> None:
        if self.node is not None:
            before = self.node.stats["emcy"]
            self.node.raise_error(code, register, info)
            self.stats["emcy"] += self.node.stats["emcy"] - before

    def _send_due(self, now: float) -> None:
        while self._pending and self._pending[0][0] <= now:
            _, _, msg = heapq.heappop(self._pending)
            if not self._bus_off and self.operational:
                self._send(msg)
                self.stats["sensor_frames"] += 1

    def _heartbeat(self) -> None:
        if self._bus_off:
            return
        self._hb_counter = (self._hb_counter + 1) & 0xFF
        msg = self.layout.heartbeat_frame(self.state, self._hb_counter)
        if msg is not None:
            self._send(msg)
            self.stats["heartbeats"] += 1

    def _watch_commands(self, now: float) -> None:
        """Go to the error value (centre) when commands stopped arriving (a lost master): EMCY RPDO timeout."""
        if not self.operational or not math.isfinite(self._last_command):
            return
        if now - self._last_command > self.config.command_timeout_s:
            value = self._error_value()
            if self.valve_v != value or self._latched_v != value:
                self.plant.command(value)
                self._latched_v = value
                self.stats["command_timeouts"] += 1
                self._emcy(EMCY_RPDO_TIMEOUT, REG_COMMUNICATION)
            self._last_command = -math.inf  # one timeout per silence

    def _go_bus_off(self) -> None:
        if not self._bus_off:
            self._emcy(EMCY_ERROR_PASSIVE, REG_COMMUNICATION)  # the node's last words before bus-off
            self._send(bus_off_frame())
            self._bus_off = True
            self._pending.clear()

    def _send_raw(self, arbitration_id: int, data: bytes) -> None:
        if not self._bus_off:
            self._send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))

    def _send(self, msg: can.Message) -> None:
        try:
            self._bus.send(msg, timeout=0.05)
        except can.CanError:
            # a real node's frame lost on a full bus: count it, go on
            self.stats["dropped"] += 1


class EmulatorProcess:
    """``pservo emulate`` in a child process (``python -m pservo``), for
    benchmarks and tests that need the node outside their own process (over
    ``udp_multicast``). Entering starts it and waits until it serves; leaving
    (or :meth:`stop`) sends SIGTERM, waits, and reaps it (killing it only if it
    does not stop within ``stop_timeout_s``).

    ``args``: further ``pservo emulate`` options, e.g. ``("--drop", "0.1")``."""

    def __init__(self, rig_path, *, seed: int | None = None, args: tuple = (), ready_timeout_s: float = 60.0, stop_timeout_s: float = 10.0):
        self.rig_path = str(rig_path)
        self.seed = seed
        self.args = tuple(str(a) for a in args)
        self.ready_timeout_s = ready_timeout_s
        self.stop_timeout_s = stop_timeout_s
        self.process = None
        self.banner = ""  #: the line it printed when ready
        self.stderr = ""  #: what it said on stderr, once stopped
        self.returncode: int | None = None

    def start(self) -> "EmulatorProcess":
        import selectors
        import subprocess
        import sys

        from pservo.errors import DeviceError

        seed = ["--seed", str(self.seed)] if self.seed is not None else []
        self.process = subprocess.Popen(
            [sys.executable, "-m", "pservo", *seed, "emulate", "--rig", self.rig_path, *self.args],
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        with selectors.DefaultSelector() as sel:
            sel.register(self.process.stdout, selectors.EVENT_READ)
            ready = sel.select(self.ready_timeout_s)
        line = self.process.stdout.readline() if ready else ""
        if not line.startswith("emulating"):
            self.stop()
            last = self.stderr.strip().splitlines()[-1:] or [f"not ready within {self.ready_timeout_s:g} s"]
            raise DeviceError(f"pservo emulate did not start: {last[0]}")
        self.banner = line.strip()
        return self

    def stop(self) -> int | None:
        """SIGTERM, wait, reap; the exit status (0 for a clean stop)."""
        import signal
        import subprocess

        proc = self.process
        if proc is None:
            return self.returncode
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            _, self.stderr = proc.communicate(timeout=self.stop_timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, self.stderr = proc.communicate()
        self.returncode = proc.returncode
        self.process = None
        return self.returncode

    def __enter__(self) -> "EmulatorProcess":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

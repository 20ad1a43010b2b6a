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
from pservo.devices.can.layout import OPERATIONAL, Layout, bus_off_frame, make_layout
from pservo.errors import BadInput

_CATCH_UP_MAX = 100  # free mode: steps made at once when behind, before giving up on that time


@dataclass(frozen=True)
class Faults:
    """Faults the node injects. Times are plant time (s) from the start of the emulation."""

    drop_fraction: float = 0.0  #: fraction of sensor frames not sent (0..1)
    delay_s: float = 0.0  #: every sensor frame sent this much later (s, wall clock)
    stuck_after_s: float | None = None  #: position frozen from this plant time on
    silence_after_s: float | None = None  #: no sensor frames from this plant time on
    bus_off_after_s: float | None = None  #: bus-off from this plant time on

    def __post_init__(self):
        if not (isinstance(self.drop_fraction, (int, float)) and 0.0 <= self.drop_fraction <= 1.0):
            raise BadInput(f"emulator: drop fraction must be within 0..1, not {self.drop_fraction!r}")
        if not (isinstance(self.delay_s, (int, float)) and 0.0 <= self.delay_s <= 10.0):
            raise BadInput(f"emulator: delay must be within 0..10 s, not {self.delay_s!r}")
        for name in ("stuck_after_s", "silence_after_s", "bus_off_after_s"):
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
    manager) or in the caller's thread (:meth:`run`)."""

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
        self._own_ids = self.layout.ids_of("sensors", "heartbeat")  # ours echoed back: dropped undecoded
        self.plant = plant if plant is not None else default_plant(rig, seed)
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
        self._counter = 0  # free mode: rolling sample counter
        self._hb_counter = 0
        self.error: BaseException | None = None  #: what stopped the thread, if anything did
        self.stats = {
            "syncs": 0, "commands": 0, "starts": 0, "sensor_frames": 0, "dropped": 0, "delayed": 0,
            "heartbeats": 0, "command_timeouts": 0, "ignored": 0, "overruns": 0,
        }
        self.plant.command(self.rig.valve.centre_v)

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

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop serving, join the thread, centre the plant's valve, release the bus."""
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

    def run(self, duration_s: float | None = None, stop: threading.Event | None = None) -> None:
        """Serve until :meth:`stop`, ``stop`` is set, or ``duration_s`` (wall clock) has passed."""
        begin = time.monotonic()
        end = begin + duration_s if duration_s is not None else math.inf
        next_tick = begin + self._ts
        next_heartbeat = begin
        while not self._stop.is_set() and not (stop is not None and stop.is_set()):
            now = time.monotonic()
            if now >= end:
                return
            if now >= next_heartbeat:
                self._heartbeat()
                next_heartbeat += self.config.heartbeat_period_s
                if next_heartbeat < now:
                    next_heartbeat = now + self.config.heartbeat_period_s
            self._watch_commands(now)
            self._send_due(now)
            if not self.config.lockstep and now >= next_tick:
                steps = 0
                while now >= next_tick and steps < _CATCH_UP_MAX:
                    self._step_and_report(self._next_counter())
                    next_tick += self._ts
                    steps += 1
                if now >= next_tick:  # too far behind: drop that time rather than spiral
                    self.stats["overruns"] += 1
                    next_tick = now + self._ts
            wake = min(end, next_heartbeat)
            if self.valve_v != self.rig.valve.centre_v:  # the command timeout may come due
                wake = min(wake, self._last_command + self.config.command_timeout_s)
            if not self.config.lockstep:
                wake = min(wake, next_tick)
            if self._pending:
                wake = min(wake, self._pending[0][0])
            timeout = min(0.05, max(0.0, wake - time.monotonic()))
            try:
                msg = self._bus.recv(timeout)
            except (can.CanError, OSError):
                if self._stop.is_set():
                    return
                raise
            if msg is not None:
                self._handle(msg)

    # node behaviour -------------------------------------------------------------
    def _handle(self, msg: can.Message) -> None:
        if self._bus_off:
            return  # a bus-off node hears nothing
        if msg.arbitration_id in self._own_ids and not msg.is_error_frame:
            self.stats["ignored"] += 1
            return
        got = self.layout.classify(msg)
        if got is None or got.kind not in ("command", "sync", "start"):
            self.stats["ignored"] += 1  # our own frames echoed back, or other nodes'
            return
        if got.kind == "command":
            self.stats["commands"] += 1
            self._last_command = time.monotonic()
            self._latched_v = got.valve_v
            if not self.config.lockstep:
                self.plant.command(got.valve_v)
        elif got.kind == "sync":
            self.stats["syncs"] += 1
            if self.config.lockstep:
                self._step_and_report(got.counter)
        else:
            self.stats["starts"] += 1
            self._report(0)

    def _step_and_report(self, counter: int) -> None:
        if self.config.lockstep:
            self.plant.command(self._latched_v)
        self.plant.advance(self._ts)
        self._report(counter)

    def _next_counter(self) -> int:
        self._counter = (self._counter + 1) & 0xFF
        return self._counter

    def _report(self, counter: int) -> None:
        """Send the current sample as a sensor frame, through the faults."""
        sample = self.plant.read()
        f = self.faults
        t = sample.t
        if f.bus_off_after_s is not None and t >= f.bus_off_after_s:
            self._go_bus_off()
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

    def _send_due(self, now: float) -> None:
        while self._pending and self._pending[0][0] <= now:
            _, _, msg = heapq.heappop(self._pending)
            if not self._bus_off:
                self._send(msg)
                self.stats["sensor_frames"] += 1

    def _heartbeat(self) -> None:
        if self._bus_off:
            return
        self._hb_counter = (self._hb_counter + 1) & 0xFF
        msg = self.layout.heartbeat_frame(OPERATIONAL, self._hb_counter)
        if msg is not None:
            self._send(msg)
            self.stats["heartbeats"] += 1

    def _watch_commands(self, now: float) -> None:
        """Centre the valve when commands stopped arriving (a lost master)."""
        centre = self.rig.valve.centre_v
        if now - self._last_command > self.config.command_timeout_s and (self.valve_v != centre or self._latched_v != centre):
            self.plant.command(centre)
            self._latched_v = centre
            self.stats["command_timeouts"] += 1

    def _go_bus_off(self) -> None:
        if not self._bus_off:
            self._send(bus_off_frame())
            self._bus_off = True
            self._pending.clear()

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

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
from pservo.devices.can.layout import NMT_STATES, Layout, Received, make_layout
from pservo.errors import BadInput, DeviceError

_START_RETRY_S = 0.05  # start request repeated this often while the node has not answered
_DRAIN_MAX = 10_000  # frames taken off the bus per read at most (a flood cannot hang the loop)
_SENT_KEPT = 512  # our latest command/SYNC frames remembered, to recognise their echoes
_OTHER_MASTER_FRAMES = 3  # frames of another master that fail the device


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
        self._own_ids = self.layout.ids_of("command", "sync", "start")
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
        try:
            self._connect()
        except BaseException:
            self._abandon()
            raise

    # opening and closing ------------------------------------------------------
    def _connect(self) -> None:
        """Ask the node to start and wait for its first sensor frame (tick 0)."""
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

    def _abandon(self) -> None:
        """Opening failed: still send the centre command (unless another master
        drives the rig), then release the bus."""
        if not self._yielded:
            try:
                self._bus.send(self.layout.command_frame(self.valve.centre_v), timeout=self.config.command_timeout_s)
            except Exception:  # the bus may be the reason we are here
                pass
        self._closed = True
        self._close()

    def _close(self) -> None:
        if self._own_bus:
            try:
                self._bus.shutdown()
            except Exception:  # shutting down a failed bus must not hide why it failed
                pass

    def close(self) -> None:
        try:
            super().close()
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
        try:
            # A send blocked longer than the node's command timeout is a failed bus:
            # by then the node has centred the valve by itself.
            self._bus.send(msg, timeout=self.config.command_timeout_s)
        except (can.CanError, OSError) as exc:
            self._failure = self._failure or f"CAN send failed: {exc}"
            raise DeviceError(f"CAN bus {self.config.channel!r}: send failed: {exc}") from None

    def _recv(self, timeout: float) -> can.Message | None:
        try:
            return self._bus.recv(timeout)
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
        if got is None or got.kind in ("command", "sync", "start"):  # others' frames, or our own echoed back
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
            self.node_state = got.state
            self._node_seen = time.monotonic()
            return
        # sensors
        if self.config.lockstep and self._have:
            if got.counter != self._counter(self._tick):
                self.stats["stale"] += 1  # an answer to an earlier SYNC, arriving late
                return
            self._fresh_tick = self._tick
        self._values.update(got.values)
        self._have = True
        self._last_fresh = self._arrival(msg)
        self.stats["sensor_frames"] += 1

    def _other_master(self) -> None:
        """A command or SYNC frame that is not one of ours: another client drives this rig."""
        self.stats["other_master"] += 1
        if self.stats["other_master"] >= _OTHER_MASTER_FRAMES and self._failure is None:
            self._yielded = True  # from now on send nothing, not even centre: the other master drives
            self._failure = (
                f"another client is commanding this rig ({self.stats['other_master']} command/SYNC frames "
                "this one did not send): only one pservo may drive a rig"
            )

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
            age = (self._tick - self._fresh_tick) * self._ts
            t = self._tick * self._ts
        else:
            self._drain()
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
            self._send(self.layout.sync_frame(self._counter(self._tick)))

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

"""The sampled control loop: one plan, one device, one controller, one run file.

Each tick k (t_k = k ts): wait for the tick's deadline (wall clock) or not
(virtual clock); read the sensors; check safety; the controller's output u
(V relative to centre); command the valve at centre + u; record (position,
valve actually sent, p1, p2, lateness; t and the reference are the plan's);
on a virtual-clock device advance it by ts.

Memory does not grow with the run: the samples go into a block of at most
0.2 s of run time, which is written and flushed to the run file as soon as it
is full (right after the valve command, in the tick's slack; a paced loop
spreads that write over the next few ticks, one dataset per tick), with the
events; the metrics are summed block by block (:class:`_Metrics`). A paced
block is one chunk of every signal, written once (compression then never
rewrites a chunk). A virtual-clock loop (a simulation, many times faster
than real time) writes its blocks together every 0.2 s of wall time (at
most MAX_BATCH samples): a killed run loses at most that much wall time, and
the writes cost a fraction of a microsecond a sample instead of several.

Storage faults: after each block the run file checks that it can take more
(:meth:`RunFile.check_storage`: a failed write, the disk about to fill, the
file removed). If not, the loop stops at the end of that sample exactly as
for a safety stop: status ``failed``, the reason naming the file and the
cause. The valve is centred before anything else is written.

Every way out goes through :func:`_stop`: valve to centre, a last sample
recording the centring command, the rest of the data, the stop event, the
metrics, the file closed with its status and reason. A second interrupt
during it (:class:`HurryStop`) cuts it short but still centres the valve and
closes the file. The loop's hooks (:class:`LoopHooks`): ``on_block`` after
each block is written (cheap, run in the loop's thread).
"""

from __future__ import annotations

import datetime
import gc
import math
import time
from contextlib import nullcontext
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from pservo.analysis.metrics import lateness_stats
from pservo.controllers.base import Controller
from pservo.devices.base import Device
from pservo.protocols.plans import Plan
from pservo.runner.clock import DeadlineClock, VirtualClock, low_timer_slack
from pservo.runner.safety import SafetyMonitor, SafetyStop
from pservo.runner.stopping import HurryStop, StopRequest
from pservo.store.runfile import SIGNALS, RunFile, StorageFault, iso_utc

#: longest stretch of run time between two writes to the file (s), docs/CONTRACTS.md
FLUSH_EVERY_S = 0.2
#: the paced schedule starts this long after tick 0 (s), time to record where it starts
SCHEDULE_DELAY_S = 5e-3
#: a paced loop with ts up to this (s) writes a block in WRITE_STEPS ticks
STEPPED_WRITE_MAX_TS = 5e-3
WRITE_STEPS = len(SIGNALS) + 4  # the signals, the three event fields, the flush
#: saturation events recorded at most (the count is in the summary)
MAX_SATURATION_EVENTS = 50
#: paced lateness values kept exactly for the percentiles; beyond, a 0.1 us histogram
EXACT_LATENESS = 2_000_000
#: a virtual-clock loop (a simulation, faster than real time) writes its blocks together,
#: once FLUSH_EVERY_S of wall time has passed or this many samples wait (0.9 MB)
MAX_BATCH = 16384
#: samples per chunk of a virtual-clock run's file (uncompressed: a chunk is rewritten in place)
VIRTUAL_CHUNK = 2048

T, REF, POS, VALVE, P1, P2, LATE = range(len(SIGNALS))


def block_samples(ts: float, paced: bool) -> int:
    """Samples per block of a loop at ``ts`` (at most FLUSH_EVERY_S of run time)."""
    stepped = paced and ts <= STEPPED_WRITE_MAX_TS
    return max(1, int(FLUSH_EVERY_S / ts + 1e-9) - (WRITE_STEPS if stepped else 0))


def chunk_samples(ts: float, paced: bool) -> int:
    """Samples per chunk of the run file: a paced loop's block (each chunk written
    once, whole: compression never rewrites one), else VIRTUAL_CHUNK."""
    return block_samples(ts, paced) if paced else VIRTUAL_CHUNK


def batch_bytes(ts: float, paced: bool) -> int:
    """The most sample bytes one write of the loop carries (for the file's reserve)."""
    return len(SIGNALS) * 8 * (block_samples(ts, paced) if paced else max(MAX_BATCH, block_samples(ts, paced)))


@dataclass
class Progress:
    """What a progress callback gets, every block (at most 0.2 s of run time)."""

    phase: str
    k: int  #: samples done
    n: int  #: samples planned
    t_s: float  #: run time (s)
    duration_s: float  #: planned duration (s)
    error_m: float  #: reference - position at the last sample (m)
    paced: bool = False  #: on the wall clock: the callback must be cheap (well under a sample time)


@dataclass
class LoopOutcome:
    status: str  #: complete, aborted, failed
    reason: str
    samples: int  #: samples recorded, the final centring sample included
    watched: dict = field(default_factory=dict)  #: sample index -> its 7 values (SIGNALS order), for ``watch``
    metrics: dict = field(default_factory=dict)
    saturated_samples: int = 0
    extra: dict = field(default_factory=dict)  #: root attributes added by ``finish``
    storage_fault: str = ""  #: why the run file could take no more ("" if it could)


class _Metrics:
    """The error metrics (ISE, IAE, ITAE, max |e|) of the test window [i0, i1)
    and the lateness statistics, summed block by block in bounded memory.

    Same definitions as :func:`pservo.analysis.metrics.error_metrics` (the
    trapezoidal rule over the finite samples, ITAE from the first one): the
    block boundary is bridged by the last finite sample of the block before.
    Lateness: every finite value is kept up to :data:`EXACT_LATENESS` values
    (exact percentiles); past that, a histogram of 0.1 us bins (percentiles to
    0.1 us, the maximum and the overrun count exact)."""

    def __init__(self, test: tuple[int, int], ts: float):
        self.i0, self.i1 = test
        self.ts = ts
        self.ise = self.iae = self.itae = 0.0
        self.max_abs = -math.inf
        self.t0 = math.nan  # first finite sample's time
        self.last: tuple[float, float] | None = None  # (t, e) of the last finite sample so far
        self.late: list[np.ndarray] = []
        self.n_late = 0
        self.hist: dict[int, int] | None = None
        self.late_max = -math.inf
        self.overruns = 0

    def add(self, k0: int, block: np.ndarray) -> None:
        n = block.shape[1]
        a, b = max(self.i0, k0), min(self.i1, k0 + n)
        if a < b:
            t = block[T, a - k0:b - k0]
            e = block[REF, a - k0:b - k0] - block[POS, a - k0:b - k0]
            keep = np.isfinite(e) & np.isfinite(t)
            t, e = t[keep], e[keep]
            if t.size:
                if self.last is None:
                    self.t0 = float(t[0])
                else:
                    t = np.concatenate([[self.last[0]], t])
                    e = np.concatenate([[self.last[1]], e])
                self.last = (float(t[-1]), float(e[-1]))
                if t.size > 1:
                    dt = np.diff(t)
                    ae = np.abs(e)
                    self.ise += float(np.sum(0.5 * (e[1:] ** 2 + e[:-1] ** 2) * dt))
                    self.iae += float(np.sum(0.5 * (ae[1:] + ae[:-1]) * dt))
                    w = (t - self.t0) * ae
                    self.itae += float(np.sum(0.5 * (w[1:] + w[:-1]) * dt))
                self.max_abs = max(self.max_abs, float(np.max(np.abs(e))))
        late = block[LATE]
        late = late[np.isfinite(late)]
        if late.size:
            self.late_max = max(self.late_max, float(late.max()))
            self.overruns += int(np.count_nonzero(late >= self.ts))
            if self.hist is None and self.n_late + late.size <= EXACT_LATENESS:
                self.late.append(late.copy())
                self.n_late += late.size
            else:
                if self.hist is None:
                    self.hist = {}
                    for part in self.late:
                        self._bin(part)
                    self.late = []
                self._bin(late)
                self.n_late += late.size

    def _bin(self, late: np.ndarray) -> None:
        bins, counts = np.unique(np.floor(late * 1e7).astype(np.int64), return_counts=True)
        for b, c in zip(bins.tolist(), counts.tolist()):
            self.hist[b] = self.hist.get(b, 0) + c

    def result(self) -> dict:
        out = {"ise": self.ise, "iae": self.iae, "itae": self.itae,
               "max_abs_error": self.max_abs if self.last is not None else math.nan}
        if self.hist is None:
            out.update(lateness_stats(np.concatenate(self.late) if self.late else np.empty(0), self.ts))
            return out
        bins = np.array(sorted(self.hist), dtype=np.int64)
        cum = np.cumsum([self.hist[b] for b in bins.tolist()])

        def pct(q: float) -> float:  # the bin holding order statistic q (n - 1), at its centre
            i = int(np.searchsorted(cum, q / 100.0 * (self.n_late - 1), side="right"))
            return (float(bins[min(i, bins.size - 1)]) + 0.5) * 1e-7

        out.update(lateness_p50=pct(50.0), lateness_p99=pct(99.0), lateness_max=self.late_max,
                   overruns=self.overruns)
        return out


@dataclass
class LoopHooks:
    """Optional calls from the loop (each must be cheap: it runs in the loop's thread)."""

    #: after each block is in the file: (k0, block (7, n) in SIGNALS order, events of the block)
    on_block: Callable[[int, np.ndarray, list], None] | None = None


def run_loop(
    plan: Plan,
    device: Device,
    controller: Controller,
    runfile: RunFile,
    monitor: SafetyMonitor,
    stop: StopRequest,
    *,
    paced: bool = False,
    progress: Callable[[Progress], None] | None = None,
    finish: Callable[[Plan, dict], dict] | None = None,
    watch=(),
    hooks: LoopHooks | None = None,
    observer=None,
) -> LoopOutcome:
    """Execute ``plan``; always leaves the valve at centre and ``runfile`` closed.

    ``watch``: sample indices whose values the outcome keeps (``watched``);
    ``finish(plan, watched)`` (optional) returns extra root attributes (e.g. the
    warm-up's final error per move).
    ``observer`` (optional, e.g. pservo.view.publish.Publisher, the live view)
    gets ``start(plan, path=, limits=, paced=)``, then ``sample(k, t, reference,
    position, p1, p2, age, valve, lateness)`` every tick (it must cost well under
    a sample time and never wait), then ``end(status, reason, samples, metrics)``."""
    ts = plan.ts
    n = plan.n
    reference = plan.reference
    centre = device.valve.centre_v
    u_min, u_max = controller.u_min, controller.u_max
    clock = DeadlineClock(ts) if paced else VirtualClock()
    # A paced loop writes a block in steps, one per tick (RunFile.stage), so the
    # block is shortened by those ticks to stay within FLUSH_EVERY_S; with a
    # long sample time the slack holds the whole write at once.
    stepped = paced and ts <= STEPPED_WRITE_MAX_TS
    block = block_samples(ts, paced)
    hooks = hooks or LoopHooks()
    state = _State(plan, block, watch, paced)
    marks: dict[int, list[tuple[str, str]]] = {}
    for phase in plan.phases:
        marks.setdefault(phase.start, []).append(("phase", phase.name))
    for k, code, text in plan.marks:
        marks.setdefault(k, []).append((code, text))
    mark_at = sorted(marks)
    mark_at.append(n + 1)  # a sentinel past the end
    mark_i = 0
    next_mark = mark_at[0]

    status, reason = "complete", ""
    saturated = 0
    sat_events = 0
    in_sat = False
    last_valve = centre
    hurry = False
    events = state.events
    rec = state.rec  # position, valve, p1, p2, lateness of each sample of the block, flat
    extend = rec.extend
    # the per-sample calls, bound once (the tick's own cost is the point on a simulator)
    read = device.read_values
    command = device.command
    # Device.advance is "the hook, on a virtual clock"; bound here to the hook itself
    advance = device._advance if device.virtual_clock else None
    update = controller.update
    stuck = monitor.stuck.update
    check = monitor.check_values
    lim = monitor.limits
    lo, hi, max_err, watchdog = lim.position_min_m, lim.position_max_m, lim.max_error_m, lim.watchdog_s
    wait = clock.wait
    countdown = block
    refs, ref_base, ref_end = [], 0, 0
    perf_counter = time.perf_counter
    gc_was_enabled = gc.isenabled()
    try:
        controller.reset(measurement=device.read().position, output=0.0)
        if observer is not None:
            observer.start(plan, path=runfile.path, limits=monitor.limits, paced=paced)
        if paced:
            gc.collect()
            gc.disable()  # a collection in the loop costs milliseconds
        with low_timer_slack() if paced else nullcontext():  # sleeps end closer to when asked
            for k in range(n):
                late = wait(k) if (paced and k) else math.nan
                if k == next_mark:
                    t = k * ts
                    events.extend((t, code, text) for code, text in marks[k])
                    mark_i += 1
                    next_mark = mark_at[mark_i]
                x, p1, p2, age = read()
                if k >= ref_end:  # the set points as Python floats, a block at a time
                    refs = reference[k:k + 4096].tolist()
                    ref_base, ref_end = k, k + len(refs)
                r = refs[k - ref_base]
                # The safety checks (SafetyMonitor.check_values): the full check runs, and
                # decides, whenever this shortcut for "all fine" does not hold.
                if not (x - x == 0.0 and age <= watchdog and lo <= x <= hi and -max_err <= r - x <= max_err):
                    check(x, age, r)
                stuck_reason = stuck(x, last_valve)
                if stuck_reason is not None:
                    raise SafetyStop(stuck_reason)
                u = update(r, x)
                if u - u != 0.0:  # NaN or infinite
                    raise SafetyStop(f"the controller's output is not finite ({u!r})")
                wanted = centre + u
                v = command(wanted)
                last_valve = v
                extend((x, v, p1, p2, late))
                if observer is not None:
                    observer.sample(k, k * ts, r, x, p1, p2, age, v, late)
                if u <= u_min or u >= u_max or v != wanted:
                    saturated += 1
                    if not in_sat and sat_events < MAX_SATURATION_EVENTS:
                        sat_events += 1
                        events.append((k * ts, "saturation", f"valve command {wanted:.3f} V saturated, sent {v:.3f} V"))
                    in_sat = True
                else:
                    in_sat = False
                countdown -= 1
                if countdown <= 0 and not runfile.pending:
                    countdown = block
                    # A paced loop writes every block; a virtual-clock loop, far faster than
                    # real time, every FLUSH_EVERY_S of wall time (or MAX_BATCH samples).
                    if paced or len(rec) >= 5 * MAX_BATCH or perf_counter() - state.last_write >= FLUSH_EVERY_S:
                        state.write_block(runfile, stepped, hooks)
                    if progress is not None:
                        progress(Progress(plan.phase_at(k), k + 1, n, k * ts, plan.duration_s, r - x, paced))
                elif stepped and runfile.pending:
                    if runfile.write_step():
                        runfile.check_storage()
                if advance is not None:
                    advance(ts)
                if k == 0 and paced:
                    # The schedule starts after the first tick, whose first-time costs
                    # (JIT compilation, caches, the first file writes) are not the loop's,
                    # and a little later still, for writing where it starts: run time t
                    # is wall time clock_origin_unix + t (s since the epoch).
                    origin = time.time() + SCHEDULE_DELAY_S
                    clock.start(SCHEDULE_DELAY_S)
                    runfile.set_attrs(clock_origin_unix=origin, clock_origin=iso_utc(
                        datetime.datetime.fromtimestamp(origin, datetime.timezone.utc)))
                if stop.requested:
                    status, reason = "aborted", stop.reason
                    break
    except (SafetyStop, StorageFault) as exc:
        status, reason = "failed", str(exc)
    except HurryStop as exc:
        status, reason, hurry = "aborted", f"{stop.reason or 'interrupted'}; {exc}: orderly stop skipped", True
    except KeyboardInterrupt:  # no handler installed (stop_on_signals not used): still an orderly stop
        status, reason = "aborted", "interrupted (KeyboardInterrupt)"
    except Exception as exc:  # device errors and anything else: the run failed, the valve still centres
        if _from_interrupt(exc):  # a second Ctrl-C inside HDF5's call of the file writer (a SystemError)
            status, reason, hurry = "aborted", f"{stop.reason or 'interrupted'}; second interrupt: orderly stop skipped", True
        else:
            status, reason = "failed", f"{type(exc).__name__}: {exc}"
    finally:
        if gc_was_enabled:
            gc.enable()
    outcome = _stop(plan, device, runfile, state, status, reason, hurry, saturated, finish)
    if observer is not None:
        try:
            observer.end(outcome.status, outcome.reason, outcome.samples, outcome.metrics)
        except Exception:  # the view is no part of the run
            pass
    return outcome


class _State:
    """The block being recorded and what has been written (see the module docstring)."""

    def __init__(self, plan: Plan, block: int, watch, paced: bool):
        self.plan = plan
        self.block = block
        self.rec: list[float] = []
        self.events: list[tuple[float, str, str]] = []  # written with the next block
        self.written = 0  # samples handed to the file
        self.metrics = _Metrics(plan.test, plan.ts)
        self.watch = sorted(int(i) for i in watch)
        self.watched: dict[int, np.ndarray] = {}
        self.paced = paced
        self.last_write = time.perf_counter()

    def take(self) -> np.ndarray:
        """The samples recorded since the last block as a (7, n) block; the record emptied."""
        k0 = self.written
        m = len(self.rec) // 5
        k1 = k0 + m
        data = np.empty((len(SIGNALS), m))
        data[T] = np.arange(k0, k1, dtype=np.float64) * self.plan.ts
        data[REF] = self.plan.reference[k0:k1]
        data[POS:] = np.array(self.rec, dtype=np.float64).reshape(m, 5).T
        self.rec.clear()
        return data

    def note(self, k0: int, data: np.ndarray) -> None:
        k1 = k0 + data.shape[1]
        # The metrics are summed over pieces aligned to whole blocks of the plan, whatever
        # the writes (a simulation's depend on wall time): the same sums, to the last bit, every run.
        a = k0
        while a < k1:
            b = min(k1, (a // self.block + 1) * self.block)
            self.metrics.add(a, data[:, a - k0:b - k0])
            a = b
        for i in self.watch:
            if k0 <= i < k1:
                self.watched[i] = data[:, i - k0].copy()

    def write_block(self, runfile: RunFile, stepped: bool, hooks: LoopHooks) -> None:
        k0 = self.written
        data = self.take()
        self.note(k0, data)
        events = list(self.events)
        self.events.clear()
        runfile.stage(data, events)
        self.written = k0 + data.shape[1]
        self.last_write = time.perf_counter()
        if not stepped:
            runfile.write_all()
            runfile.check_storage()
        if hooks.on_block is not None:
            hooks.on_block(k0, data, events)


def _stop(plan, device, runfile, state: _State, status, reason, hurry, saturated, finish) -> LoopOutcome:
    """The orderly stop (module docstring)."""
    centre = device.valve.centre_v
    centring_error = _centre(device)  # first: the valve before any file work
    if centring_error:
        status, reason = "failed", f"{reason}; {centring_error}" if reason else centring_error
    outcome = LoopOutcome(status, reason, state.written + len(state.rec) // 5, {}, {}, saturated)
    try:
        if hurry:
            raise HurryStop()
        try:  # a fault since the last write (a virtual-clock loop writes every 0.2 s of wall time)
            runfile.check_storage()
        except StorageFault as exc:
            if str(exc) not in reason:
                status, reason = "failed", f"{reason}; {exc}" if reason else str(exc)
                outcome.status, outcome.reason = status, reason
        # The last sample records the centring command.
        k = outcome.samples
        t = k * plan.ts
        try:
            pos, p1, p2, _ = device.read_values()
        except Exception:
            pos = p1 = p2 = math.nan  # the device is gone
        stop_event = (t, "stop", f"{status}: {reason}" if reason else status)
        k0 = state.written
        data = state.take()
        last = np.array([[t], [float(plan.reference[min(k, plan.n - 1)])], [pos], [centre], [p1], [p2], [math.nan]])
        data = np.concatenate([data, last], axis=1)
        outcome.samples = k + 1
        state.note(k0, data)
        if runfile.writable and not runfile.closed:
            runfile.write_all()
            runfile.stage(data, [*state.events, stop_event])
            runfile.write_all()
        state.written = k0 + data.shape[1]
        metrics = state.metrics.result()
        outcome.metrics = metrics
        outcome.watched = state.watched
        if runfile.writable:
            runfile.set_metrics(metrics)
        if finish is not None:
            outcome.extra = finish(plan, state.watched) or {}
            if outcome.extra and runfile.writable:
                runfile.set_attrs(**outcome.extra)
        runfile.close(status, reason)
    except HurryStop:
        _hurried(device, runfile, outcome, status, reason, hurry)
    except Exception as exc:  # the file could not be finished: say so in it if possible
        if _from_interrupt(exc):
            # a second Ctrl-C inside HDF5's call of the file writer surfaces as a SystemError
            # caused by the HurryStop: it is the interrupt, not a failure of the file
            _hurried(device, runfile, outcome, status, reason, hurry)
        else:
            _centre(device)
            status = "failed"
            reason = f"{reason}; finishing the run file failed: {type(exc).__name__}: {exc}" if reason else (
                f"finishing the run file failed: {type(exc).__name__}: {exc}")
            outcome.status, outcome.reason = status, reason
            _close_quietly(runfile, status, reason)
    if runfile.fault:
        outcome.storage_fault = runfile.fault
        if runfile.fault not in outcome.reason:
            outcome.status = "failed"
            outcome.reason = f"{outcome.reason}; {runfile.fault}" if outcome.reason else runfile.fault
    return outcome


def _hurried(device, runfile: RunFile, outcome: LoopOutcome, status: str, reason: str, hurry: bool) -> None:
    """A second interrupt during the orderly stop: centre, mark the file, skip the rest."""
    _centre(device)
    if not hurry:
        reason = f"{reason}; second interrupt: orderly stop skipped" if reason else "second interrupt: orderly stop skipped"
    outcome.reason = reason
    _close_quietly(runfile, status, reason)


def _from_interrupt(exc: BaseException) -> bool:
    """Whether ``exc`` was caused by a KeyboardInterrupt (HurryStop) somewhere down its chain."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, KeyboardInterrupt):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


def _close_quietly(runfile: RunFile, status: str, reason: str) -> None:
    try:
        runfile.close(status, reason)
    except Exception:
        pass


def _centre(device: Device) -> str:
    """Valve to centre; the error text if the device refused."""
    try:
        device.centre()
        return ""
    except HurryStop:
        device.centre()
        return ""
    except Exception as exc:
        return f"centring the valve failed: {type(exc).__name__}: {exc}"

"""The sampled control loop: one plan, one device, one controller, one run file.

Each tick k (t_k = k ts): wait for the tick's deadline (wall clock) or not
(virtual clock); read the sensors; check safety; the controller's output u
(V relative to centre); command the valve at centre + u; record
(t, reference, position, valve actually sent, p1, p2, lateness); on a
virtual-clock device advance it by ts. The record goes into one
preallocated array; a block of at most 0.2 s of run time is written and
flushed to the run file as soon as it is full, right after the valve
command (in the tick's slack); a paced loop spreads that write over the next
few ticks, one dataset per tick. Events are written with the blocks.

Every way out goes through :func:`_stop`: valve to centre, a last sample
recording the centring command, the rest of the data, the stop event, the
metrics, the file closed with its status and reason. A second interrupt
during it (:class:`HurryStop`) cuts it short but still centres the valve and
closes the file.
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

from pservo.analysis.metrics import error_metrics, lateness_stats
from pservo.controllers.base import Controller
from pservo.devices.base import Device
from pservo.protocols.plans import Plan
from pservo.runner.clock import DeadlineClock, VirtualClock, low_timer_slack
from pservo.runner.safety import SafetyMonitor, SafetyStop
from pservo.runner.stopping import HurryStop, StopRequest
from pservo.store.runfile import SIGNALS, RunFile, iso_utc

#: longest stretch of run time between two writes to the file (s), design.md
FLUSH_EVERY_S = 0.2
#: the paced schedule starts this long after tick 0 (s), time to record where it starts
SCHEDULE_DELAY_S = 5e-3
#: a paced loop with ts up to this (s) writes a block in WRITE_STEPS ticks
STEPPED_WRITE_MAX_TS = 5e-3
WRITE_STEPS = len(SIGNALS) + 4  # the signals, the three event fields, the flush
#: saturation events recorded at most (the count is in the summary)
MAX_SATURATION_EVENTS = 50

T, REF, POS, VALVE, P1, P2, LATE = range(len(SIGNALS))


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
    data: np.ndarray  #: (7, samples) in SIGNALS order
    metrics: dict = field(default_factory=dict)
    saturated_samples: int = 0
    extra: dict = field(default_factory=dict)  #: root attributes added by ``finish``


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
    finish: Callable[[Plan, np.ndarray], dict] | None = None,
    observer=None,
) -> LoopOutcome:
    """Execute ``plan``; always leaves the valve at centre and ``runfile`` closed.

    ``finish(plan, data)`` (optional) returns extra root attributes computed
    from the recorded data (e.g. the warm-up's final error per move).
    ``observer`` (optional, e.g. pservo.view.publish.Publisher, the live view)
    gets ``start(plan, path=, limits=, paced=)``, then ``sample(k, t, reference,
    sample, valve, lateness)`` every tick (it must cost well under a sample time
    and never wait), then ``end(status, reason, samples, metrics)``."""
    ts = plan.ts
    n = plan.n
    reference = plan.reference
    centre = device.valve.centre_v
    clock = DeadlineClock(ts) if paced else VirtualClock()
    # A paced loop writes a block in steps, one per tick (RunFile.stage), so the
    # block is shortened by those ticks to stay within FLUSH_EVERY_S; with a
    # long sample time the slack holds the whole write at once.
    stepped = paced and ts <= STEPPED_WRITE_MAX_TS
    block = max(1, int(FLUSH_EVERY_S / ts + 1e-9) - (WRITE_STEPS if stepped else 0))
    events: list[tuple[float, str, str]] = []  # written with the next block
    data = np.full((len(SIGNALS), n + 1), np.nan)  # +1: the final centring sample
    marks: dict[int, list[tuple[str, str]]] = {}
    for phase in plan.phases:
        marks.setdefault(phase.start, []).append(("phase", phase.name))
    for k, code, text in plan.marks:
        marks.setdefault(k, []).append((code, text))

    status, reason = "complete", ""
    recorded = 0  # samples in `data`
    written = 0  # samples staged for the file
    saturated = 0
    sat_events = 0
    in_sat = False
    last_valve = centre
    hurry = False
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
                late = clock.wait(k) if k else math.nan
                t = k * ts
                if k in marks:
                    events.extend((t, code, text) for code, text in marks[k])
                s = device.read()
                r = reference[k]
                monitor.check(s, r, last_valve)
                u = controller.update(r, s.position)
                if not math.isfinite(u):
                    raise SafetyStop(f"the controller's output is not finite ({u!r})")
                v = device.command(centre + u)
                last_valve = v
                col = data[:, k]
                col[T] = t
                col[REF] = r
                col[POS] = s.position
                col[VALVE] = v
                col[P1] = s.p1
                col[P2] = s.p2
                col[LATE] = late
                recorded = k + 1
                if observer is not None:
                    observer.sample(k, t, r, s, v, late)
                sat = u <= controller.u_min or u >= controller.u_max or v != centre + u
                if sat:
                    saturated += 1
                    if not in_sat and sat_events < MAX_SATURATION_EVENTS:
                        sat_events += 1
                        events.append((t, "saturation", f"valve command {centre + u:.3f} V saturated, sent {v:.3f} V"))
                in_sat = sat
                if recorded - written >= block and not runfile.pending:
                    runfile.stage(data[:, written:recorded], events)
                    events = []
                    written = recorded
                    if not stepped:
                        runfile.write_all()
                    if progress is not None:
                        progress(Progress(plan.phase_at(k), recorded, n, t, plan.duration_s, r - s.position, paced))
                elif stepped and runfile.pending:
                    runfile.write_step()
                device.advance(ts)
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
    except SafetyStop as exc:
        status, reason = "failed", str(exc)
    except HurryStop as exc:
        status, reason, hurry = "aborted", f"{stop.reason or 'interrupted'}; {exc}: orderly stop skipped", True
    except KeyboardInterrupt:  # no handler installed (stop_on_signals not used): still an orderly stop
        status, reason = "aborted", "interrupted (KeyboardInterrupt)"
    except Exception as exc:  # device errors and anything else: the run failed, the valve still centres
        status, reason = "failed", f"{type(exc).__name__}: {exc}"
    finally:
        if gc_was_enabled:
            gc.enable()
    outcome = _stop(plan, device, runfile, data, recorded, written, events, status, reason, hurry, saturated, finish)
    if observer is not None:
        try:
            observer.end(outcome.status, outcome.reason, outcome.samples, outcome.metrics)
        except Exception:  # the view is no part of the run
            pass
    return outcome


def _stop(plan, device, runfile, data, k, written, events, status, reason, hurry, saturated, finish) -> LoopOutcome:
    """The orderly stop (module docstring); ``k`` samples recorded, ``written`` in the file."""
    centre = device.valve.centre_v
    centring_error = _centre(device)
    if centring_error:
        status, reason = "failed", f"{reason}; {centring_error}" if reason else centring_error
    outcome = LoopOutcome(status, reason, k, data[:, :k], {}, saturated)
    try:
        if hurry:
            raise HurryStop()
        # The last sample records the centring command.
        t = k * plan.ts
        col = data[:, k]
        col[T] = t
        col[REF] = plan.reference[min(k, plan.n - 1)]
        col[VALVE] = centre
        try:
            s = device.read()
            col[POS], col[P1], col[P2] = s.position, s.p1, s.p2
        except Exception:
            col[POS] = col[P1] = col[P2] = math.nan  # the device is gone
        k += 1
        outcome.samples, outcome.data = k, data[:, :k]
        runfile.write_all()
        runfile.stage(data[:, written:k], [*events, (t, "stop", f"{status}: {reason}" if reason else status)])
        runfile.write_all()
        i0, i1 = plan.test[0], min(plan.test[1], k)
        window = data[:, i0:i1] if i1 > i0 else data[:, :0]
        metrics = error_metrics(window[T], window[REF], window[POS])
        metrics.update(lateness_stats(data[LATE, :k], plan.ts))
        outcome.metrics = metrics
        runfile.set_metrics(metrics)
        if finish is not None:
            outcome.extra = finish(plan, outcome.data) or {}
            if outcome.extra:
                runfile.set_attrs(**outcome.extra)
        runfile.close(status, reason)
    except HurryStop:
        _centre(device)
        if not hurry:
            reason = f"{reason}; second interrupt: orderly stop skipped" if reason else "second interrupt: orderly stop skipped"
        outcome.reason = reason
        _close_quietly(runfile, status, reason)
    except Exception as exc:  # the file could not be finished (disk full, ...): say so in it if possible
        _centre(device)
        status = "failed"
        reason = f"{reason}; finishing the run file failed: {type(exc).__name__}: {exc}" if reason else (
            f"finishing the run file failed: {type(exc).__name__}: {exc}")
        outcome.status, outcome.reason = status, reason
        _close_quietly(runfile, status, reason)
    return outcome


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

"""High-level run functions: one call per acquisition command.

``run_warmup``, ``run_identify`` and ``run_track`` load the protocol, build
its plan, check it against the rig's soft limits, open the device (or use
an open one), write one run file and return a :class:`RunResult`. The
library never prints: a ``progress`` callback gets a
:class:`~pservo.runner.loop.Progress` every block.

Order, so that bad input leaves nothing behind and nothing moves: protocol
and options -> runs folder -> controller -> rig limits vs the test reference
-> device -> where the piston is -> the approach -> the run file -> the loop.

``device`` is a spec (``"sim"``, ``"model:SPEC"``, ``"can"``) or an open
:class:`~pservo.devices.base.Device` (left open afterwards, valve centred:
the demo runs several protocols on one simulated rig so that the warm-up's
friction state carries over). ``realtime`` paces the loop against the wall
clock with the runner's deadline clock; devices without a virtual clock
(``can``) are always paced. The runner owns the pacing, so devices it opens
are opened with ``realtime=False``.
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from pservo.controllers.base import Controller
from pservo.devices.base import Device
from pservo.errors import BadInput
from pservo.protocols import Plan, dft_plan, load_protocol, step_plan, track_plan, warmup_plan
from pservo.runner.loop import MAX_SATURATION_EVENTS, POS, REF, Progress, batch_bytes, chunk_samples, run_loop
from pservo.runner.safety import SafetyMonitor, check_plan, check_start
from pservo.runner.stopping import StopRequest, stop_on_signals
from pservo.store.rigfile import Rig, resolve_rig
from pservo.store.runfile import RunFile, ensure_runs_dir


#: samples one run may record: 24 h at 10 kHz. The samples are streamed to the file
#: (the loop keeps one block); the plan's reference (8 bytes a sample) is in memory.
MAX_SAMPLES = 864_000_000


@dataclass
class RunResult:
    path: Path  #: the run file
    kind: str
    status: str  #: complete, aborted, failed
    reason: str
    metrics: dict = field(default_factory=dict)  #: ise, iae, itae, max_abs_error (test window), lateness_*, overruns
    summary: dict = field(default_factory=dict)  #: kind-specific (see each run function)
    storage_fault: str = ""  #: why the run file could take no more data ("" if it could)

    @property
    def ok(self) -> bool:
        return self.status == "complete"


def draw_seed() -> int:
    """A fresh seed (recorded in the run) when none is given."""
    return secrets.randbelow(2**31)


def _device_kind(spec: str) -> str:
    name = spec.strip()
    if name.startswith("model:"):
        return "model"
    if name in ("sim", "can"):
        return name
    raise BadInput(f"unknown device {spec!r} (valid: sim, model:SPEC, can)")


def _rig_json(rig: Rig) -> dict:
    return {
        "name": rig.name,
        "kind": rig.kind,
        "path": str(rig.path) if rig.path else None,
        "valve": vars(rig.valve),
        "limits": vars(rig.limits),
        "raw": rig.raw,
    }


def _controller(spec, ts: float) -> Controller:
    if isinstance(spec, Controller):
        controller = spec
    else:
        from pservo.controllers import load_controller

        controller = load_controller(spec, ts)
    if abs(controller.ts - ts) > 1e-12 * ts:
        raise BadInput(f"the controller's sample time {controller.ts} s differs from the run's {ts} s")
    return controller


class JoinedReference:
    """The set point of a plan with its approach: the approach's samples, then the
    test's, without copying the test's (a 24 h reference at 1 kHz is 0.7 GB; two
    copies would be 1.4 GB). What the runner needs of an array: ``size``,
    ``len``, an index, a slice (a new array), ``np.asarray`` (a copy: avoid)."""

    def __init__(self, lead: np.ndarray, rest: np.ndarray):
        self.lead, self.rest = np.asarray(lead, dtype=float), np.asarray(rest, dtype=float)
        self.size = self.lead.size + self.rest.size
        self.shape = (self.size,)
        self.ndim = 1
        self.dtype = np.dtype(float)

    def __len__(self) -> int:
        return self.size

    def __getitem__(self, index):
        m = self.lead.size
        if isinstance(index, slice):
            start, stop, step = index.indices(self.size)
            if step != 1:
                return np.asarray(self)[index]
            if stop <= start:
                return np.empty(0)
            if stop <= m:
                return self.lead[start:stop].copy()
            if start >= m:
                return self.rest[start - m:stop - m].copy()
            return np.concatenate([self.lead[start:], self.rest[:stop - m]])
        k = int(index)
        if k < 0:
            k += self.size
        if not 0 <= k < self.size:
            raise IndexError(f"sample {index} of {self.size}")
        return self.lead[k] if k < m else self.rest[k - m]

    def __array__(self, dtype=None, copy=None):
        out = np.concatenate([self.lead, self.rest])
        return out if dtype is None else out.astype(dtype)


def _with_approach(plan: Plan, start_m: float) -> Plan:
    """``plan.with_approach(start_m)`` with the test's reference not copied: the
    result's reference is a :class:`JoinedReference` of the approach and it."""
    probe = replace(plan, reference=np.empty(0))
    full = probe.with_approach(start_m)  # the approach alone, every index shifted
    full.reference = JoinedReference(full.reference, plan.reference)
    return full


def execute_plan(
    plan: Plan,
    *,
    device: str | Device = "sim",
    rig_path: Path | None = None,
    runs_dir: Path = Path("runs"),
    seed: int | None = None,
    realtime: bool = False,
    progress: Callable[[Progress], None] | None = None,
    command_line: str = "",
    controller: str | Controller | None = None,
    finish: Callable[[Plan, dict], dict] | None = None,
    watch: Callable[[Plan], list[int]] | None = None,
    observer=None,
) -> RunResult:
    """Run a test plan (before its approach) and record it; see the module docstring.

    ``controller``: a spec or a Controller; None: the plan's spec. ``watch(full)``:
    the samples of the plan with its approach whose values ``finish(full, watched)`` needs.
    ``observer``: the loop's (see :func:`pservo.runner.loop.run_loop`), e.g. the live view's publisher."""
    seed = draw_seed() if seed is None else int(seed)
    control = _controller(plan.controller if controller is None else controller, plan.ts)
    if isinstance(device, Device):
        rig = getattr(device, "rig", None)
        if rig is None:
            raise BadInput(f"the {device.kind} device has no rig (soft limits) to run against")
    else:
        rig = resolve_rig(rig_path, _device_kind(device))
    check_plan(plan.reference, rig.limits, f"the {plan.kind} reference")  # before opening: nothing moves
    # From here on Ctrl-C and SIGTERM follow the stopping rules, the device's closing included.
    with stop_on_signals(StopRequest()) as stop:
        if isinstance(device, Device):
            dev, owned = device, False
        else:
            from pservo.devices import open_device

            dev, owned = open_device(device, rig_path, seed, realtime=False), True
        try:
            step = getattr(dev, "lockstep_step_s", None)  # a lockstep node steps its plant this much per command
            if step is not None and abs(step - plan.ts) > 1e-9 * plan.ts:
                raise BadInput(f"the device steps {step:g} s per sample (lockstep), the run's sample time is {plan.ts:g} s")
            start = dev.read().position
            check_start(start, rig.limits)
            full = _with_approach(plan, start)
            check_plan(full.reference, rig.limits,
                       f"the {plan.kind} reference, with the approach to its start at {plan.start_m:.6g} m,")
            if full.n > MAX_SAMPLES:
                raise BadInput(f"the run would record {full.n} samples, more than {MAX_SAMPLES}: "
                               f"shorten it or use a longer --ts")
            paced = realtime or not dev.virtual_clock
            if stop.requested:  # interrupted while the device opened: nothing recorded, nothing moved
                raise KeyboardInterrupt(stop.reason)
            watch = watch(full) if watch is not None else ()
            runs_dir = ensure_runs_dir(runs_dir)  # made here: bad input before this leaves no folder behind
            runfile = RunFile.create(
                runs_dir,
                plan.kind,
                device=dev.describe(),
                rig=_rig_json(rig),
                protocol=full.description,
                controller=control.describe(),
                seed=seed,
                command_line=command_line,
                attrs={**full.attrs, "ts": full.ts},
                chunk=chunk_samples(full.ts, paced),
                batch_bytes=batch_bytes(full.ts, paced),
                # Compression (deflate 1 + shuffle, about 1..6 us a sample: bench/long_run.py) where it pays:
                # a paced run has a sample time's slack for it and fills a disk over hours; a simulated
                # run would run that much slower, and is made again from its seed.
                compress=paced,
                expected_samples=full.n + 1,
                expected_events=len(full.marks) + len(full.phases) + MAX_SATURATION_EVENTS + 1,
            )
            if hasattr(dev, "start_trace"):  # CAN: the raw bus, beside the run file and named in it
                runfile.set_attrs(can_trace=dev.start_trace(runfile.path).name)
            monitor = SafetyMonitor(rig.limits, dev.valve.centre_v, full.ts)
            outcome = run_loop(full, dev, control, runfile, monitor, stop, paced=paced, progress=progress,
                               finish=finish, watch=watch, observer=observer)
            stop.done = True
        finally:
            if hasattr(dev, "stop_trace"):
                dev.stop_trace()
            if owned:
                dev.close()
    summary = {
        "samples": outcome.samples,
        "duration_s": outcome.samples * full.ts,
        "saturated_fraction": outcome.saturated_samples / max(outcome.samples, 1),
        "test_window_s": list(full.window_s),
        "paced": paced,
        **outcome.extra,
    }
    return RunResult(runfile.path, plan.kind, outcome.status, outcome.reason, outcome.metrics, summary,
                     outcome.storage_fault)


# the three commands --------------------------------------------------------
def run_warmup(
    device: str | Device = "sim",
    rig_path: Path | None = None,
    runs_dir: Path = Path("runs"),
    seed: int | None = None,
    moves: int | None = None,
    ts: float | None = None,
    realtime: bool = False,
    progress: Callable[[Progress], None] | None = None,
    protocol: str | Path | None = None,
    command_line: str = "",
    observer=None,
) -> RunResult:
    """The warm-up: ``moves`` (default the protocol's 40) seeded random moves
    under the P loop. ``summary["final_errors_m"]``: reference - position at
    the end of each move's dwell (the friction settling), also the run's
    ``final_errors_m`` attribute."""
    seed = draw_seed() if seed is None else int(seed)
    plan = warmup_plan(load_protocol(protocol, "warmup"), seed, moves=moves, ts=ts)
    return execute_plan(plan, device=device, rig_path=rig_path, runs_dir=runs_dir, seed=seed, realtime=realtime,
                        progress=progress, command_line=command_line, finish=_final_errors, watch=_move_ends,
                        observer=observer)


def _move_ends(plan: Plan) -> list[int]:
    return [m["stop"] - 1 for m in plan.description["moves"]]


def _final_errors(plan: Plan, watched: dict) -> dict:
    """reference - position (m) at the last sample of each recorded move."""
    ends = [i for i in _move_ends(plan) if i in watched]
    return {"final_errors_m": [float(watched[i][REF] - watched[i][POS]) for i in ends]}


def run_identify(
    kind: str,
    device: str | Device = "sim",
    rig_path: Path | None = None,
    runs_dir: Path = Path("runs"),
    seed: int | None = None,
    ts: float | None = None,
    realtime: bool = False,
    progress: Callable[[Progress], None] | None = None,
    protocol: str | Path | None = None,
    command_line: str = "",
    amplitude: float | None = None,
    period: float | None = None,
    m: int | None = None,
    observer=None,
) -> RunResult:
    """Identification under the P loop: ``kind`` "step" (point-to-point
    steps; the run's ``steps`` attribute lists [t_s, from_m, to_m] and each is
    an event ``step``) or "dft" (a square wave; ``amplitude`` m, ``period`` s
    and ``m`` override the protocol; the run's ``dft`` attribute gives the
    record window of 2M whole periods). ``summary`` repeats those attributes."""
    if kind == "step":
        if amplitude is not None or period is not None or m is not None:
            raise BadInput("--amplitude, --period and --m apply to `identify dft` only")
        plan = step_plan(load_protocol(protocol, "identify-step"), ts=ts)
    elif kind == "dft":
        plan = dft_plan(load_protocol(protocol, "identify-dft"), ts=ts, amplitude=amplitude, period=period, m=m)
    else:
        raise BadInput(f"unknown identification {kind!r}; expected step or dft")
    key = "steps" if kind == "step" else "dft"

    def finish(full: Plan, watched: dict) -> dict:
        return {key: full.attrs[key]}

    result = execute_plan(plan, device=device, rig_path=rig_path, runs_dir=runs_dir, seed=seed, realtime=realtime,
                          progress=progress, command_line=command_line, finish=finish, observer=observer)
    return result


def run_track(
    ref: str,
    controller: str | Controller | None = None,
    amplitude: float | None = None,
    offset: float | None = None,
    frequency: float | None = None,
    duration: float | None = None,
    ts: float | None = None,
    *,
    device: str | Device = "sim",
    rig_path: Path | None = None,
    runs_dir: Path = Path("runs"),
    seed: int | None = None,
    realtime: bool = False,
    progress: Callable[[Progress], None] | None = None,
    protocol: str | Path | None = None,
    command_line: str = "",
    observer=None,
) -> RunResult:
    """A tracking test: ``ref`` sine, step, ramp or multistep with
    ``controller`` (pid, fopid, a file, an expression, or a Controller; default
    the protocol's, fopid); the other options override the protocol's table.
    The metrics are over the test window (the approach excluded)."""
    spec = controller if isinstance(controller, (str, type(None))) else None
    plan = track_plan(load_protocol(protocol, "track"), ref, controller=spec, amplitude=amplitude, offset=offset,
                      frequency=frequency, duration=duration, ts=ts)
    return execute_plan(plan, device=device, rig_path=rig_path, runs_dir=runs_dir, seed=seed, realtime=realtime,
                        progress=progress, command_line=command_line,
                        controller=None if spec is not None or controller is None else controller, observer=observer)

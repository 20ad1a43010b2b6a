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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from pservo.controllers.base import Controller
from pservo.devices.base import Device
from pservo.errors import BadInput
from pservo.protocols import Plan, dft_plan, load_protocol, step_plan, track_plan, warmup_plan
from pservo.runner.loop import POS, REF, Progress, run_loop
from pservo.runner.safety import SafetyMonitor, check_plan, check_start
from pservo.runner.stopping import StopRequest, stop_on_signals
from pservo.store.rigfile import Rig, resolve_rig
from pservo.store.runfile import RunFile, ensure_runs_dir


#: samples one run may record (7 float64 signals each: 280 MB), e.g. 83 min at 1 kHz
MAX_SAMPLES = 5_000_000


@dataclass
class RunResult:
    path: Path  #: the run file
    kind: str
    status: str  #: complete, aborted, failed
    reason: str
    metrics: dict = field(default_factory=dict)  #: ise, iae, itae, max_abs_error (test window), lateness_*, overruns
    summary: dict = field(default_factory=dict)  #: kind-specific (see each run function)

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
    finish: Callable[[Plan, np.ndarray], dict] | None = None,
) -> RunResult:
    """Run a test plan (before its approach) and record it; see the module docstring.

    ``controller``: a spec or a Controller; None: the plan's spec."""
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
            full = plan.with_approach(start)
            check_plan(full.reference, rig.limits,
                       f"the {plan.kind} reference, with the approach to its start at {plan.start_m:.6g} m,")
            if full.n > MAX_SAMPLES:
                raise BadInput(f"the run would record {full.n} samples, more than {MAX_SAMPLES} "
                               f"(the loop keeps them in memory): shorten it or use a longer --ts")
            if stop.requested:  # interrupted while the device opened: nothing recorded, nothing moved
                raise KeyboardInterrupt(stop.reason)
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
            )
            if hasattr(dev, "start_trace"):  # CAN: the raw bus, beside the run file and named in it
                runfile.set_attrs(can_trace=dev.start_trace(runfile.path).name)
            monitor = SafetyMonitor(rig.limits, dev.valve.centre_v, full.ts)
            paced = realtime or not dev.virtual_clock
            outcome = run_loop(full, dev, control, runfile, monitor, stop, paced=paced, progress=progress, finish=finish)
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
    return RunResult(runfile.path, plan.kind, outcome.status, outcome.reason, outcome.metrics, summary)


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
) -> RunResult:
    """The warm-up: ``moves`` (default the protocol's 40) seeded random moves
    under the P loop. ``summary["final_errors_m"]``: reference - position at
    the end of each move's dwell (the friction settling), also the run's
    ``final_errors_m`` attribute."""
    seed = draw_seed() if seed is None else int(seed)
    plan = warmup_plan(load_protocol(protocol, "warmup"), seed, moves=moves, ts=ts)
    return execute_plan(plan, device=device, rig_path=rig_path, runs_dir=runs_dir, seed=seed, realtime=realtime,
                        progress=progress, command_line=command_line, finish=_final_errors)


def _final_errors(plan: Plan, data: np.ndarray) -> dict:
    """reference - position (m) at the last sample of each recorded move."""
    ends = [m["stop"] - 1 for m in plan.description["moves"] if m["stop"] - 1 < data.shape[1]]
    return {"final_errors_m": [float(data[REF, i] - data[POS, i]) for i in ends]}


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

    def finish(full: Plan, data: np.ndarray) -> dict:
        return {key: full.attrs[key]}

    result = execute_plan(plan, device=device, rig_path=rig_path, runs_dir=runs_dir, seed=seed, realtime=realtime,
                          progress=progress, command_line=command_line, finish=finish)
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
                        controller=None if spec is not None or controller is None else controller)

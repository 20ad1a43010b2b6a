"""One row of a sweep: one case, one controller, one reference, simulated by
the track command's own code path (:func:`pservo.runner.run_track` with the
device and the controller built as ``pservo --seed S --rig RIG track`` builds
them), so that every row equals that command bit for bit.

The run file the runner writes goes to a scratch folder of the process and is
deleted once its metrics are read. A case that cannot run (parameters out of
range) or whose run fails (soft limits, a diverging loop) is a row with its
status and reason, never an exception.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pservo.errors import BadInput, PservoError

#: status of a row: complete (ran to the end), failed (the run stopped: limits, divergence), error (could not run)
STATUSES = ("pending", "complete", "failed", "aborted", "error")
METRICS = ("ise", "iae", "itae", "max_abs_error", "saturated_fraction", "duration")


@dataclass
class Context:
    """What every row of one sweep shares (built once per process)."""

    spec: object
    rig: object
    ts: float
    base_params: tuple  #: ControllerParams per controller, at the run's sample time
    model: object = None  #: the resolved model (model devices)
    model_section: dict | None = None
    sim_section: dict | None = None


def prepare(spec) -> Context:
    """Load the rig, the controllers and the protocol once; BadInput if any is wrong
    or a varied controller parameter does not apply (e.g. lam on a PID)."""
    from pservo.controllers import resolve_controller_params
    from pservo.protocols.files import load_protocol
    from pservo.protocols.plans import track_plan
    from pservo.store.rigfile import resolve_rig

    proto = load_protocol(spec.protocol, "track")
    ts = track_plan(proto, spec.references[0], ts=spec.ts).ts
    kind = spec.device_kind
    rig = resolve_rig(Path(spec.rig) if spec.rig else None, kind)
    if rig.kind != kind and not (kind == "model"):
        raise BadInput(f"rig file {rig.path} describes a {rig.kind!r} rig, not a simulated one")
    params = []
    for name, c in zip(spec.controller_names, spec.controllers):
        p = resolve_controller_params(c, ts)
        for v in spec.vary:
            if v.target == "controller" and v.controller in (None, name):
                if p.type == "terms":
                    raise BadInput(f"[vary.{v.name}]: the controller {name} is a sum of terms; kp, ki, kd, lam, mu "
                                   f"apply to pid and fopid controllers")
                if p.type == "pid" and v.param in ("lam", "mu"):
                    raise BadInput(f"[vary.{v.name}]: {v.param} applies to fopid controllers, {name} is a pid")
        params.append(p)
    ctx = Context(spec=spec, rig=rig, ts=ts, base_params=tuple(params))
    if kind == "sim":
        from pservo.devices.sim import params_from_section

        ctx.sim_section = {**rig.section("sim"), **spec.sim}
        params_from_section(ctx.sim_section, f"{spec.source}: [sim]")  # the fixed part must be valid
    else:
        from pservo.devices.model import model_options
        from pservo.store.modelfile import resolve_model

        ctx.model = resolve_model(spec.device[len("model:"):].strip())
        unit_in, unit_out = ctx.model.input.get("unit", "V"), ctx.model.output.get("unit", "m")
        if unit_in != "V" or unit_out != "m":
            raise BadInput(f"{spec.device}: the model device needs valve volts (V) to position (m), "
                           f"not {unit_in} to {unit_out}")
        ctx.model_section = {**rig.section("model"), **spec.model}
        model_options(ctx.model_section, f"{spec.source}: [model]")
    return ctx


def device_for(ctx: Context, values: dict, seed: int):
    """The device of one case, as open_device builds it from a rig file whose
    section carries the case's values."""
    spec = ctx.spec
    device_values = {v.param: values[v.name] for v in spec.vary if v.target == "device"}
    if spec.device_kind == "sim":
        from pservo.devices.sim import SimDevice, params_from_section

        params, options = params_from_section({**ctx.sim_section, **device_values}, "case")
        return SimDevice(params, seed, rig=ctx.rig, realtime=False, **options)
    from pservo.devices.model import ModelDevice, model_options

    gain = device_values.pop("plant_gain", None)
    options = model_options({**ctx.model_section, **device_values}, "case")
    tf = ctx.model.tf if gain is None else ctx.model.tf * float(gain)
    model_spec = spec.device[len("model:"):].strip()
    return ModelDevice(tf, seed, rig=ctx.rig, realtime=False,
                       model_spec=model_spec if gain is None else f"{gain!r}*({model_spec})", **options)


def controller_params_for(ctx: Context, c: int, values: dict):
    name = ctx.spec.controller_names[c]
    p = ctx.base_params[c]
    changes = {v.param: float(values[v.name]) for v in ctx.spec.vary
               if v.target == "controller" and v.controller is None}
    changes.update({v.param: float(values[v.name]) for v in ctx.spec.vary
                    if v.target == "controller" and v.controller == name})
    if changes:
        p = p.replace(**changes)
        p.check()
    return p


_SCRATCH: str | None = None


def _scratch() -> Path:
    global _SCRATCH
    if _SCRATCH is None or not os.path.isdir(_SCRATCH):
        _SCRATCH = tempfile.mkdtemp(prefix="pservo-sweep-")
    return Path(_SCRATCH)


def simulate_row(ctx: Context, values: dict, c: int, ref: str, seed: int) -> dict:
    """One closed-loop simulation: metrics, status and reason (see the module doc)."""
    from pservo.controllers import controller_from_params
    from pservo.runner import run_track

    t0 = time.perf_counter()
    out = {k: math.nan for k in METRICS}
    scratch = _scratch()
    try:
        params = controller_params_for(ctx, c, values)
        device = device_for(ctx, values, seed)
        try:
            result = run_track(ref, controller_from_params(params), ts=ctx.ts, device=device, runs_dir=scratch,
                               seed=seed, protocol=ctx.spec.protocol)
        finally:
            device.close()
        for k in ("ise", "iae", "itae", "max_abs_error"):
            out[k] = float(result.metrics.get(k, math.nan))
        out["saturated_fraction"] = float(result.summary.get("saturated_fraction", math.nan))
        out["duration"] = float(result.summary.get("duration_s", math.nan))
        out["status"], out["reason"] = result.status, result.reason or ""
    except PservoError as exc:
        out["status"], out["reason"] = "error", str(exc)
    except (ArithmeticError, ValueError, np.linalg.LinAlgError) as exc:
        out["status"], out["reason"] = "error", f"{type(exc).__name__}: {exc}"
    finally:
        for f in scratch.iterdir():
            if f.is_file():
                f.unlink()
            else:
                shutil.rmtree(f, ignore_errors=True)
    out["seconds"] = time.perf_counter() - t0
    return out


_CONTEXTS: dict = {}


def run_chunk(spec_dict: dict, rows: list) -> list:
    """Simulate ``rows`` ([row, case values dict, controller index, ref, seed]):
    the Dask task. Returns [(row, result dict), ...]. The context is cached
    per process by the sweep's fingerprint."""
    from pservo.sweep.spec import SweepSpec

    key = spec_dict.get("_fingerprint") or repr(sorted(spec_dict.items()))
    ctx = _CONTEXTS.get(key)
    if ctx is None:
        ctx = prepare(SweepSpec.from_dict(spec_dict))
        _CONTEXTS.clear()
        _CONTEXTS[key] = ctx
    return [(row, simulate_row(ctx, values, c, ref, seed)) for row, values, c, ref, seed in rows]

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
    loops: dict | None = None  #: engine loopsim: Loop per (plant gain, quantisation)
    references: dict | None = None  #: engine loopsim: ref -> reference relative to its start (m)
    starts: dict | None = None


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


def plant_of(tf, gain: float = 1.0, time_scale: float = 1.0):
    """The model times ``gain``, on a time axis stretched by ``time_scale``:
    gain * H(time_scale * s) (each term c s^a becomes c time_scale^a s^a); a
    time scale of 2 makes every time constant twice as long (a heavier load)."""
    from pservo.fractional import FOTF

    if not (gain > 0 and math.isfinite(gain)):
        raise BadInput(f"plant_gain must be positive, not {gain}")
    if not (time_scale > 0 and math.isfinite(time_scale)):
        raise BadInput(f"plant_time_scale must be positive, not {time_scale}")
    if time_scale != 1.0:
        tf = FOTF([(c * time_scale**a, a) for c, a in tf.num], [(c * time_scale**a, a) for c, a in tf.den])
    return tf if gain == 1.0 else tf * float(gain)


def population(spec, tf) -> list:
    """The plants of a sweep's cases (plant_gain, plant_time_scale applied to ``tf``):
    the population of ``tune --robust``. BadInput if the sweep varies anything else."""
    from pservo.sweep.cases import case_values

    others = [v.name for v in spec.vary if v.param not in ("plant_gain", "plant_time_scale")]
    if others:
        raise BadInput(f"{spec.source}: robust tuning varies the model's plant_gain and plant_time_scale only, "
                       f"not {', '.join(others)}")
    if spec.device_kind != "model":
        raise BadInput(f"{spec.source}: robust tuning needs a model population (device = \"model:...\"), not {spec.device!r}")
    values = case_values(spec)
    n = len(next(iter(values.values()))) if values else spec.samples
    out = []
    for i in range(n):
        g = next((float(values[v.name][i]) for v in spec.vary if v.param == "plant_gain"), 1.0)
        k = next((float(values[v.name][i]) for v in spec.vary if v.param == "plant_time_scale"), 1.0)
        out.append(plant_of(tf, g, k))
    return out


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

    gain = device_values.pop("plant_gain", 1.0)
    scale = device_values.pop("plant_time_scale", 1.0)
    options = model_options({**ctx.model_section, **device_values}, "case")
    tf = plant_of(ctx.model.tf, gain, scale)
    model_spec = spec.device[len("model:"):].strip() if (gain, scale) == (1.0, 1.0) else str(tf)
    return ModelDevice(tf, seed, rig=ctx.rig, realtime=False, model_spec=model_spec, **options)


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


def _loop_for(ctx: Context, values: dict):
    """The tuner's loop (pservo.analysis.loopsim.Loop) of a case's model (engine loopsim)."""
    from pservo.analysis.loopsim import Loop

    gain = next((float(values[v.name]) for v in ctx.spec.vary if v.param == "plant_gain"), 1.0)
    scale = next((float(values[v.name]) for v in ctx.spec.vary if v.param == "plant_time_scale"), 1.0)
    section = {**ctx.model_section, **{v.param: float(values[v.name]) for v in ctx.spec.vary
                                       if v.target == "device" and v.param not in ("plant_gain", "plant_time_scale")}}
    quantum = float(section.get("quantisation_m") or 0.0)
    key = (gain, scale, quantum)
    if ctx.loops is None:
        ctx.loops = {}
    loop = ctx.loops.get(key)
    if loop is None:
        valve = ctx.rig.valve
        loop = Loop(plant_of(ctx.model.tf, gain, scale), ctx.ts, valve.min_v - valve.centre_v, valve.max_v - valve.centre_v, quantum)
        if len(ctx.loops) > 64:
            ctx.loops.clear()
        ctx.loops[key] = loop
    return loop, float(section.get("initial_position_m", 0.3))


def _loopsim_row(ctx: Context, values: dict, c: int, ref: str) -> dict:
    """engine loopsim: the loop from rest at the reference's start, metrics over the test."""
    from pservo.analysis.metrics import error_metrics

    if ctx.references is None:
        from pservo.analysis.tune import track_references

        ctx.references = track_references(ctx.ts, ctx.spec.protocol, ctx.spec.references)
        from pservo.protocols.files import load_protocol
        from pservo.protocols.plans import track_plan

        proto = load_protocol(ctx.spec.protocol, "track")
        ctx.starts = {r: track_plan(proto, r, ts=ctx.spec.ts).start_m for r in ctx.spec.references}
    loop, _ = _loop_for(ctx, values)
    params = controller_params_for(ctx, c, values)
    r = ctx.references[ref]
    res = loop.simulate(params, r)
    t = ctx.ts * np.arange(len(r))
    out = error_metrics(t, r, res.y)
    lo, hi = max(loop.u_min, params.u_min), min(loop.u_max, params.u_max)
    out["saturated_fraction"] = float(np.mean((res.u <= lo) | (res.u >= hi)))
    out["duration"] = len(r) * ctx.ts
    lim = ctx.rig.limits
    e = np.abs(r - res.y)
    position = ctx.starts[ref] + res.y
    out["status"], out["reason"] = "complete", ""
    if not np.all(np.isfinite(res.y)):
        out["status"], out["reason"] = "failed", "diverging loop: the position is not finite"
    elif np.max(e) > lim.max_error_m:
        out["status"] = "failed"
        out["reason"] = f"diverging loop: |reference - position| = {np.max(e):.4f} m > max_error_m = {lim.max_error_m:g} m"
    elif position.min() < lim.position_min_m or position.max() > lim.position_max_m:
        out["status"] = "failed"
        out["reason"] = (f"soft limit: the position leaves [{lim.position_min_m:g}, {lim.position_max_m:g}] m "
                         f"(reaches {position.min():.4f}..{position.max():.4f} m)")
    return out


def simulate_row(ctx: Context, values: dict, c: int, ref: str, seed: int) -> dict:
    """One closed-loop simulation: metrics, status and reason (see the module doc)."""
    c0 = time.process_time()
    if ctx.spec.engine == "loopsim":
        t0 = time.perf_counter()
        try:
            out = _loopsim_row(ctx, values, c, ref)
        except PservoError as exc:
            out = {k: math.nan for k in METRICS}
            out["status"], out["reason"] = "error", str(exc)
        out["seconds"] = time.perf_counter() - t0
        out["cpu_seconds"] = time.process_time() - c0
        return out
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
    out["cpu_seconds"] = time.process_time() - c0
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

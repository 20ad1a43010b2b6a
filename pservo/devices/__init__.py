"""Devices: one small interface (:class:`Device`), back ends picked by name.

``open_device("sim" | "model:SPEC" | "can", rig_path, seed, realtime)`` is the
factory the runner and the CLI use (docs/CONTRACTS.md, ``--device``). Back ends are
imported only when asked for, so that ``--device model:...`` never loads numba
and ``--device sim`` never loads python-can.
"""

from __future__ import annotations

import time
from pathlib import Path

from pservo.devices.base import Device, Sample, ValveRange
from pservo.errors import BadInput

#: The device names ``--device`` accepts.
DEVICE_NAMES = ("sim", "model:SPEC", "can")

__all__ = ["Device", "Sample", "ValveRange", "DEVICE_NAMES", "open_device", "WallClockPacer"]


class WallClockPacer:
    """Paces a virtual clock to the wall clock (``--realtime``): sleeps so that
    device time t (s) never runs ahead of time.perf_counter() since the first call."""

    def __init__(self) -> None:
        self._origin: float | None = None

    def wait_until(self, device_t_s: float) -> None:
        now = time.perf_counter()
        if self._origin is None:
            self._origin = now - device_t_s
        delay = self._origin + device_t_s - now
        if delay > 0:
            time.sleep(delay)


def open_device(spec: str, rig_path: Path | None = None, seed: int | None = None, realtime: bool = False) -> Device:
    """The device named by ``spec``:

    - ``"sim"``: :class:`~pservo.devices.sim.SimDevice` from the rig file's
      ``[sim]`` section (default ``calibrations/laski/rig-sim.toml``);
    - ``"model:SPEC"``: :class:`~pservo.devices.model.ModelDevice` driven by the
      model SPEC (a model file, a shipped name G/H/H_fo, or an expression in s),
      with the rig file's valve, limits and ``[model]`` section;
    - ``"can"``: a real rig over CAN (``pservo.devices.can.open_can_device``).

    Raises BadInput for an unknown name or a bad rig file.
    """
    from pservo.store.rigfile import resolve_rig  # here: rigfile imports devices.base

    if not isinstance(spec, str):
        raise BadInput(f"device must be a name ({', '.join(DEVICE_NAMES)}), not {spec!r}")
    name = spec.strip()
    if name == "sim":
        from pservo.devices.sim import SimDevice, params_from_section

        rig = resolve_rig(rig_path, "sim")
        if rig.kind != "sim":
            raise BadInput(f"rig file {rig.path} describes a {rig.kind!r} rig, not a simulated one")
        params, options = params_from_section(rig.section("sim"), f"rig file {rig.path} [sim]")
        _check_limits_within_stroke(rig, params)
        return SimDevice(params, seed, rig=rig, realtime=realtime, **options)
    if name.startswith("model:"):
        from pservo.devices.model import ModelDevice, model_options
        from pservo.store.modelfile import resolve_model

        model_spec = name[len("model:") :].strip()
        if not model_spec:
            raise BadInput("device 'model:' needs a model: a file, G, H, H_fo, or an expression in s")
        model = resolve_model(model_spec)
        unit_in, unit_out = model.input.get("unit", "V"), model.output.get("unit", "m")
        if unit_in != "V" or unit_out != "m":
            # e.g. G(s): a closed-loop model from the set point (m), not a plant
            raise BadInput(
                f"model {model_spec!r} maps {model.input.get('name', '?')} ({unit_in}) to "
                f"{model.output.get('name', '?')} ({unit_out}); the model device needs valve volts (V) to position (m)"
            )
        rig = resolve_rig(rig_path, "model")
        options = model_options(rig.section("model"), f"rig file {rig.path} [model]")
        return ModelDevice(model.tf, seed, rig=rig, realtime=realtime, model_spec=model_spec, **options)
    if name == "can":
        from pservo.devices.can import open_can_device

        return open_can_device(resolve_rig(rig_path, "can"), seed)
    raise BadInput(f"unknown device {spec!r} (valid: {', '.join(DEVICE_NAMES)})")


def _check_limits_within_stroke(rig, params) -> None:
    """Soft limits the sensor can never read (outside the stroke's readings) would
    never trip: a check disabled by its own setting is bad input (issue 10)."""
    ends = sorted((params.sensor_offset_m, params.sensor_offset_m + params.sensor_gain * params.stroke_m))
    lim = rig.limits
    for key, value in (("position_min_m", lim.position_min_m), ("position_max_m", lim.position_max_m)):
        if not ends[0] <= value <= ends[1]:
            raise BadInput(
                f"rig file {rig.path} [limits] {key} = {value:g} m lies outside the readings of the stroke "
                f"({ends[0]:g}..{ends[1]:g} m): that soft limit could never stop a run"
            )

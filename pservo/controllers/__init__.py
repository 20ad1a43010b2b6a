"""Real-time controllers: PID, PI^lambda D^mu and sums of k s^a as discrete filters.

``load_controller(spec, ts=None)`` is what the runner and the CLI call:
``spec`` is ``pid`` or ``fopid`` (the paper's, shipped under
``calibrations/laski/``), a controller TOML file, or an expression that is a
sum of terms k*s^a (``"4"`` is a P controller,
``"7.609+29.365*s^-0.011+0.799*s^1.134"`` the paper's FOPID).
"""

from __future__ import annotations

from pathlib import Path

from pservo.controllers.base import Controller
from pservo.controllers.params import (
    DEFAULT_TS,
    Implementation,
    ControllerParams,
    load_controller_params,
    params_from_terms,
    save_controller_params,
)
from pservo.controllers.sumofpowers import SumOfPowersController
from pservo.errors import BadInput
from pservo.store.schema import is_file

#: Names that mean the paper's controllers.
SHIPPED_CONTROLLERS = {
    "pid": "laski/pid.toml",
    "fopid": "laski/fopid.toml",
    # the same with the simulation study's valve limit (+-0.35 V)
    "pid-study": "laski/pid-study.toml",
    "fopid-study": "laski/fopid-study.toml",
}


def controller_from_params(params: ControllerParams) -> SumOfPowersController:
    """A controller from parameters (fast: the filters are designed on first use, cached)."""
    return SumOfPowersController(params)


def resolve_controller_params(spec: str, ts: float | None = None) -> ControllerParams:
    """The parameters behind a command-line SPEC (see :func:`load_controller`)."""
    from pservo.fractional import parse
    from pservo.paths import calibration

    if not isinstance(spec, str) or not spec.strip():
        raise BadInput("controller must be pid, fopid, a controller file or an expression such as \"4\"")
    text = spec.strip()
    if text in SHIPPED_CONTROLLERS:
        params = load_controller_params(calibration(SHIPPED_CONTROLLERS[text]))
    elif text.endswith(".toml") or is_file(text):
        params = load_controller_params(Path(text))
    else:
        params = params_from_terms(parse(text), text=text)
    if ts is not None:
        params = params.replace(ts=float(ts))
    params.check()
    return params


def load_controller(spec: str, ts: float | None = None) -> SumOfPowersController:
    """A controller from ``pid``, ``fopid``, a controller file or an expression; ``ts`` (s)
    overrides the file's sample time (default 1e-3 s)."""
    return controller_from_params(resolve_controller_params(spec, ts))


def save_controller_file(path, controller_or_params) -> None:
    """Write a controller file (TOML, design.md) from a controller or its parameters."""
    params = getattr(controller_or_params, "params", controller_or_params)
    if not isinstance(params, ControllerParams):
        raise BadInput(f"cannot save {type(controller_or_params).__name__} as a controller file")
    save_controller_params(Path(path), params)


def load_controller_file(path) -> SumOfPowersController:
    return controller_from_params(load_controller_params(Path(path)))


__all__ = [
    "Controller",
    "ControllerParams",
    "Implementation",
    "SumOfPowersController",
    "DEFAULT_TS",
    "load_controller",
    "load_controller_file",
    "save_controller_file",
    "controller_from_params",
    "resolve_controller_params",
    "params_from_terms",
]

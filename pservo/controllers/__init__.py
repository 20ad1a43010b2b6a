"""Real-time controllers: PID, PI^lambda D^mu and sums of k s^a as discrete filters.

``load_controller(spec, ts=None)`` is what the runner and the CLI call:
``spec`` is ``pid`` or ``fopid`` (the paper's, shipped under
``calibrations/laski/``), a controller TOML file, or an expression that is a
sum of terms k*s^a (``"4"`` is a P controller,
``"7.609+29.365*s^-0.011+0.799*s^1.134"`` the paper's FOPID).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from pservo.controllers.base import Controller
from pservo.controllers.params import (
    DEFAULT_TS,
    Implementation,
    ControllerParams,
    load_controller_params,
    params_from_terms,
    save_controller_params,
)
from pservo.errors import BadInput
from pservo.store.schema import is_file

if TYPE_CHECKING:
    from pservo.controllers.sumofpowers import SumOfPowersController


def __getattr__(name: str):
    # the real-time controller on first use: ``import pservo.controllers.params`` (validation)
    # loads none of the realisation code
    if name == "SumOfPowersController":
        from pservo.controllers.sumofpowers import SumOfPowersController

        return SumOfPowersController
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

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
    from pservo.controllers.sumofpowers import SumOfPowersController

    return SumOfPowersController(params)


def _resolve(spec: str, ts: float | None) -> tuple[ControllerParams, dict | None, str, float | None]:
    """(parameters, the file's [realisation] table or None, what to call it in messages,
    ``ts`` if it overrode the file's sample time else None)."""
    from pservo.fractional import parse
    from pservo.paths import calibration
    from pservo.store.modelfile import read_toml

    if not isinstance(spec, str) or not spec.strip():
        raise BadInput("controller must be pid, fopid, a controller file or an expression such as \"4\"")
    text = spec.strip()
    stored = None
    if text in SHIPPED_CONTROLLERS or text.endswith(".toml") or is_file(text):
        path = calibration(SHIPPED_CONTROLLERS[text]) if text in SHIPPED_CONTROLLERS else Path(text)
        where = f"controller file {path}"
        data = read_toml(path, "controller")
        params = ControllerParams.from_dict(data, where)
        stored = data.get("realisation")
        where = f"controller {text}" if text in SHIPPED_CONTROLLERS else where
    else:
        params = params_from_terms(parse(text), text=text)
        where = f"controller {text}"
    override = None
    if ts is not None and float(ts) != params.ts:
        override = float(ts)
        params = params.replace(ts=override)
        where += f" at ts = {override:g} s"
    params.check()
    return params, stored, where, override


def resolve_controller_params(spec: str, ts: float | None = None) -> ControllerParams:
    """The parameters behind a command-line SPEC (see :func:`load_controller`)."""
    return _resolve(spec, ts)[0]


def load_controller(spec: str, ts: float | None = None, cache: bool = True) -> SumOfPowersController:
    """A controller from ``pid``, ``fopid``, a controller file or an expression; ``ts`` (s)
    overrides the file's sample time (default 1e-3 s).

    The controller runs the file's stored realisation (its ``[realisation]``
    table) when that matches the parameters: nothing is designed. Otherwise
    the per-user cache's (``cache``), else it is designed now and cached; a
    :class:`~pservo.controllers.realisation.RealisationNote` warning says so
    when that design optimised or a stored one was stale
    (:mod:`pservo.controllers.realisation`). ``controller.realisation.source``
    is "stored", "cached" or "designed"."""
    from pservo.controllers.realisation import realise
    from pservo.controllers.sumofpowers import SumOfPowersController

    params, stored, where, override = _resolve(spec, ts)
    return SumOfPowersController(params, realise(params, stored, where, cache=cache, spec=spec.strip(), ts=override))


def design_controller_file(spec: str, out, ts: float | None = None) -> tuple[SumOfPowersController, float]:
    """``pservo design``: design SPEC's realisation (at ``ts``, default the file's)
    and write the controller file ``out`` with it as its ``[realisation]`` table
    (a file's comments and layout kept; an expression written from its parameters).
    Returns (the controller, the design's wall time in s)."""
    import time

    from pservo.controllers.realisation import controller_file_text, design
    from pservo.controllers.sumofpowers import SumOfPowersController
    from pservo.paths import calibration

    params = _resolve(spec, ts)[0]
    text = spec.strip()
    source = None
    if text in SHIPPED_CONTROLLERS or text.endswith(".toml") or is_file(text):
        path = calibration(SHIPPED_CONTROLLERS[text]) if text in SHIPPED_CONTROLLERS else Path(text)
        try:
            source = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise BadInput(f"cannot read controller file {path}: {exc}") from None
    t0 = time.perf_counter()
    real = design(params)
    seconds = time.perf_counter() - t0
    _write_text(Path(out), controller_file_text(params, real, source))
    return SumOfPowersController(params, real), seconds


def save_controller_file(path, controller_or_params, realisation: bool = True) -> None:
    """Write a controller file (TOML, docs/controllers.md) from a controller or its
    parameters, with its ``[realisation]`` (designed now unless the controller
    carries one: a tuned controller is designed once, when it is written)."""
    params = getattr(controller_or_params, "params", controller_or_params)
    if not isinstance(params, ControllerParams):
        raise BadInput(f"cannot save {type(controller_or_params).__name__} as a controller file")
    if not realisation:
        save_controller_params(Path(path), params)
        return
    from pservo.controllers.realisation import controller_file_text, design

    params.check()
    real = getattr(controller_or_params, "realisation", None) or design(params)
    _write_text(Path(path), controller_file_text(params, real, None))


def _write_text(out: Path, content: str) -> None:
    """Write atomically (pservo.store.atomic): a partial file never replaces a good one."""
    from pservo.store.atomic import write_atomic

    write_atomic(out, lambda tmp: tmp.write_text(content, encoding="utf-8"), "controller file")


def load_controller_file(path) -> SumOfPowersController:
    return load_controller(str(path))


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
    "design_controller_file",
    "resolve_controller_params",
    "params_from_terms",
]

"""Model tools (no device): ``pservo response`` and ``pservo bode`` (design.md).

``response PLANT [--controller C]``: the step, ramp or impulse response of a
model, or of the unity-feedback loop P C / (1 + P C) with the ideal continuous
controller C (exact: :mod:`pservo.fractional.timeresp`); csv columns ``t,y``.

``bode SYSTEM``: the exact frequency response of a model or a controller; with
``--ts`` (controllers) also that of the real-time discrete implementation;
csv columns ``w,mag_db,phase_deg`` then ``mag_db_impl,phase_deg_impl``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING

import click

from pservo.cli.context import AppContext, plain, refuse_directory
from pservo.errors import BadInput, PservoError

if TYPE_CHECKING:
    import numpy as np  # imported by the commands (start-up, issue 12)

FORMATS = ["table", "csv", "json"]
#: Rows shown by ``--format table`` (csv and json give every sample).
TABLE_ROWS = 21


def _positive(name: str, value: float) -> float:
    if not (math.isfinite(value) and value > 0):
        raise BadInput(f"{name} must be a positive number, not {value:g}")
    return value


def _controller_tf(spec: str):
    from pservo.controllers import load_controller

    refuse_directory(spec, "a controller file or expression")
    return load_controller(spec).ideal_tf()


def _check_plot(path) -> None:
    if path is not None and path.suffix.lower() != ".png":
        raise BadInput(f"--plot file must end in .png, not {path.name!r}")


def _is_controller_spec(spec: str) -> bool:
    """pid, fopid or a TOML file with a controller ``type``."""
    from pservo.controllers import SHIPPED_CONTROLLERS
    from pservo.store.modelfile import read_toml

    text = spec.strip()
    if text in SHIPPED_CONTROLLERS:
        return True
    if text.endswith(".toml") or Path(text).is_file():
        return "type" in read_toml(Path(text), "model or controller")
    return False


def _number(x: float) -> str:
    return repr(float(x)) if math.isfinite(x) else ("inf" if x > 0 else "-inf" if x < 0 else "nan")


def _json_number(x: float):
    return float(x) if math.isfinite(x) else None


def _emit(app: AppContext, fmt: str, columns: dict[str, "np.ndarray"], meta: dict, title: str) -> None:
    names = list(columns)
    n = len(columns[names[0]])
    if fmt == "csv":
        lines = [",".join(names)]
        lines += [",".join(_number(columns[c][i]) for c in names) for i in range(n)]
        click.echo("\n".join(lines))
    elif fmt == "json":
        data = dict(meta)
        data.update({c: [_json_number(v) for v in columns[c]] for c in names})
        click.echo(json.dumps(data))
    else:
        from rich.table import Table

        stride = max(1, math.ceil((n - 1) / (TABLE_ROWS - 1))) if n > 1 else 1
        rows = list(range(0, n, stride))
        if rows[-1] != n - 1:
            rows.append(n - 1)
        caption = f"{len(rows)} of {n} rows; --format csv or json for all" if len(rows) < n else None
        table = Table(title=title, caption=caption)
        for c in names:
            table.add_column(c, justify="right")
        for i in rows:
            table.add_row(*(f"{columns[c][i]:.6g}" for c in names))
        app.out.print(table)


@click.command("response")
@click.argument("plant", metavar="PLANT")
@click.option("--controller", "controller", metavar="C",
              help="Close a unity-feedback loop with the ideal controller C: pid, fopid, a controller file or a sum of k*s^a.")
@click.option("--input", "kind", type=click.Choice(["step", "ramp", "impulse"]), default="step", show_default=True,
              help="Unit input.")
@click.option("--t-end", "t_end", type=float, default=2.0, show_default=True, metavar="T", help="Last instant (s).")
@click.option("--dt", type=float, default=1e-3, show_default=True, metavar="DT", help="Time step of the output (s).")
@click.option("--format", "fmt", type=click.Choice(FORMATS), default="table", show_default=True)
@click.option("--plot", type=click.Path(dir_okay=False, path_type=Path), metavar="FILE", help="Also draw it (PNG).")
@click.pass_obj
def response_cmd(app: AppContext, plant: str, controller, kind: str, t_end: float, dt: float, fmt: str, plot):
    """Response of a model PLANT (file, G/H/H_fo or expression) to a unit input,
    or of its unity-feedback loop with --controller. Exact (Laplace inversion)."""
    import numpy as np

    from pservo.fractional.stability import is_stable
    from pservo.fractional.timeresp import response
    from pservo.store.modelfile import resolve_model

    _check_plot(plot)
    _positive("--t-end", t_end)
    _positive("--dt", dt)
    if dt > t_end:
        raise BadInput(f"--dt {dt:g} s is longer than --t-end {t_end:g} s")
    n = int(math.floor(t_end / dt * (1 + 1e-12))) + 1
    if n > 10_000_000:
        raise BadInput(f"{n} samples is too many (at most 10 000 000): raise --dt or lower --t-end")
    tf = resolve_model(plant).tf
    system = tf
    if controller is not None:
        system = (tf * _controller_tf(controller)).feedback()
    if controller is not None:
        try:
            if not is_stable(system):
                app.err.print("[yellow]note:[/] the closed loop is not stable")
        except PservoError:
            pass  # the verdict is a courtesy; the response below is what was asked
    t = dt * np.arange(n)
    y = response(system, t, kind)
    meta = {"system": str(system), "input": kind, "dt": dt, "t_end": float(t[-1])}
    _emit(app, fmt, {"t": t, "y": y}, meta, f"{kind} response of {system}")
    if plot is not None:
        from pservo.analysis.modelplots import response_figure

        response_figure(t, y, plot, title=f"{kind} response of {system}", input_kind=kind)
        app.err.print(f"plot: {plain(plot)}")


@click.command("bode")
@click.argument("system_spec", metavar="SYSTEM")
@click.option("--w-min", "w_min", type=float, default=0.1, show_default=True, help="Lowest angular frequency (rad/s).")
@click.option("--w-max", "w_max", type=float, default=1000.0, show_default=True, help="Highest angular frequency (rad/s).")
@click.option("--points", type=click.IntRange(min=2, max=1_000_000), default=200, show_default=True,
              help="Log-spaced frequencies.")
@click.option("--ts", type=float, metavar="TS",
              help="Sample time (s) of a controller's real-time implementation, shown side by side.")
@click.option("--format", "fmt", type=click.Choice(FORMATS), default="table", show_default=True)
@click.option("--plot", type=click.Path(dir_okay=False, path_type=Path), metavar="FILE", help="Also draw it (PNG).")
@click.pass_obj
def bode_cmd(app: AppContext, system_spec: str, w_min: float, w_max: float, points: int, ts, fmt: str, plot):
    """Exact frequency response of a model or a controller (pid, fopid, file or
    expression); with --ts also that of the controller's discrete implementation."""
    import numpy as np

    from pservo.store.modelfile import resolve_model

    refuse_directory(system_spec, "a model or controller file or expression")
    _check_plot(plot)
    _positive("--w-min", w_min)
    _positive("--w-max", w_max)
    if w_min >= w_max:
        raise BadInput(f"--w-min {w_min:g} must be below --w-max {w_max:g}")
    w = np.logspace(math.log10(w_min), math.log10(w_max), points)
    impl = None
    if ts is not None:
        from pservo.controllers import load_controller

        _positive("--ts", ts)
        from pservo.store.modelfile import SHIPPED_MODELS

        spec = system_spec.strip()
        if spec in SHIPPED_MODELS or (Path(spec).is_file() and not _is_controller_spec(spec)):
            raise BadInput(f"--ts applies to controllers (pid, fopid, a controller file or a sum of k*s^a); {spec} is a model")
        ctrl = load_controller(system_spec, ts=ts)
        tf = ctrl.ideal_tf()
        h_impl = ctrl.discrete_freqresp(w)
        impl = (20 * np.log10(np.abs(h_impl)), np.degrees(np.unwrap(np.angle(h_impl))))
        if w_max > math.pi / ts:
            app.err.print(f"[yellow]note:[/] --w-max is above the Nyquist frequency pi/ts = {math.pi / ts:.6g} rad/s")
        if ctrl.loop_match is not None:
            m = ctrl.loop_match
            app.err.print(
                f"implementation matched to the loop with {plain(m.plant)}: gain trim {m.gain_db:+.3f} dB, "
                f"step gap to the ideal loop {m.gap_max_before:.4f} -> {m.gap_max_after:.4f}"
            )
    elif _is_controller_spec(system_spec):
        tf = _controller_tf(system_spec)
    else:
        tf = resolve_model(system_spec).tf
    mag, phase = tf.bode(w)
    columns = {"w": w, "mag_db": mag, "phase_deg": phase}
    if impl is not None:
        columns.update({"mag_db_impl": impl[0], "phase_deg_impl": impl[1]})
    meta = {"system": str(tf)}
    if ts is not None:
        meta["ts"] = ts
    _emit(app, fmt, columns, meta, f"frequency response of {tf}")
    if plot is not None:
        from pservo.analysis.modelplots import bode_figure

        bode_figure(w, mag, phase, plot, title=str(tf), impl=impl, impl_label=f"discrete, ts = {ts:g} s" if ts else "")
        app.err.print(f"plot: {plain(plot)}")


COMMANDS: list = [response_cmd, bode_cmd]

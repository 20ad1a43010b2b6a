"""Model tools (no device): ``pservo response`` and ``pservo bode`` (docs/CONTRACTS.md).

``response PLANT [--controller C]``: the step, ramp or impulse response of a
model, or of the unity-feedback loop P C / (1 + P C) with the ideal continuous
controller C (exact: :mod:`pservo.fractional.timeresp`); csv columns ``t,y``.

``bode SYSTEM``: the exact frequency response of a model or a controller; with
``--ts`` (controllers) also that of the real-time discrete implementation;
csv columns ``w,mag_db,phase_deg`` then ``mag_db_impl,phase_deg_impl``.

``margins PLANT --controller C``: gain and phase margins with their crossover
frequencies, Ms and where it peaks, the closed-loop bandwidth and the Nyquist
verdict of the loop L = P C (exact for fractional orders and dead time:
:mod:`pservo.fractional.margins`).

``nyquist PLANT --controller C``: L(jw) as csv (``w,re,im``) or a plot with the
unit circle and the Ms circle.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING

import click

from pservo.cli.context import AppContext, plain, refuse_directory
from pservo.errors import BadInput, PservoError
from pservo.store.schema import is_file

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
    if text.endswith(".toml") or is_file(text):
        return "type" in read_toml(Path(text), "model or controller")
    return False


def _finite(values, what: str, hint: str = "") -> None:
    """BadInput if a computed response is not finite (coefficients or orders so
    extreme that float64 overflows): printing nan or inf is no result."""
    import numpy as np

    bad = ~np.isfinite(np.asarray(values, dtype=float))
    if bad.any():
        raise BadInput(f"{what} is not finite at {int(bad.sum())} of {bad.size} points: it overflows float64{hint}")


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
    if t_end / dt > 10_000_000:  # before counting: t_end / dt may be 1e300
        raise BadInput(f"{t_end / dt + 1:.6g} samples is too many (at most 10 000 000): raise --dt or lower --t-end")
    n = int(math.floor(t_end / dt * (1 + 1e-12))) + 1
    tf = resolve_model(plant).tf
    system = tf
    if controller is not None and tf.has_delay:
        raise BadInput(
            f"the loop around {tf} has a dead time: its closed loop is not a transfer function in s, so it has no "
            "exact inversion here ('pservo margins' gives its stability; sampled loops simulate it)"
        )
    if controller is not None:
        system = (tf * _controller_tf(controller)).feedback()
    if controller is not None:
        try:
            if not is_stable(system):
                app.err.print("[yellow]note:[/] the closed loop is not stable")
        except PservoError:
            pass  # the verdict is a courtesy; the response below is what was asked
    t = dt * np.arange(n)
    with np.errstate(all="ignore"):  # an overflow is reported below, as bad input
        y = response(system, t, kind)
    _finite(y[1:], f"the {kind} response of {system} after t = 0")  # at 0+ it may be singular (inf, shown as such)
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
        if spec in SHIPPED_MODELS or (is_file(spec) and not _is_controller_spec(spec)):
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
    if not tf.num:
        raise BadInput(f"the system {system_spec.strip()!r} is 0: its gain in dB is -inf at every frequency")
    with np.errstate(all="ignore"):  # an overflow is reported below, as bad input
        mag, phase = tf.bode(w)
    _finite(mag, f"the frequency response of {tf}")
    _finite(phase, f"the frequency response of {tf}")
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


def _loop_tf(plant: str, controller):
    from pservo.store.modelfile import resolve_model

    refuse_directory(plant, "a model file or expression")
    tf = resolve_model(plant).tf
    loop = tf if controller is None else tf * _controller_tf(controller)
    if loop.relative_degree < 0:
        raise BadInput(f"the loop {loop} is improper (relative degree {loop.relative_degree:g}): no margins")
    return loop


_MARGIN_ROWS = [
    ("gain_margin", "gain margin", ""),
    ("gain_margin_db", "gain margin", "dB"),
    ("phase_crossover", "phase crossover", "rad/s"),
    ("phase_margin_deg", "phase margin", "deg"),
    ("gain_crossover", "gain crossover", "rad/s"),
    ("ms", "Ms (max |S|)", ""),
    ("ms_frequency", "Ms at", "rad/s"),
    ("bandwidth", "closed-loop bandwidth (-3 dB)", "rad/s"),
    ("delay", "dead time", "s"),
    ("open_loop_rhp_poles", "open-loop poles in Re s > 0", ""),
    ("closed_loop_rhp_poles", "closed-loop poles in Re s > 0", ""),
    ("closed_loop_stable", "closed loop stable", ""),
]


@click.command("margins")
@click.argument("plant", metavar="PLANT")
@click.option("--controller", "controller", metavar="C",
              help="The controller C of the loop L = P C: pid, fopid, a controller file or a sum of k*s^a (none: L = PLANT).")
@click.option("--format", "fmt", type=click.Choice(FORMATS), default="table", show_default=True)
@click.pass_obj
def margins_cmd(app: AppContext, plant: str, controller, fmt: str):
    """Gain and phase margins, Ms, bandwidth and Nyquist stability of the loop
    PLANT x C under unity negative feedback; exact for fractional orders and
    dead time exp(-T*s)."""
    from pservo.fractional.margins import margins

    loop = _loop_tf(plant, controller)
    m = margins(loop).as_dict()
    if fmt == "json":
        out = {"loop": str(loop)}
        out.update({k: (v if isinstance(v, (bool, int)) else _json_number(float(v))) for k, v in m.items()})
        click.echo(json.dumps(out))
    elif fmt == "csv":
        names = [k for k, _, _ in _MARGIN_ROWS]
        click.echo(",".join(names))
        click.echo(",".join(str(m[k]).lower() if isinstance(m[k], bool) else (str(m[k]) if isinstance(m[k], int) else _number(float(m[k]))) for k in names))
    else:
        from rich.table import Table

        table = Table(title=f"margins of L = {loop}")
        table.add_column("quantity")
        table.add_column("value", justify="right")
        table.add_column("unit")
        for key, label, unit in _MARGIN_ROWS:
            v = m[key]
            text = ("yes" if v else "NO") if isinstance(v, bool) else (str(v) if isinstance(v, int) else f"{float(v):.6g}")
            table.add_row(label, text, unit)
        app.out.print(table)
    if not m["closed_loop_stable"]:
        app.err.print(f"[yellow]note:[/] the closed loop is not stable ({m['closed_loop_rhp_poles']} poles in Re s > 0)")


@click.command("nyquist")
@click.argument("plant", metavar="PLANT")
@click.option("--controller", "controller", metavar="C",
              help="The controller C of the loop L = P C: pid, fopid, a controller file or a sum of k*s^a (none: L = PLANT).")
@click.option("--points", type=click.IntRange(min=10, max=1_000_000), default=2000, show_default=True,
              help="Log-spaced frequencies.")
@click.option("--format", "fmt", type=click.Choice(FORMATS), default="table", show_default=True)
@click.option("--plot", type=click.Path(dir_okay=False, path_type=Path), metavar="FILE",
              help="Also draw it (PNG) with the unit circle and the Ms circle.")
@click.pass_obj
def nyquist_cmd(app: AppContext, plant: str, controller, points: int, fmt: str, plot):
    """Nyquist curve L(jw) of the loop PLANT x C (exact, dead time included):
    csv columns w,re,im; --plot draws the unit circle and the Ms circle."""
    from pservo.fractional.margins import margins, nyquist_curve

    _check_plot(plot)
    loop = _loop_tf(plant, controller)
    w, h = nyquist_curve(loop, points)
    m = margins(loop)
    meta = {"loop": str(loop), "ms": _json_number(float(m.ms)), "closed_loop_stable": m.stable}
    _emit(app, fmt, {"w": w, "re": h.real, "im": h.imag}, meta, f"Nyquist curve of L = {loop}")
    if plot is not None:
        from pservo.analysis.nyquistplot import nyquist_figure

        nyquist_figure(h, plot, float(m.ms), title=f"L = {loop}")
        app.err.print(f"plot: {plain(plot)}")


COMMANDS: list = [response_cmd, bode_cmd, margins_cmd, nyquist_cmd]

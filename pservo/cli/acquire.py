"""Acquisition commands: ``warmup``, ``identify step|dft``, ``track``.

Each parses its options, calls one run function of :mod:`pservo.runner`,
shows progress on stderr while the run goes (phase, run time left, current
error), then a summary table on stderr and the run file's path on stdout
(so that ``run=$(pservo track --ref sine)`` captures just the path).
Exit status: 0 complete; 1 failed (the file says why); 130 aborted
(Ctrl-C or SIGTERM); 2 bad input, nothing moved and no file left.
"""

from __future__ import annotations

import math
import shlex
import time
from typing import TYPE_CHECKING

import click

from pservo.cli.context import AppContext, plain, refuse_directory
from pservo.errors import RunFailed

if TYPE_CHECKING:
    from pservo.runner import RunResult

# The runner, the protocols and rich's progress and tables are imported by the
# commands that run (start-up, issue 12): ``pservo --help`` loads none of them.
# The protocols' choices, as constants here (tests/test_startup.py checks that
# they are pservo.protocols.TRACK_REFS and pservo.protocols.files.TS_RANGE):
TRACK_REFS = ("sine", "step", "ramp", "multistep")
TS_RANGE = (1e-5, 0.1)

#: exit status of an aborted run (128 + SIGINT, the shell's convention for Ctrl-C)
EXIT_ABORTED = 130

_ts_option = click.option(
    "--ts", type=click.FloatRange(*TS_RANGE), metavar="SECONDS", help="Sample time (s); default the protocol's (1 ms)."
)
_protocol_option = click.option(
    "--protocol", metavar="NAME|FILE", help="A shipped protocol name or a protocol file (TOML); default the command's."
)


class _ProgressView:
    """Progress from the runner's callback, on stderr. A run on a virtual clock
    gets a rich bar refreshed at most 5 times a second from the loop's thread (no
    refresh thread); a paced run, where rendering a bar (about a millisecond)
    would make ticks late, gets one short plain line a second."""

    def __init__(self, app: AppContext, title: str):
        from rich.progress import BarColumn, Progress, TextColumn

        self._bar = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            TextColumn("{task.fields[phase]:>9}  t {task.fields[t]:6.1f}/{task.total:.1f} s  "
                       "left {task.fields[left]:5.1f} s  e {task.fields[err]:+8.3f} mm"),
            console=app.err,
            auto_refresh=False,
            transient=True,
        )
        self._title = title
        self._task = None
        self._last = 0.0
        self._quiet = app.verbosity < 0
        self._stream = app.err.file

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self._task is not None:
            self._bar.stop()

    def __call__(self, p) -> None:
        if self._quiet:
            return
        if p.paced:
            now = time.monotonic()
            if now - self._last >= 1.0:
                self._last = now
                self._stream.write(f"{self._title}: {p.phase} t {p.t_s:.1f}/{p.duration_s:.1f} s, "
                                   f"e {p.error_m * 1e3:+.3f} mm\n")
            return
        if self._task is None:  # started on the first report: bad input prints nothing but its one line
            self._bar.start()
            self._task = self._bar.add_task(self._title, total=p.duration_s, phase="", t=0.0, left=p.duration_s, err=0.0)
        now = time.monotonic()
        if now - self._last < 0.2 and p.k < p.n:
            return
        self._last = now
        err = p.error_m * 1e3 if math.isfinite(p.error_m) else float("nan")
        self._bar.update(self._task, completed=p.t_s, phase=p.phase, t=p.t_s, left=p.duration_s - p.t_s, err=err)
        self._bar.refresh()


def _fmt(value, scale=1.0, digits=4) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return f"{value * scale:.{digits}g}"


def _report(app: AppContext, result: RunResult, extra_rows=()) -> None:
    from rich.table import Table

    m = result.metrics
    table = Table(title=f"{result.kind}: {result.status}", show_header=True, header_style="bold")
    table.add_column("quantity")
    table.add_column("value", justify="right")
    table.add_column("unit")
    rows = [
        ("ISE (test window)", _fmt(m.get("ise")), "m^2 s"),
        ("IAE", _fmt(m.get("iae")), "m s"),
        ("ITAE", _fmt(m.get("itae")), "m s^2"),
        ("max |error|", _fmt(m.get("max_abs_error"), 1e3), "mm"),
        ("run time", _fmt(result.summary.get("duration_s")), "s"),
        ("samples", str(result.summary.get("samples", "-")), ""),
        ("valve saturated", _fmt(result.summary.get("saturated_fraction"), 100, 3), "%"),
    ]
    if result.summary.get("paced"):
        rows += [
            ("lateness median", _fmt(m.get("lateness_p50"), 1e6), "us"),
            ("lateness p99", _fmt(m.get("lateness_p99"), 1e6), "us"),
            ("lateness max", _fmt(m.get("lateness_max"), 1e6), "us"),
            ("overruns", str(m.get("overruns", "-")), ""),
        ]
    for row in (*rows, *extra_rows):
        table.add_row(*row)
    if result.reason:
        table.caption = plain(result.reason)
    app.err.print(table)


def _finish(app: AppContext, result: RunResult, extra_rows=()) -> None:
    _report(app, result, extra_rows)
    app.out.print(str(result.path))
    if result.status == "failed":
        raise RunFailed(f"run failed: {result.reason} ({result.path})")
    if result.status == "aborted":
        click.echo(f"pservo: run aborted: {result.reason}", err=True)
        click.get_current_context().exit(EXIT_ABORTED)


def _common(app: AppContext) -> dict:
    return dict(
        device=app.device,
        rig_path=app.rig,
        runs_dir=app.runs,
        seed=app.seed,
        realtime=app.realtime,
        command_line=_command_line(),
    )


def _command_line() -> str:
    """The command as parsed (global options, command path, its options), for the run file."""
    ctx = click.get_current_context()
    root = ctx.find_root()

    def options(params: dict) -> list[str]:
        out = []
        for name, value in params.items():
            flag = "--" + name.replace("_", "-")
            if value is None or value is False or (name == "verbose" and not value):
                continue
            out += [flag] if value is True else [flag, str(value)]
        return out

    return shlex.join(["pservo", *options(root.params), *ctx.command_path.split()[1:], *options(ctx.params)])


@click.command("warmup")
@click.option("--moves", type=click.IntRange(1, 10000), help="Number of random moves (default the protocol's, 40).")
@_ts_option
@_protocol_option
@click.pass_obj
def warmup_cmd(app: AppContext, moves, ts, protocol):
    """Warm the rig up: dozens of random moves under a P loop (friction settles)."""
    from pservo.runner import run_warmup

    with _ProgressView(app, "warmup") as view:
        result = run_warmup(moves=moves, ts=ts, protocol=protocol, progress=view, **_common(app))
    errors = result.summary.get("final_errors_m", [])
    rows = []
    if errors:
        k = max(1, min(5, len(errors) // 2))
        first = sum(abs(e) for e in errors[:k]) / k
        last = sum(abs(e) for e in errors[-k:]) / k
        rows = [
            ("moves", str(len(errors)), ""),
            (f"mean |final error|, first {k} moves", _fmt(first, 1e3), "mm"),
            (f"mean |final error|, last {k} moves", _fmt(last, 1e3), "mm"),
            ("final error per move", " ".join(f"{e * 1e3:+.2f}" for e in errors), "mm"),
        ]
    _finish(app, result, rows)


@click.group("identify")
def identify_group():
    """Identification runs under a P loop: point-to-point steps or a square wave for the DFT."""


@identify_group.command("step")
@_ts_option
@_protocol_option
@click.pass_obj
def identify_step_cmd(app: AppContext, ts, protocol):
    """Point-to-point steps under the P loop of 4 V/m, recorded for the step fit."""
    from pservo.runner import run_identify

    with _ProgressView(app, "identify step") as view:
        result = run_identify("step", ts=ts, protocol=protocol, progress=view, **_common(app))
    _finish(app, result, [("steps", str(len(result.summary.get("steps", []))), "")])


@identify_group.command("dft")
@_ts_option
@_protocol_option
@click.option("--amplitude", type=click.FloatRange(min=0, min_open=True), help="Square-wave amplitude (m).")
@click.option("--period", type=click.FloatRange(min=0, min_open=True), help="Square-wave period (s): an even number of samples.")
@click.option("--m", "m", type=click.IntRange(1, 1000), help="2M whole periods are recorded.")
@click.pass_obj
def identify_dft_cmd(app: AppContext, ts, protocol, amplitude, period, m):
    """A square-wave set signal under the P loop, 2M whole periods in steady state for the DFT."""
    from pservo.runner import run_identify

    with _ProgressView(app, "identify dft") as view:
        result = run_identify("dft", ts=ts, protocol=protocol, amplitude=amplitude, period=period, m=m,
                              progress=view, **_common(app))
    d = result.summary.get("dft", {})
    rows = [
        ("period", _fmt(d.get("period_s")), "s"),
        ("periods recorded (2M)", str(d.get("record_periods", "-")), ""),
        ("record window", "{:.3f}..{:.3f}".format(*d["record_window_s"]) if "record_window_s" in d else "-", "s"),
    ]
    _finish(app, result, rows)


@click.command("track")
@click.option("--ref", type=click.Choice(TRACK_REFS), required=True, help="The reference signal.")
@click.option("--controller", metavar="pid|fopid|FILE|EXPR", help="Controller (default the protocol's: fopid).")
@click.option("--amplitude", type=float, help="Amplitude (m).")
@click.option("--offset", type=float, help="Centre position (m).")
@click.option("--frequency", type=click.FloatRange(min=0, min_open=True), help="Frequency (Hz, sine).")
@click.option("--duration", type=click.FloatRange(min=0, min_open=True, max=3600), help="Test duration (s).")
@_ts_option
@_protocol_option
@click.pass_obj
def track_cmd(app: AppContext, ref, controller, amplitude, offset, frequency, duration, ts, protocol):
    """A tracking test (sine, step, ramp, multistep) with the paper's durations by default."""
    refuse_directory(controller, "a controller file or expression")
    from pservo.runner import run_track

    with _ProgressView(app, f"track {ref}") as view:
        result = run_track(ref, controller, amplitude=amplitude, offset=offset, frequency=frequency, duration=duration,
                           ts=ts, protocol=protocol, progress=view, **_common(app))
    _finish(app, result)


COMMANDS: list = [warmup_cmd, identify_group, track_cmd]

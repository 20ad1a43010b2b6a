"""``pservo sweep``: a sweep file run on Dask into one results dataset.

Dask is imported inside the command only (``pservo --help`` does not pay for
it). Progress (rows done, rate, failures) on stderr; the results file's path
on stdout. Exit status: 0 done (failed cases are data), 2 bad input (nothing
written), 130 interrupted (the finished rows are in the file: ``--resume``).
"""

from __future__ import annotations

import signal
from pathlib import Path

import click

from pservo.cli.context import AppContext, plain

EXIT_INTERRUPTED = 130


class _SweepView:
    def __init__(self, app: AppContext):
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, \
            TimeRemainingColumn

        self._quiet = app.verbosity < 0
        self._bar = Progress(TextColumn("sweep"), BarColumn(), MofNCompleteColumn(),
                             TextColumn("{task.fields[rate]:7.2f} sims/s  {task.fields[failed]} failed  "
                                        "{task.fields[workers]} workers"),
                             TimeElapsedColumn(), TimeRemainingColumn(), console=app.err, auto_refresh=False)
        self._task = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self._task is not None:
            self._bar.stop()

    def __call__(self, p) -> None:
        if self._quiet:
            return
        if self._task is None:
            self._bar.start()
            self._task = self._bar.add_task("sweep", total=p.total, rate=0.0, failed=0, workers=p.workers)
        self._bar.update(self._task, completed=p.done, rate=p.rate, failed=p.failed, workers=p.workers)
        self._bar.refresh()


@click.command("sweep")
@click.argument("spec_file", metavar="SPEC.toml", type=click.Path(dir_okay=False, path_type=Path))
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="Results file to write (HDF5).")
@click.option("--scheduler", metavar="tcp://HOST:PORT", help="An existing Dask scheduler (default: a local cluster).")
@click.option("--workers", type=click.IntRange(min=1), help="Worker processes of the local cluster (default: one per core).")
@click.option("--resume", is_flag=True, help="Finish an interrupted sweep in OUTPUT (same sweep file).")
@click.option("--chunk-seconds", type=click.FloatRange(0.01, 600), default=1.0, show_default=True,
              help="Work per Dask task (s), from the measured cost per simulation.")
@click.pass_obj
def sweep_cmd(app: AppContext, spec_file, output, scheduler, workers, resume, chunk_seconds):
    """Run a sweep file (device, controllers, references, varied parameters) on Dask; one results file.

    \b
    Every case is one closed-loop simulation per controller and reference, the
    same as `pservo --seed SEED track` on the case's rig and gains; failed and
    diverged cases are rows with their reason. See docs/sweep.md.
    """
    from pservo.sweep import load_spec
    from pservo.sweep.engine import run_sweep

    if scheduler is not None and workers is not None:
        from pservo.errors import BadInput

        raise BadInput("--workers applies to the local cluster; an existing scheduler (--scheduler) has its own")
    spec = load_spec(spec_file)
    previous = signal.getsignal(signal.SIGTERM)
    signal.signal(signal.SIGTERM, _sigterm)
    try:
        with _SweepView(app) as view:
            summary = run_sweep(spec, output, scheduler=scheduler, workers=workers, resume=resume,
                                chunk_seconds=chunk_seconds, progress=view)
    except KeyboardInterrupt:
        click.echo(f"pservo: sweep interrupted: the finished rows are in {output} (--resume finishes it)", err=True)
        click.get_current_context().exit(EXIT_INTERRUPTED)
    finally:
        signal.signal(signal.SIGTERM, previous)
    app.err.print(f"{summary.ran} simulations in {summary.seconds:.1f} s on {summary.workers} worker(s) "
                  f"({summary.cost_per_row * 1e3:.0f} ms each in a worker); {summary.failed} failed or in error; "
                  f"{summary.rows} rows in {plain(summary.path)}")
    app.out.print(str(summary.path))


def report_sweeps(app: AppContext, paths, fmt: str, figures) -> bool:
    """``pservo report`` on sweep results files: False if none of ``paths`` is one."""
    from pservo.errors import BadInput
    from pservo.sweep.results import SweepResults, is_sweep_file

    sweeps = [p for p in paths if is_sweep_file(p)]
    if not sweeps:
        return False
    if len(sweeps) != len(paths):
        raise BadInput("report sweep results and run files separately (both were given)")
    from rich.table import Table
    from rich.text import Text

    from pservo.analysis import sweepreport

    results = [SweepResults(p) for p in sweeps]
    for res in results:
        if res.interrupted:
            click.echo(f"pservo: warning: {res.path} is an interrupted sweep: reported as far as it got", err=True)
    if fmt == "json":
        click.echo(sweepreport.to_json(results))
    elif fmt == "csv":
        click.echo(sweepreport.to_csv(results), nl=False)
    else:
        for res in results:
            for t in sweepreport.tables(res):
                table = Table(title=Text(t.title), header_style="bold")
                for i, col in enumerate(t.columns):
                    table.add_column(Text(str(col)), justify="left" if i in (0, len(t.columns) - 1) else "right",
                                     overflow="fold")
                for row in t.rows:
                    table.add_row(*(Text(str(cell)) for cell in row))
                app.out.print(table)
    if figures is not None:
        written = [p for res in results for p in sweepreport.figures(res, figures)]
        app.err.print(f"{len(written)} figure(s) in {plain(figures)}")
    return True


def _sigterm(signum, frame):
    raise KeyboardInterrupt


COMMANDS: list = [sweep_cmd]

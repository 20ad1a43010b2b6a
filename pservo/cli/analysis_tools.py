"""Analysis commands: ``fit``, ``tune``, ``report``, ``export``, ``demo``.

Each parses its options, calls one function of :mod:`pservo.analysis` (or
:mod:`pservo.runner.demo`) and prints: results on stdout, progress and notes
on stderr. Registered by pservo.cli.app.
"""

from __future__ import annotations

import math
from pathlib import Path

import click

# rich's tables are imported by the commands that print them (start-up, issue 12)

from pservo.cli.context import AppContext, plain
from pservo.errors import BadInput


def _g(x, digits=4) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.{digits}g}"


@click.command("fit")
@click.argument("run", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--model", "method", type=click.Choice(["tf3", "int", "fo"]), required=True,
              help="tf3: G(s) from a step run; int, fo: H(s), H_FO(s) from a DFT run.")
@click.option("--delay", is_flag=True, help="int, fo: also fit a dead time T, H(s) exp(-T s).")
@click.option("--min-snr", type=click.FloatRange(1.0, None), default=10.0, show_default=True,
              help="int, fo: fit the harmonics up to the first whose Y/U has a relative sigma above 1/MIN_SNR.")
@click.option("--weighting", type=click.Choice(["noise", "paper"]), default="noise", show_default=True,
              help="int, fo: minimise the noise-weighted chi2, or the paper's unweighted J.")
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path),
              help="Model file to write (default: <run>-<model>.toml beside the run).")
@click.option("--plot", type=click.Path(dir_okay=False, path_type=Path),
              help="int, fo: Bode figure (PNG) of the harmonics with their +-2 sigma, the band and the model.")
@click.pass_obj
def fit_cmd(app: AppContext, run, method, delay, min_snr, weighting, output, plot):
    """Fit a model to an identification run; write a model file, print the parameters
    with their sigmas, fit %, J and how far the model is from the record."""
    from pservo.analysis.fit import delay_asked, fit_run_file

    from rich.table import Table

    if method == "tf3" and (delay or plot):
        raise BadInput(f"{'--delay' if delay else '--plot'} applies to the frequency models int and fo, not tf3")
    if plot is not None and plot.suffix.lower() != ".png":
        raise BadInput(f"plot file must end in .png, not {plot.name!r}")
    result, path = fit_run_file(run, method, output, delay=delay, min_snr=min_snr, weighting=weighting)
    q = result.quality
    table = Table(title=f"{method} fit of {run.name}: {result.expression}", header_style="bold")
    table.add_column("parameter")
    table.add_column("value", justify="right")
    table.add_column("+- 1 sigma", justify="right")
    for name, value in result.parameters.items():
        if name in result.on_bound:
            table.add_row(name, _g(value, 5), "on its bound")
        else:
            table.add_row(name, _g(value, 5), _g(result.uncertainties.get(name), 2))
    table.add_row("J", _g(result.J, 4), "")
    table.add_row("fit %", f"{result.fit_percent:.2f}", "")
    if "max_gain_error_db" in q:
        table.add_row("largest gain error (dB)", f"{q['max_gain_error_db']:.3g}", "")
        table.add_row("largest phase error (deg)", f"{q['max_phase_error_deg']:.3g}", "")
        table.add_row("chi2 / dof (1: residuals at the noise)", f"{q['chi2_per_dof']:.3g}", "")
    wt = q.get("whiteness")
    if wt:
        verdict = "white" if wt["p"] >= 0.05 else "NOT white"
        table.add_row("whiteness p (Ljung-Box)", f"{wt['p']:.2g} ({verdict})", "")
    if method == "tf3":
        table.caption = (f"{result.n_points} samples; whiteness: {wt['test']}, {wt['lags']} lags; "
                         f"model file {path}")
    else:
        lo, hi = q["band_rad_s"]
        k0, k1 = q["band_harmonics"]
        table.caption = (f"fitted band {lo:.4g}..{hi:.4g} rad/s: {result.n_points} of {q['harmonics_measured']} "
                         f"harmonics (k = {k0}..{k1}, Y/U above the noise by {q['min_snr']:g}); errors over the band; "
                         f"sigmas x {q['sigma_scale']:.3g} for chi2/dof; whiteness: {wt['test']}, {wt['lags']} lags; "
                         f"model file {path}")
    app.out.print(table)
    if plot is not None:
        from pservo.analysis.modelplots import dft_bode_figure

        dft_bode_figure({method: result}, plot, title=f"{run.name}: valve -> position")
        app.err.print(f"figure {plain(plot)}")
    for name, value in result.on_bound.items():
        app.err.print(f"[yellow]note:[/] {name} = {value:g} is on its bound: it has no sigma, and the fit is the "
                      "best on the bound, not a free optimum")
    if method != "tf3" and not delay:
        asked, with_delay = delay_asked(result, min_snr)
        if asked:
            T, sT = with_delay.parameters["T"], with_delay.uncertainties["T"]
            app.err.print(f"[yellow]note:[/] the phase asks for a dead time: the int model with one finds "
                          f"T = {T * 1e3:.3g} +- {sT * 1e3:.2g} ms (chi2/dof {with_delay.quality['chi2_per_dof']:.3g} "
                          f"instead of {q['chi2_per_dof']:.3g}); fit it with --delay")


@click.command("tune")
@click.argument("model", metavar="MODEL")
@click.option("--controller", type=click.Choice(["pid", "fopid"]), required=True)
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path),
              help="Controller file to write (default ./<controller>-tuned.toml).")
@click.option("--map", "map_file", type=click.Path(dir_okay=False, path_type=Path),
              help="Also draw the ISE over the lambda-mu plane (PNG), the paper's Fig. 6.")
@click.option("--map-points", type=click.IntRange(3, 1001), default=15, show_default=True,
              help="Grid points of the map each way; above 15 the map runs as a sweep on a local Dask cluster "
                   "(results beside the PNG, for pservo report).")
@click.option("--ts", type=click.FloatRange(1e-5, 0.1), help="Sample time (s); default 1 ms.")
@click.option("--u-max", type=click.FloatRange(0.01, 5.0), default=5.0, show_default=True,
              help="Valve saturation (V either side of centre).")
@click.option("--ms-max", type=click.FloatRange(1.05, None), default=2.0, show_default=True,
              help="Bound on the loop's maximum sensitivity (robustness); a large value tunes for the criterion alone.")
@click.option("--criterion", type=click.Choice(["ise", "iae", "itse", "itae"]), default="ise", show_default=True,
              help="Integral of the error to minimise (summed over the references, each relative to the start's).")
@click.option("--starts", type=click.IntRange(1, 100), default=4, show_default=True,
              help="Multi-start: the search from the start and from starts-1 more drawn with --seed (default 0); "
                   "the best is kept and the spread of the optima printed.")
@click.option("--robust", "robust_spec", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="A sweep file whose cases (plant_gain, plant_time_scale) are the population to tune over.")
@click.option("--percentile", type=click.FloatRange(0, 100), default=90.0, show_default=True,
              help="With --robust: the percentile of the criterion over the population that is minimised.")
@click.option("--protocol", metavar="NAME|FILE", help="Track protocol giving the references (default the shipped one).")
@click.pass_obj
def tune_cmd(app: AppContext, model, controller, output, map_file, map_points, ts, u_max, ms_max, criterion, starts,
             robust_spec, percentile, protocol):
    """Tune a PID or PI^lambda D^mu on a model (valve -> position) for minimum ISE (or --criterion),
    on the model or, with --robust, over a population of models."""
    from rich.table import Table

    from pservo.analysis.tune import TRACK_REFS, optimum_spread, tune_model
    from pservo.store.modelfile import resolve_model

    tf = resolve_model(model).tf
    if not tf.num:  # bad input first, before any progress line
        raise BadInput(f"the model {model} is zero: the valve does not move the position, there is nothing to tune")
    population, refs = None, TRACK_REFS
    if robust_spec is not None:
        from pservo.sweep import load_spec
        from pservo.sweep.simulate import population as population_of

        spec = load_spec(robust_spec)
        population, refs = population_of(spec, tf), spec.references
    seed = app.seed if app.seed is not None else 0
    crit = criterion.upper()
    what = f"p{percentile:g} of {crit} over {len(population)} plants" if population else crit
    app.err.print(f"tuning {controller} on {plain(model)} for minimum {what} ({', '.join(refs)}; valve +-{u_max:g} V; "
                  f"{starts} start(s), seed {seed}) ...")
    sweep_map = map_file is not None and map_points > 15
    result, path, map_path = tune_model(model, controller, output, None if sweep_map else map_file, ts=ts,
                                        u_min=-u_max, u_max=u_max, protocol=protocol, ms_max=ms_max,
                                        map_points=map_points, criterion=criterion, starts=starts, seed=seed,
                                        population=population, percentile=percentile, refs_names=refs)
    table = Table(title=f"{controller} tuned: {result.gains.expression()}", header_style="bold")
    table.add_column("reference")
    label = f"p{percentile:g} {crit}" if population else crit
    table.add_column(f"{label} before", justify="right")
    table.add_column(f"{label} after", justify="right")
    for ref in result.ise_after:
        table.add_row(ref, _g(result.ise_before[ref]), _g(result.ise_after[ref]))
    table.add_row(f"cost (sum of {crit} / {crit} at start)", _g(result.cost_before), _g(result.cost_after))
    table.add_row("max sensitivity Ms", _g(result.ms_before, 3), _g(result.ms_after, 3))
    table.caption = (f"start {result.start.expression()}; {result.evaluations} loop simulations in "
                     f"{result.seconds:.1f} s; controller file {path}" + (f"; map {map_path}" if map_path else ""))
    app.out.print(table)
    if population is not None:
        _robust_table(app, result, crit, percentile, ms_max)
    if starts > 1:
        sp = optimum_spread(result)
        spread = Table(title=f"spread of the optimum: {sp['near_best']} of {sp['starts']} starts within 1 % "
                             f"of the best cost", header_style="bold")
        for col in ("gain", "min", "max", "max/min - 1"):
            spread.add_column(col, justify="left" if col == "gain" else "right")
        names = ("kp", "ki", "kd") if controller == "pid" else ("kp", "ki", "kd", "lam", "mu")
        for name in names:
            lo, hi, rel = sp[name]
            spread.add_row(name, _g(lo, 6), _g(hi, 6), f"{rel:.2e}")
        costs = sorted(c for _, c in result.optima)
        spread.caption = "search costs of the starts: " + ", ".join(_g(c, 6) for c in costs)
        app.out.print(spread)
    if sweep_map:
        from pservo.cli.sweep_tools import _SweepView
        from pservo.analysis.figures import ise_map_figure
        from pservo.sweep.maps import map_sweep

        step_ts = ts if ts is not None else 1e-3
        with _SweepView(app) as view:
            lam, mu, values, results = map_sweep(model, result.gains, step_ts, -u_max, u_max, map_points, map_file,
                                                 references=refs, protocol=protocol, progress=view)
        out = ise_map_figure(lam, mu, values, map_file, best=(result.gains.lam, result.gains.mu))
        app.err.print(f"map {plain(out)} ({map_points} x {map_points} sweep, results {plain(results)})")


def _robust_table(app: AppContext, result, crit: str, percentile: float, ms_max: float) -> None:
    from rich.table import Table

    nominal = result.nominal
    t = Table(title=f"nominal and robust gains (robust: minimum p{percentile:g} of {crit} over the population; "
                    f"Ms <= {ms_max:g} on the model)", header_style="bold")
    for col in ("", "nominal", "robust"):
        t.add_column(col, justify="left" if not col else "right")
    for name in ("kp", "ki", "kd", "lam", "mu"):
        t.add_row(name, _g(getattr(nominal.gains, name), 6), _g(getattr(result.gains, name), 6))
    t.add_row("Ms on the model", _g(nominal.ms_after, 3), _g(result.ms_after, 3))
    table = result.robust_table
    for ref in result.ise_after:
        t.add_row(f"{ref}: {crit} on the model", _g(table["nominal"]["model"][ref]), _g(table["robust"]["model"][ref]))
        t.add_row(f"{ref}: p{percentile:g} {crit} over the population", _g(table["nominal"]["population"][ref]),
                  _g(table["robust"]["population"][ref]))
    app.out.print(t)


@click.command("report")
@click.argument("runs", nargs=-1, required=True, type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--format", "fmt", type=click.Choice(["table", "json", "csv"]), default="table", show_default=True)
@click.option("--figures", type=click.Path(file_okay=False, path_type=Path),
              help="Folder for figures: track and warm-up runs, step fit, Bode of the DFT fits (PNG).")
@click.pass_obj
def report_cmd(app: AppContext, runs, fmt, figures):
    """Tables of runs in the paper's Table 1 layout (ISE per reference and controller)."""
    from rich.table import Table
    from rich.text import Text

    from pservo.analysis import report
    from pservo.cli.sweep_tools import report_sweeps

    if report_sweeps(app, runs, fmt, figures):  # sweep results files (pservo sweep)
        return
    rows = report.rows_of(runs)
    if fmt == "json":
        click.echo(report.to_json(rows))
    elif fmt == "csv":
        click.echo(report.to_csv(rows), nl=False)
    else:
        for t in report.tables(rows):
            table = Table(title=Text(t.title), header_style="bold")
            for i, col in enumerate(t.columns):
                table.add_column(Text(str(col)), justify="left" if i == 0 else "right", overflow="fold")
            for row in t.rows:  # run text ("[aborted]", reasons, names) is never rich markup
                table.add_row(*(Text(str(cell)) for cell in row))
            app.out.print(table)
    if figures is not None:
        from pservo.analysis.figures import report_figures

        written = report_figures(runs, figures)
        app.err.print(f"{len(written)} figure(s) in {plain(figures)}")


@click.command("export")
@click.argument("run", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--format", "fmt", type=click.Choice(["csv", "mat"]), required=True)
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path),
              help="File to write (default: the run's name with .csv or .mat).")
@click.pass_obj
def export_cmd(app: AppContext, run, fmt, output):
    """Export a run's signals, events and metadata (csv, or .mat for MATLAB); print each path written.

    \b
    csv: NAME.csv, the header row first, then "# key: value" metadata lines
      (attributes, interrupted, metrics.*, metric_units.*, units.*), then the
      samples; and NAME-events.csv with columns t,code,text (CSV quoting).
      Read with numpy.genfromtxt(path, delimiter=",", names=True, comments="#")
      or pandas.read_csv(path, comment="#"); the events with pandas.read_csv.
    mat: structs signals, events (t; code and text cell arrays), metrics,
      metric_units, attrs (numbers stay numbers; protocol, device... as JSON
      text; interrupted logical), units. MATLAB: s = load("NAME.mat").

    A run whose file still says running (its writer died) is exported as
    recorded, with interrupted: true and a warning on stderr.
    """
    from pservo.analysis.export import export_files

    paths, record = export_files(run, fmt, output)
    if record.interrupted:
        click.echo(f"pservo: warning: {run} is an interrupted run (its writer died): exported as recorded", err=True)
    for path in paths:
        click.echo(str(path))


@click.command("demo")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path),
              help="Folder for everything the demo makes (default ./demo-out, or --runs when given).")
@click.option("--fast", is_flag=True, help="A short configuration (fewer moves, shorter tests) for a quick look.")
@click.pass_context
def demo_cmd(ctx, out_dir, fast):
    """The whole paper on the simulated rig, then the simulation study, in one command."""
    from pservo.runner.demo import run_demo

    app: AppContext = ctx.obj
    if out_dir is None:
        runs_given = ctx.find_root().get_parameter_source("runs") == click.core.ParameterSource.COMMANDLINE
        out_dir = app.runs if runs_given else Path("demo-out")
    app.err.print(f"pservo demo: everything goes to {plain(out_dir)}/")
    with _DemoView(app) as view:
        result = run_demo(out_dir, seed=app.seed, fast=fast, on_stage=view.stage, on_run=view.run,
                          rig_path=app.rig)
    app.out.print(result.summary_markdown)


class _DemoView:
    """Two bars on stderr: the demo's stages, and the run going on."""

    def __init__(self, app: AppContext):
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        self._quiet = app.verbosity < 0
        self._bar = Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.fields[info]}"),
                             TimeElapsedColumn(), console=app.err, auto_refresh=False)
        self._stages = None
        self._run = None
        self._last = 0.0

    def __enter__(self):
        if not self._quiet:
            self._bar.start()
        return self

    def __exit__(self, *exc):
        if not self._quiet:
            self._bar.stop()

    def stage(self, index: int, total: int, text: str) -> None:
        if self._quiet:
            return
        if self._stages is None:
            self._stages = self._bar.add_task("demo", total=total, info="")
            self._run = self._bar.add_task("  run", total=1.0, info="")
        self._bar.update(self._stages, completed=index, info=f"{index + 1}/{total} {text}")
        self._bar.update(self._run, completed=0, total=1.0, info="")
        self._bar.refresh()

    def run(self, p) -> None:
        import time

        if self._quiet or self._run is None:
            return
        now = time.monotonic()
        if now - self._last < 0.2 and p.k < p.n:
            return
        self._last = now
        self._bar.update(self._run, completed=p.t_s, total=max(p.duration_s, 1e-9),
                         info=f"{p.phase} t {p.t_s:5.1f}/{p.duration_s:.1f} s")
        self._bar.refresh()


COMMANDS: list = [fit_cmd, tune_cmd, report_cmd, export_cmd, demo_cmd]

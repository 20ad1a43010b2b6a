"""Controller tools.

``pservo design CONTROLLER [--ts S] -o FILE``: designs the controller's
discrete realisation once and writes the controller file with it as its
``[realisation]`` table (docs/controllers.md); prints the path on stdout and a
one-line summary on stderr. Loading that file later designs nothing.

``pservo export-controller FILE --format c [-o DIR] [--precision double|float]``:
writes the real-time controller as dependency-free C99 (``NAME.h``, ``NAME.c``)
and prints the two paths on stdout, a one-line summary on stderr.
"""

from __future__ import annotations

import math
from pathlib import Path

import click

from pservo.cli.context import AppContext, plain, refuse_directory


@click.command("export-controller")
@click.argument("controller", metavar="FILE")
@click.option("--format", "fmt", type=click.Choice(["c"]), default="c", show_default=True, help="Output language.")
@click.option(
    "-o", "--output", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=Path("."),
    show_default=True, help="Folder for the header and source.",
)
@click.option("--precision", type=click.Choice(["double", "float"]), default="double", show_default=True,
              help="C floating type of coefficients and states.")
@click.option("--name", default="pservo_ctrl", show_default=True, help="C prefix of the files, types and functions.")
@click.option("--ts", type=float, metavar="SECONDS", help="Sample time override (s).")
@click.pass_obj
def export_controller(app: AppContext, controller: str, fmt: str, out_dir: Path, precision: str, name: str, ts):
    """Export a controller (pid, fopid, a controller file or a sum of k*s^a) as C99."""
    from pservo.controllers import load_controller
    from pservo.controllers.export_c import export_c

    refuse_directory(controller, "a controller file or expression")
    ctrl = load_controller(controller, ts=ts)
    paths = export_c(ctrl, out_dir, name=name, precision=precision)
    desc = ctrl.describe()
    app.err.print(
        f"{plain(ctrl.ideal_tf())} at ts = {ctrl.ts:g} s, {desc['states']} states, {precision}"
        + (f", loop trim {ctrl.loop_match.gain_db:+.3f} dB (matched to {plain(ctrl.loop_match.plant)})"
           if ctrl.loop_match else "")
    )
    for path in paths:
        app.out.print(str(path))


@click.command("design")
@click.argument("controller", metavar="CONTROLLER")
@click.option("--ts", type=click.FloatRange(1e-5, 0.1), metavar="SECONDS",
              help="Sample time (s); default the file's (1 ms). Written into FILE.")
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="Controller file to write (may be CONTROLLER itself: rewritten in place, comments kept).")
@click.pass_obj
def design_cmd(app: AppContext, controller: str, ts, output: Path):
    """Design a controller's discrete realisation once and store it in a controller file.

    CONTROLLER is pid, fopid, pid-study, fopid-study, a controller file or a
    sum of k*s^a. FILE gets the controller's parameters (a file's text as it
    is) and a [realisation] table: the coefficients of every operator, the
    loop trim, the errors against C(jw) on the band, the sample time and the
    hash of what they were designed from. Loading FILE runs these
    coefficients without designing anything.
    """
    from pservo.controllers import design_controller_file

    refuse_directory(controller, "a controller file or expression")
    ctrl, seconds = design_controller_file(controller, output, ts=ts)
    real = ctrl.realisation
    trim = (f", loop trim {20 * math.log10(real.gain_trim):+.3f} dB (matched to {plain(real.loop_match.plant)})"
            if real.loop_match is not None else "")
    app.err.print(
        f"{plain(ctrl.ideal_tf())} at ts = {ctrl.ts:g} s: {real.states} states in {len(real.operators)} operator(s)"
        f"{trim}; {real.max_mag_db:.3f} dB / {real.max_phase_deg:.2f} deg from C(jw) on "
        f"{real.band[0]:g}..{real.band[1]:g} rad/s; designed in {seconds:.1f} s; {real.hash[:19]}"
    )
    app.out.print(str(output))


COMMANDS: list = [design_cmd, export_controller]

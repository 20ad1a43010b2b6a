"""Controller tools: ``pservo export-controller FILE --format c [-o DIR] [--precision double|float]``.

Writes the real-time controller as dependency-free C99 (``NAME.h``, ``NAME.c``)
and prints the two paths on stdout, a one-line summary on stderr.
"""

from __future__ import annotations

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


COMMANDS: list = [export_controller]

"""``pservo``: the command line (docs/CONTRACTS.md). Commands parse, call one library
function and print; they live one module per group and are registered here.
The console entry point is :func:`pservo.cli.main.main`, which imports this
module inside its handler for interrupts."""

from __future__ import annotations

import re
import sys
import traceback
import warnings
from pathlib import Path

import click

from pservo import __version__
from pservo.cli.context import AppContext
from pservo.cli.main import EXIT_INTERRUPTED, print_input_warnings
from pservo.errors import PservoError, PservoNote

#: the largest --seed: run files store it as a 64-bit signed integer
MAX_SEED = 2**63 - 1


class _Group(click.Group):
    """Turns every error, the library's and click's usage errors alike, into one
    line on stderr and its exit status (docs/CONTRACTS.md: 2 for bad usage or input)."""

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        print_input_warnings()
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode, **extra)
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except click.exceptions.NoArgsIsHelpError as exc:
            # ``pservo`` or ``pservo identify`` alone: the help, as asked for, not an error
            click.echo(exc.ctx.get_help())
            sys.exit(0)
        except click.UsageError as exc:
            hint = f" (see '{exc.ctx.command_path} --help')" if exc.ctx is not None else ""
            click.echo(f"pservo: error: {one_line(exc.format_message())}{hint}", err=True)
            sys.exit(exc.exit_code)
        except click.ClickException as exc:
            click.echo(f"pservo: error: {one_line(exc.format_message())}", err=True)
            sys.exit(exc.exit_code)
        except (click.exceptions.Abort, KeyboardInterrupt):  # Ctrl-C or SIGTERM while click parses
            click.echo("pservo: error: interrupted", err=True)
            sys.exit(EXIT_INTERRUPTED)
        sys.exit(rv if isinstance(rv, int) else 0)

    def invoke(self, ctx: click.Context):
        try:
            with warnings.catch_warnings():  # the library's notes (PservoNote) as one line on stderr
                warnings.simplefilter("always", PservoNote)
                warnings.showwarning = _note_printer(ctx, warnings.showwarning)
                return super().invoke(ctx)
        except (click.exceptions.Exit, click.exceptions.Abort, click.ClickException):
            raise
        except PservoError as exc:
            _fail(str(exc), exc.exit_code, ctx)
        except KeyboardInterrupt:
            _fail("interrupted", EXIT_INTERRUPTED, ctx)
        except Exception as exc:  # an internal error: still one line unless -v
            _fail(f"internal error: {type(exc).__name__}: {exc} (run with -v for the traceback)", 1, ctx)


def one_line(message: str) -> str:
    """A message on one line: whitespace runs and newlines (click's lists of
    choices, a library's multi-line text) collapsed to single spaces."""
    text = " ".join(str(message).split())
    # click 8.2: "Missing option '--ref'. Choose from: sine, step, ..." -> "... (choose from sine, step, ...)"
    return re.sub(r"\. Choose from: (.*?)\.?$", r" (choose from \1)", text)


def _note_printer(ctx: click.Context, fallback):
    """A ``warnings.showwarning`` that prints PservoNote as ``pservo: note: ...``
    (with its hint; nothing under -q) and leaves other warnings to ``fallback``."""

    def show(message, category, filename, lineno, file=None, line=None):
        if not issubclass(category, PservoNote):
            return fallback(message, category, filename, lineno, file, line)
        app = ctx.find_object(AppContext)
        if app is not None and app.verbosity < 0:
            return
        hint = getattr(message, "hint", "")
        click.echo(f"pservo: note: {one_line(message)}" + (f" ({one_line(hint)})" if hint else ""), err=True)

    return show


def _fail(message: str, code: int, ctx: click.Context) -> None:
    app = ctx.find_object(AppContext)
    if app is not None and app.verbosity > 0:
        traceback.print_exc(file=sys.stderr)
    click.echo(f"pservo: error: {one_line(message)}", err=True)
    ctx.exit(code)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="pservo")
@click.option(
    "--device",
    default="sim",
    show_default=True,
    metavar="sim|model:SPEC|can",
    help="The rig: the physics simulator, a model (file or expression), or a real rig over CAN.",
)
@click.option("--rig", type=click.Path(dir_okay=False, path_type=Path), help="Rig description (TOML).")
@click.option(
    "--runs",
    type=click.Path(file_okay=False, path_type=Path),
    default=Path("runs"),
    show_default=True,
    help="Folder for run files.",
)
@click.option("--seed", type=click.IntRange(0, MAX_SEED), help="Random seed (recorded in every run).")
@click.option("--realtime", is_flag=True, help="Pace simulated devices to the wall clock.")
@click.option("-v", "--verbose", count=True, help="More output (tracebacks on errors).")
@click.option("-q", "--quiet", is_flag=True, help="Only results on stdout, no progress.")
@click.pass_context
def cli(ctx, device, rig, runs, seed, realtime, verbose, quiet):
    """Experiment runner for pneumatic position servo-drives under fractional-order control."""
    ctx.obj = AppContext(
        device=device, rig=rig, runs=runs, seed=seed, verbosity=-1 if quiet else verbose, realtime=realtime
    )


def _register() -> None:
    from pservo.cli import (acquire, analysis_tools, controller_tools, device_tools, model_tools, sweep_tools,
                            view_tools)

    for module in (acquire, device_tools, model_tools, controller_tools, analysis_tools, sweep_tools, view_tools):
        for command in module.COMMANDS:
            cli.add_command(command)


_register()

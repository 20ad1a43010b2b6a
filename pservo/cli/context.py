"""What the global options of ``pservo`` give every command."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

from pservo.errors import BadInput

# rich is imported when a command first prints (start-up, issue 12: --help and --version never do)


@dataclass
class AppContext:
    device: str = "sim"  #: "sim", "model:SPEC" or "can"
    rig: Path | None = None  #: rig description (TOML); None: the shipped default for the device
    runs: Path = Path("runs")  #: where run files go
    seed: int | None = None  #: random seed; None: drawn and recorded
    verbosity: int = 0  #: -1 quiet, 0 normal, >0 verbose
    realtime: bool = False  #: pace virtual-clock devices to the wall clock

    # Progress and messages go to stderr; results (tables, json, paths) to stdout.
    # Results are data, never markup: "[aborted]" in a table cell or a path with
    # brackets prints as it is. Messages on stderr may use markup ("[yellow]note:[/]"),
    # so the text from users and run files in them goes through :func:`plain`.
    @cached_property
    def err(self):
        from rich.console import Console

        return Console(stderr=True, quiet=self.verbosity < 0, soft_wrap=True)  # a message stays one line

    @cached_property
    def out(self):
        from rich.console import Console

        return Console(highlight=False, soft_wrap=True, markup=False)


def refuse_directory(spec, what: str) -> None:
    """BadInput when a SPEC that may name a file (a controller, a model) names a
    directory: otherwise it would be read as an expression ("unknown name")."""
    from pservo.store.schema import is_dir  # False for text that cannot be a path (an expression over 255 bytes)

    if isinstance(spec, str) and spec.strip() and is_dir(spec.strip()):
        raise BadInput(f"{spec.strip()} is a directory, not {what}")


def plain(value) -> str:
    """``value`` as text that rich prints as it is (markup escaped)."""
    from rich.markup import escape

    return escape(str(value))

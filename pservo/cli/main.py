"""``pservo``'s console entry point (``pservo.cli.main:main``).

This module is kept free of imports that take time: the command line itself
(click, rich and every command module, :mod:`pservo.cli.app`) is imported
inside :func:`main`, so that Ctrl-C or SIGTERM at any moment, the first
half-second of imports included, ends in the one line
``pservo: error: interrupted`` and exit status 130, never a traceback.
"""

from __future__ import annotations

import signal
import sys
import threading

#: exit status of an interrupted command (128 + SIGINT, the shell's convention for Ctrl-C);
#: SIGTERM is one Ctrl-C (design.md "Stopping") and exits the same way
EXIT_INTERRUPTED = 130


def _sigterm_as_ctrl_c(signum, frame) -> None:
    raise KeyboardInterrupt("SIGTERM")


def _interrupted() -> None:
    try:
        sys.stderr.write("pservo: error: interrupted\n")
        sys.stderr.flush()
    finally:
        sys.exit(EXIT_INTERRUPTED)


def print_input_warnings() -> None:
    """Show the library's :class:`~pservo.store.schema.InputWarning` (input accepted with
    defaults) as one line ``pservo: warning: ...`` on stderr; other warnings as Python does."""
    import warnings

    from pservo.store.schema import InputWarning

    if getattr(warnings.showwarning, "_pservo", False):
        return
    original = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        if isinstance(category, type) and issubclass(category, InputWarning):
            stream = sys.stderr if file is None else file
            stream.write(f"pservo: warning: {' '.join(str(message).split())}\n")
        else:
            original(message, category, filename, lineno, file, line)

    show._pservo = True
    warnings.showwarning = show


def main() -> None:
    try:
        # A run routes SIGINT and SIGTERM to its own orderly stop (pservo.runner.stopping)
        # and puts this handler back when it ends.
        if threading.current_thread() is threading.main_thread():  # signals are only the main thread's
            signal.signal(signal.SIGTERM, _sigterm_as_ctrl_c)
        from pservo.cli.app import cli  # imports and registers every command
    except KeyboardInterrupt:
        _interrupted()
    try:
        cli.main(prog_name="pservo")
    except KeyboardInterrupt:  # between click's own handlers, e.g. while the message is printed
        _interrupted()


def __getattr__(name: str):
    # ``from pservo.cli.main import cli`` (tests, scripts) still works, importing it on demand.
    if name == "cli":
        from pservo.cli.app import cli

        return cli
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

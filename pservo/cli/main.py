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
#: SIGTERM is one Ctrl-C (docs/CONTRACTS.md "Stopping") and exits the same way
EXIT_INTERRUPTED = 130


#: set once the exit status is decided. Later signals must not end the process
#: otherwise (a second Ctrl-C after a run): a KeyboardInterrupt raised while the
#: interpreter exits becomes death by SIGINT (returncode -2), and Python's own
#: finalisation puts SIGINT back to its default action, which kills. So from
#: then on SIGINT and SIGTERM are ignored (SIG_IGN, which finalisation keeps).
_exiting = False


def _ignore_signals() -> None:
    global _exiting
    _exiting = True
    if threading.current_thread() is threading.main_thread():
        for signum in (signal.SIGINT, signal.SIGTERM):
            try:
                signal.signal(signum, signal.SIG_IGN)
            except (OSError, ValueError):
                pass


def _on_signal(signum, frame) -> None:
    if not _exiting:
        raise KeyboardInterrupt("SIGTERM" if signum == signal.SIGTERM else "")


def _exit(code) -> None:
    _ignore_signals()
    sys.exit(code)


def _interrupted() -> None:
    _ignore_signals()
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


def _quiet_interrupts(previous):
    """An ``sys.unraisablehook`` that drops interrupts: a Ctrl-C that lands in a weakref
    callback or a destructor cannot propagate (Python prints "Exception ignored in ...
    Traceback"); it is still an interrupt the run already handles, never a traceback
    for the user. Everything else goes to ``previous``."""

    def hook(unraisable) -> None:
        if isinstance(unraisable.exc_type, type) and issubclass(unraisable.exc_type, KeyboardInterrupt):
            return
        previous(unraisable)

    return hook


def main() -> None:
    sys.unraisablehook = _quiet_interrupts(sys.unraisablehook)
    try:
        # A run routes SIGINT and SIGTERM to its own orderly stop (pservo.runner.stopping)
        # and puts this handler back when it ends.
        if threading.current_thread() is threading.main_thread():  # signals are only the main thread's
            signal.signal(signal.SIGTERM, _on_signal)
            signal.signal(signal.SIGINT, _on_signal)
        from pservo.cli.app import cli  # imports and registers every command
    except KeyboardInterrupt:
        _interrupted()
    try:
        cli.main(prog_name="pservo")
    except SystemExit as exc:  # the status is decided: keep it
        _exit(exc.code)
    except KeyboardInterrupt:  # between click's own handlers, e.g. while the message is printed
        _interrupted()


def __getattr__(name: str):
    # ``from pservo.cli.main import cli`` (tests, scripts) still works, importing it on demand.
    if name == "cli":
        from pservo.cli.app import cli

        return cli
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

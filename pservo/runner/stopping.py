"""Stopping rules of a run (docs/CONTRACTS.md "Stopping").

- Ctrl-C (SIGINT) once, or SIGTERM once: :attr:`StopRequest.requested`
  becomes true; the loop notices it at the end of the current sample and
  makes the orderly stop (valve to centre, last sample, metrics, file closed
  as ``aborted``).
- A second signal raises :class:`HurryStop` wherever the program is; the
  runner then skips what is left of the orderly stop but still centres the
  valve and marks the file. Once the file is closed (:attr:`StopRequest.done`)
  further signals are only counted: closing the device centres the valve anyway.

Handlers are installed only in the main thread (Python delivers signals
there) and the previous ones are restored when the run ends.
"""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager


class HurryStop(KeyboardInterrupt):
    """A second interrupt: stop now. A KeyboardInterrupt, so that no ``except
    Exception`` swallows it and the CLI reports it as an interruption."""


class StopRequest:
    """A request to stop at the end of the current sample (from a signal or from code)."""

    def __init__(self) -> None:
        self.requested = False
        self.reason = ""
        self.signals = 0
        #: the run file is closed: later signals have nothing left to cut short
        self.done = False

    def request(self, reason: str) -> None:
        if not self.requested:
            self.requested = True
            self.reason = reason

    def _on_signal(self, signum, frame) -> None:
        self.signals += 1
        name = signal.Signals(signum).name
        if self.signals == 1:
            self.request(f"interrupted by {name}" + (" (Ctrl-C)" if signum == signal.SIGINT else ""))
        elif not self.done:
            raise HurryStop(f"second interrupt ({name})")


@contextmanager
def stop_on_signals(stop: StopRequest, signums=(signal.SIGINT, signal.SIGTERM)):
    """Route SIGINT and SIGTERM to ``stop`` for the duration of the block."""
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return
    previous = {s: signal.signal(s, stop._on_signal) for s in signums}
    try:
        yield stop
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)

"""Errors that reach the user as one line and an exit status (docs/CONTRACTS.md).

The library raises these; only the CLI turns them into messages and exit codes.
"""


class PservoError(Exception):
    """Base class: a problem to show as one line. ``exit_code`` per docs/CONTRACTS.md."""

    exit_code = 1


class BadInput(PservoError, ValueError):
    """Bad usage or bad input (a file, an expression, an option): exit 2."""

    exit_code = 2


class RunFailed(PservoError):
    """A run or an analysis failed; the run file (if any) says why: exit 1."""

    exit_code = 1


class DeviceError(PservoError):
    """A device could not be opened or stopped answering: exit 1."""

    exit_code = 1


class PservoNote(UserWarning):
    """Something the user should know that is not an error (a slow step taken, a
    fallback used). The library warns (``warnings.warn``); the CLI prints
    ``pservo: note: ...`` on stderr and the command goes on."""

    hint: str = ""  #: what the user can do about it (the CLI adds it after the message)

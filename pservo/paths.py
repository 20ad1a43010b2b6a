"""Where the shipped data lives: ``protocols/`` and ``calibrations/``.

From a clone (or an editable install) they are the top-level folders of the
repository; a wheel carries them inside the package as ``pservo/_data/``.
"""

from __future__ import annotations

from pathlib import Path

from pservo.errors import BadInput

_PACKAGE = Path(__file__).resolve().parent


def data_dir(name: str) -> Path:
    """The shipped folder ``name`` (``"protocols"`` or ``"calibrations"``)."""
    for candidate in (_PACKAGE / "_data" / name, _PACKAGE.parent / name):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(f"pservo's shipped folder {name!r} is missing from the installation")


def protocols_dir() -> Path:
    return data_dir("protocols")


def calibrations_dir() -> Path:
    return data_dir("calibrations")


def calibration(relative: str) -> Path:
    """A shipped calibration file, e.g. ``calibration("laski/fopid.toml")``."""
    path = calibrations_dir() / relative
    if not path.is_file():
        raise BadInput(f"no shipped calibration {relative!r} under {calibrations_dir()}")
    return path

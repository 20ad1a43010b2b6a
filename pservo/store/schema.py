"""Reading TOML files and checking their keys and numbers: the one place for it.

Every file type pservo reads (rig, protocol, the sim parameters of a rig,
controller and model files) describes its tables as a mapping key -> field
(:class:`Num`, :class:`Nums`, :class:`Text`) and calls :func:`check_table`.
The messages are one line that names the file and table (``where``), the key,
the value and the range with its unit, e.g.::

    rig file r.toml [limits]: watchdog_s = nan is not a finite number (need 0 < watchdog_s <= 1 s)

Rules for every number: a TOML integer or float (not a boolean), finite, in
its stated range. A huge TOML integer (TOML has no bound on them) is out of
range, never an OverflowError.

This module imports nothing from pservo but :mod:`pservo.errors`, so that
every layer that reads files may use it.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Union

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from pservo.errors import BadInput


class InputWarning(UserWarning):
    """Input that is accepted but probably not what was meant (a table left out
    and its defaults taken). The library warns with :func:`warnings.warn`; the
    CLI prints it as one line ``pservo: warning: ...``."""


#: the first bytes of every HDF5 file (a run file given where a TOML file belongs)
HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


def read_toml(path: Path, what: str) -> dict:
    """A TOML file as a dict; BadInput with the reason if missing or malformed."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise BadInput(f"{what} file not found: {path}") from None
    except IsADirectoryError:
        raise BadInput(f"{what} file is a directory: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise BadInput(f"malformed {what} file {path}: {exc}") from None
    except UnicodeDecodeError:  # TOML is UTF-8 text; tomllib decodes it before parsing
        raise BadInput(f"{what} file {path} is not a UTF-8 TOML file{_looks_like(path)}") from None
    except RecursionError:  # tomllib recurses once per nesting level of arrays and inline tables
        raise BadInput(f"malformed {what} file {path}: nested too deeply") from None
    except OSError as exc:
        raise BadInput(f"cannot read {what} file {path}: {exc.strerror or exc}") from None


def _looks_like(path: Path) -> str:
    try:
        with open(path, "rb") as fh:
            head = fh.read(len(HDF5_SIGNATURE))
    except OSError:
        return ""
    return " (this looks like an HDF5 run file)" if head == HDF5_SIGNATURE else ""


def is_file(text: str | Path) -> bool:
    """Whether ``text`` names an existing file; False (not an OSError) for text that
    cannot be a path at all (a name over 255 bytes: an expression, say)."""
    try:
        return Path(text).is_file()
    except (OSError, ValueError):
        return False


def is_dir(text: str | Path) -> bool:
    """Whether ``text`` names an existing directory (see :func:`is_file`)."""
    try:
        return Path(text).is_dir()
    except (OSError, ValueError):
        return False


def shown(value: Any, limit: int = 60) -> str:
    """``value`` for a message: one line (repr escapes newlines), at most ``limit`` characters."""
    if isinstance(value, float):
        text = f"{value:g}"
    else:
        text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


# fields ---------------------------------------------------------------------
@dataclass(frozen=True)
class Num:
    """A number with its unit and range; ``None`` ends are open-ended."""

    unit: str = ""  #: SI unit for the messages ("s", "m", "V", "V s", "rad/s"; "" none)
    low: float | None = None
    high: float | None = None
    low_open: bool = False  #: value > low (else >=)
    high_open: bool = False  #: value < high (else <=)
    integer: bool = False  #: a whole number (returned as int)
    required: bool = True
    default: Any = None  #: filled in when the key is absent and not required (None: left out)
    why: str = ""  #: said after a range error, e.g. "0 would turn the watchdog off"

    def range_text(self, key: str) -> str:
        unit = f" {self.unit}" if self.unit else ""
        lo = None if self.low is None else f"{self.low:g} {'<' if self.low_open else '<='} "
        hi = None if self.high is None else f" {'<' if self.high_open else '<='} {self.high:g}"
        kind = "a whole number " if self.integer else ""
        if lo is None and hi is None:
            return f"{kind}{key} finite{unit and ' (' + unit.strip() + ')'}"
        return f"{kind}{lo or ''}{key}{hi or ''}{unit}"

    def check(self, value: Any, key: str, where: str) -> float | int:
        need = f"(need {self.range_text(key)})"
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise BadInput(f"{where}: {key} must be a number {need}, not {shown(value)}")
        if isinstance(value, int) and abs(value) > 2**63:
            raise BadInput(f"{where}: {key} = {shown(value)} is out of range {need}")
        number = float(value)
        if not math.isfinite(number):
            raise BadInput(f"{where}: {key} = {shown(number)} is not a finite number {need}")
        if self.integer and not number.is_integer():
            raise BadInput(f"{where}: {key} = {shown(value)} is not a whole number {need}")
        if (
            (self.low is not None and (number <= self.low if self.low_open else number < self.low))
            or (self.high is not None and (number >= self.high if self.high_open else number > self.high))
        ):
            why = f": {self.why}" if self.why else ""
            raise BadInput(f"{where}: {key} = {shown(number)}{' ' + self.unit if self.unit else ''} "
                           f"is out of range {need}{why}")
        return int(number) if self.integer else number


@dataclass(frozen=True)
class Nums:
    """A list of numbers, each a :class:`Num` ``item``."""

    item: Num = Num()
    length: int | None = None
    min_length: int = 1
    max_length: int = 100_000
    required: bool = True
    default: Any = None

    def check(self, value: Any, key: str, where: str) -> list:
        if not isinstance(value, list):
            raise BadInput(f"{where}: {key} must be a list of numbers, not {shown(value)}")
        if self.length is not None and len(value) != self.length:
            raise BadInput(f"{where}: {key} must have {self.length} numbers, not {len(value)}")
        if len(value) < self.min_length:
            raise BadInput(f"{where}: {key} needs at least {self.min_length} number{'s' if self.min_length > 1 else ''}")
        if len(value) > self.max_length:
            raise BadInput(f"{where}: {key} has {len(value)} numbers, more than {self.max_length}")
        return [self.item.check(v, f"{key}[{i}]", where) for i, v in enumerate(value)]


@dataclass(frozen=True)
class Text:
    """A string, optionally one of ``choices``."""

    choices: tuple | None = None
    nonempty: bool = False
    max_length: int = 10_000
    required: bool = True
    default: Any = None

    def check(self, value: Any, key: str, where: str) -> str:
        if not isinstance(value, str):
            raise BadInput(f"{where}: {key} must be text, not {shown(value)}")
        if self.choices is not None and value not in self.choices:
            raise BadInput(f"{where}: {key} must be one of {', '.join(map(repr, self.choices))}, not {shown(value)}")
        if self.nonempty and not value.strip():
            raise BadInput(f"{where}: {key} must not be empty")
        if len(value) > self.max_length:
            raise BadInput(f"{where}: {key} is {len(value)} characters long, more than {self.max_length}")
        return value


Field = Union[Num, Nums, Text]


def table(data: Mapping, name: str, where: str, *, required: bool = False) -> dict | None:
    """``data[name]`` as a table (dict); None if absent and not required; BadInput otherwise."""
    value = data.get(name)
    if value is None:
        if required:
            raise BadInput(f"{where}: missing table [{name}]")
        return None
    if not isinstance(value, dict):
        raise BadInput(f"{where}: [{name}] must be a table, not {shown(value)}")
    return value


def check_keys(data: Mapping, allowed, where: str) -> None:
    """BadInput naming the keys of ``data`` that are not in ``allowed``."""
    unknown = sorted(set(data) - set(allowed), key=str)
    if unknown:
        raise BadInput(f"{where}: unknown key(s) {', '.join(map(str, unknown))} (valid: {', '.join(sorted(allowed))})")


def check_table(data: Any, fields: Mapping[str, Field], where: str, *, partial: bool = False) -> dict:
    """Check a table against ``fields``: unknown keys, missing required keys (unless
    ``partial``), each value by its field. Returns the checked values, with the
    defaults of absent optional fields filled in."""
    if not isinstance(data, dict):
        raise BadInput(f"{where} must be a table, not {shown(data)}")
    check_keys(data, fields, where)
    if not partial:
        missing = [k for k, f in fields.items() if f.required and k not in data]
        if missing:
            raise BadInput(f"{where}: missing key(s) {', '.join(missing)}")
    out = {}
    for key, spec in fields.items():
        if key in data:
            out[key] = spec.check(data[key], key, where)
        elif spec.default is not None:
            out[key] = spec.default
    return out

"""Model files (TOML, design.md): a transfer function and where it came from.

Keys: ``expression`` (text in s, parsed by :mod:`pservo.fractional.expr`),
``description``, ``[input]``/``[output]`` (``name``, ``unit``), optional
``[parameters]`` (named values) and ``[fit]`` (``source``, ``method``, ``J``,
``fit_percent``, ...).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

import tomli_w

from pservo.errors import BadInput
from pservo.fractional import FOTF, parse
from pservo.paths import calibrations_dir

#: Names that mean a shipped model (the paper's, under calibrations/laski/).
SHIPPED_MODELS = {"G": "laski/G.toml", "H": "laski/H.toml", "H_fo": "laski/H_fo.toml", "Hfo": "laski/H_fo.toml"}


@dataclass
class Model:
    tf: FOTF
    expression: str
    description: str = ""
    input: dict = field(default_factory=lambda: {"name": "valve", "unit": "V"})
    output: dict = field(default_factory=lambda: {"name": "position", "unit": "m"})
    parameters: dict = field(default_factory=dict)
    fit: dict = field(default_factory=dict)
    path: Path | None = None

    def to_dict(self) -> dict:
        data = {
            "description": self.description,
            "expression": self.expression,
            "input": self.input,
            "output": self.output,
        }
        if self.parameters:
            data["parameters"] = self.parameters
        if self.fit:
            data["fit"] = self.fit
        return data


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
    except OSError as exc:
        raise BadInput(f"cannot read {what} file {path}: {exc.strerror}") from None


#: the first bytes of every HDF5 file (a run file given where a TOML file belongs)
HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


def _looks_like(path: Path) -> str:
    try:
        with open(path, "rb") as fh:
            head = fh.read(len(HDF5_SIGNATURE))
    except OSError:
        return ""
    return " (this looks like an HDF5 run file)" if head == HDF5_SIGNATURE else ""


def write_toml(path: Path, data: dict, what: str = "") -> None:
    """Write atomically: a partial file never replaces a good one. Every TOML file
    pservo writes (models, controllers) goes through here: a folder that does not
    exist or cannot be written is BadInput, ``cannot write ...``."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as fh:
            tomli_w.dump(data, fh)
        tmp.replace(path)
    except OSError as exc:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        raise BadInput(f"cannot write {what + ' file ' if what else ''}{path}: {exc.strerror or exc}") from None


def load_model_file(path: Path) -> Model:
    data = read_toml(path, "model")
    if "expression" not in data or not isinstance(data["expression"], str):
        raise BadInput(f"model file {path} has no 'expression' (a transfer function in s)")
    tf = parse(data["expression"])
    return Model(
        tf=tf,
        expression=data["expression"],
        description=data.get("description", ""),
        input=data.get("input", {"name": "valve", "unit": "V"}),
        output=data.get("output", {"name": "position", "unit": "m"}),
        parameters=data.get("parameters", {}),
        fit=data.get("fit", {}),
        path=Path(path),
    )


def save_model_file(path: Path, model: Model) -> None:
    write_toml(path, model.to_dict(), "the model")


def resolve_model(spec: str) -> Model:
    """A model from a command-line SPEC: a model file, a shipped name (G, H, H_fo),
    or an expression in s."""
    spec = spec.strip()
    if spec in SHIPPED_MODELS:
        return load_model_file(calibrations_dir() / SHIPPED_MODELS[spec])
    if Path(spec).is_dir():
        raise BadInput(f"{spec} is a directory, not a model file or expression")
    if spec.endswith(".toml") or Path(spec).is_file():
        return load_model_file(Path(spec))
    return Model(tf=parse(spec), expression=spec, description="expression")

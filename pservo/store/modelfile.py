"""Model files (TOML, docs/CONTRACTS.md): a transfer function and where it came from.

Keys: ``expression`` (text in s, parsed by :mod:`pservo.fractional.expr`),
``description``, ``[input]``/``[output]`` (``name``, ``unit``), optional
``[parameters]`` (named values) and ``[fit]`` (``source``, ``method``, ``J``,
``fit_percent``, ...).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import tomli_w

from pservo.errors import BadInput
from pservo.fractional import FOTF, parse
from pservo.fractional.expr import MAX_EXPRESSION_LENGTH
from pservo.paths import calibrations_dir
# HDF5_SIGNATURE and read_toml lived here: imported from their new home for old callers
from pservo.store.schema import HDF5_SIGNATURE, Text, check_keys, check_table, is_dir, is_file, read_toml, table  # noqa: F401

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


def write_toml(path: Path, data: dict, what: str = "") -> None:
    """Write atomically (pservo.store.atomic): a partial file never replaces a good one.
    Every TOML file pservo writes (models, controllers) goes through here: a folder
    that does not exist or cannot be written is BadInput, ``cannot write ...``."""
    from pservo.store.atomic import write_atomic

    def dump(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            tomli_w.dump(data, fh)

    write_atomic(Path(path), dump, f"{what} file" if what else "")


#: the keys of a model file
MODEL_KEYS = {
    "expression": Text(nonempty=True, max_length=MAX_EXPRESSION_LENGTH),
    "description": Text(required=False, default=""),
}
_SIGNAL = {"name": Text(required=False), "unit": Text(required=False)}


def load_model_file(path: Path) -> Model:
    data = read_toml(path, "model")
    where = f"model file {path}"
    if "expression" not in data or not isinstance(data["expression"], str):
        raise BadInput(f"{where} has no 'expression' (a transfer function in s)")
    check_keys(data, {*MODEL_KEYS, "input", "output", "parameters", "fit"}, where)
    values = check_table({k: data[k] for k in MODEL_KEYS if k in data}, MODEL_KEYS, where)
    signals = {}
    for name, default in (("input", {"name": "valve", "unit": "V"}), ("output", {"name": "position", "unit": "m"})):
        section = table(data, name, where)
        signals[name] = default if section is None else {**default, **check_table(section, _SIGNAL, f"{where} [{name}]")}
    extra = {name: table(data, name, where) or {} for name in ("parameters", "fit")}
    tf = parse(values["expression"])
    return Model(
        tf=tf,
        expression=values["expression"],
        description=values["description"],
        input=signals["input"],
        output=signals["output"],
        parameters=extra["parameters"],
        fit=extra["fit"],
        path=Path(path),
    )


def save_model_file(path: Path, model: Model) -> None:
    write_toml(path, model.to_dict(), "the model")


def resolve_model(spec: str) -> Model:
    """A model from a command-line SPEC: a model file, a shipped name (G, H, H_fo),
    or an expression in s."""
    if not isinstance(spec, str) or not spec.strip():
        raise BadInput("empty model: give a model file, G, H, H_fo or an expression in s")
    spec = spec.strip()
    if spec in SHIPPED_MODELS:
        return load_model_file(calibrations_dir() / SHIPPED_MODELS[spec])
    if is_dir(spec):
        raise BadInput(f"{spec} is a directory, not a model file or expression")
    if spec.endswith(".toml") or is_file(spec):
        return load_model_file(Path(spec))
    return Model(tf=parse(spec), expression=spec, description="expression")

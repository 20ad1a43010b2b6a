"""Export a run's signals and metadata for other tools: CSV or MATLAB .mat.

- ``csv``: comment lines ``# key: value`` with the metadata (root attributes
  as JSON, metrics, units), then a header row ``t,reference,position,...``
  and one row per sample (``repr`` precision, NaN as ``nan``). Read with
  ``numpy.loadtxt(f, delimiter=",", skiprows=...)`` or pandas ``comment="#"``.
- ``mat``: ``scipy.io.savemat`` (MATLAB 5 format): one float64 column vector
  per signal under ``signals``, the metrics under ``metrics``, the
  attributes as strings under ``attrs``, the units under ``units``.
  MATLAB: ``s = load("run.mat"); plot(s.signals.t, s.signals.position)``.

An interrupted run exports what it holds; its ``status`` says ``running``
and a ``note`` says it was interrupted.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from pservo.errors import BadInput

FORMATS = ("csv", "mat")
_SIGNAL_ORDER = ("t", "reference", "position", "valve", "p1", "p2", "lateness")


def _ordered_signals(record) -> list[str]:
    names = [n for n in _SIGNAL_ORDER if n in record.signals]
    return names + sorted(n for n in record.signals if n not in names)


def _attr_text(value) -> str:
    if isinstance(value, (dict, list)):
        return json.dumps(value, sort_keys=True)
    return str(value)


def metadata(record) -> dict:
    """Flat text metadata of a run: attributes, metrics, units."""
    meta = {k: _attr_text(v) for k, v in sorted(record.attrs.items())}
    if record.interrupted:
        meta["note"] = "interrupted run: the file still says running; data up to the last flush"
    for k, v in sorted(record.metrics.items()):
        meta[f"metrics.{k}"] = _attr_text(v)
    for k, v in sorted(record.units.items()):
        meta[f"units.{k}"] = str(v)
    return meta


def csv_text(record) -> str:
    names = _ordered_signals(record)
    lines = [f"# {k}: {v}".replace("\n", " ") for k, v in metadata(record).items()]
    lines.append(",".join(names))
    cols = [record.signals[n] for n in names]
    n = min((len(c) for c in cols), default=0)
    for i in range(n):
        lines.append(",".join(repr(float(c[i])) if math.isfinite(c[i]) else "nan" for c in cols))
    return "\n".join(lines) + "\n"


def mat_dict(record) -> dict:
    names = _ordered_signals(record)
    signals = {n: np.asarray(record.signals[n], dtype=np.float64).reshape(-1, 1) for n in names}
    metrics = {k: float(v) for k, v in record.metrics.items() if isinstance(v, (int, float, np.number))}
    attrs = {k: _attr_text(v) for k, v in record.attrs.items()}
    if record.interrupted:
        attrs["note"] = "interrupted run"
    units = {k: str(v) for k, v in record.units.items()}
    return {"signals": signals, "metrics": metrics, "attrs": attrs, "units": units}


def export_run(run_path, fmt: str, out_path=None) -> Path:
    """Write the export of one run file; returns its path (default: the run's
    name with ``.csv`` or ``.mat``, beside it)."""
    from pservo.store.runfile import open_run

    if fmt not in FORMATS:
        raise BadInput(f"unknown export format {fmt!r}: expected csv or mat")
    run_path = Path(run_path)
    record = open_run(run_path)
    out = Path(out_path) if out_path is not None else run_path.with_suffix(f".{fmt}")
    if out.resolve() == run_path.resolve():
        raise BadInput(f"the export would overwrite the run file {run_path}")
    tmp = out.with_name(out.name + ".tmp")
    try:
        if fmt == "csv":
            tmp.write_text(csv_text(record))
        else:
            from scipy.io import savemat

            with open(tmp, "wb") as fh:
                savemat(fh, mat_dict(record), oned_as="column")
        tmp.replace(out)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise BadInput(f"cannot write {out}: {exc.strerror or exc}") from None
    return out

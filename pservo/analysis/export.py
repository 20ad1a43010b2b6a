"""Export a run's signals, events and metadata for other tools: CSV or MATLAB .mat.

- ``csv``: two files.

  * ``<name>.csv``: the header row ``t,reference,position,...`` first, then
    comment lines ``# key: value`` with the metadata (root attributes, numbers
    as numbers and descriptions as JSON; ``interrupted: true|false``;
    ``metrics.<name>`` and their units ``metric_units.<name>``; signal units
    ``units.<signal>``), then one row per sample (``repr`` precision, NaN as
    ``nan``). The header comes first so that the usual readers take it as the
    column names and skip the ``#`` lines::

        numpy.genfromtxt(path, delimiter=",", names=True, comments="#")
        pandas.read_csv(path, comment="#")
        numpy.loadtxt(path, delimiter=",", skiprows=1)   # a plain array

  * ``<name>-events.csv``: the run's events (phase boundaries, steps, moves,
    saturation, the stop), header ``t,code,text``, one row per event, CSV
    quoting (the text may hold commas and JSON): ``pandas.read_csv(path)``,
    ``csv.DictReader``, MATLAB ``readtable(path)``.

- ``mat``: ``scipy.io.savemat`` (MATLAB 5 format): one float64 column vector
  per signal under ``signals``; the events under ``events`` (``events.t`` a
  float64 column, ``events.code`` and ``events.text`` cell arrays of text);
  the metrics under ``metrics`` and their units under ``metric_units``; the
  root attributes under ``attrs`` with their types (numbers stay numbers,
  numeric lists are arrays, text is text, descriptions such as ``protocol``
  are JSON text: ``jsondecode(s.attrs.protocol)``), plus ``attrs.interrupted``
  (logical); signal units under ``units``.
  MATLAB: ``s = load("run.mat"); plot(s.signals.t, s.signals.position)``.

An interrupted run (its writer died; the file still says ``running``) exports
what it holds; the metadata says ``status: running`` and ``interrupted: true``
and a ``note``; ``pservo export`` also warns on stderr.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import numpy as np

from pservo.errors import BadInput

FORMATS = ("csv", "mat")
_SIGNAL_ORDER = ("t", "reference", "position", "valve", "p1", "p2", "lateness")
_NOTE = "interrupted run: the file still says running (its writer died); data up to the last flush"


def _ordered_signals(record) -> list[str]:
    names = [n for n in _SIGNAL_ORDER if n in record.signals]
    return names + sorted(n for n in record.signals if n not in names)


def _attr_text(value) -> str:
    if isinstance(value, (dict, list, tuple)):
        return json.dumps(value, sort_keys=True)
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def metric_units(record) -> dict:
    """Units of the run's metrics: the metrics group's ``units`` attribute (JSON),
    else the writer's table (:data:`pservo.store.runfile.METRIC_UNITS`)."""
    from pservo.store.runfile import METRIC_UNITS

    units = {}
    try:
        import h5py

        with h5py.File(record.path, "r") as h5:
            raw = h5["metrics"].attrs.get("units")
            if isinstance(raw, bytes):
                raw = raw.decode("utf-8", "replace")
            units = json.loads(raw) if raw else {}
    except Exception:  # a damaged attribute: the writer's table below
        units = {}
    if not isinstance(units, dict):
        units = {}
    return {k: str(units.get(k, METRIC_UNITS.get(k, ""))) for k in sorted(record.metrics)}


def metadata(record) -> dict:
    """Flat text metadata of a run: attributes, interrupted, metrics and their units, signal units."""
    meta = {k: _attr_text(v) for k, v in sorted(record.attrs.items())}
    meta["interrupted"] = _attr_text(bool(record.interrupted))
    if record.interrupted:
        meta["note"] = _NOTE
    for k, v in sorted(record.metrics.items()):
        meta[f"metrics.{k}"] = _attr_text(v)
    for k, v in metric_units(record).items():
        meta[f"metric_units.{k}"] = v
    for k, v in sorted(record.units.items()):
        meta[f"units.{k}"] = str(v)
    return meta


def csv_text(record) -> str:
    names = _ordered_signals(record)
    lines = [",".join(names)]
    lines += [f"# {k}: {v}".replace("\r", " ").replace("\n", " ") for k, v in metadata(record).items()]
    cols = [record.signals[n] for n in names]
    n = min((len(c) for c in cols), default=0)
    for i in range(n):
        lines.append(",".join(repr(float(c[i])) if math.isfinite(c[i]) else "nan" for c in cols))
    return "\n".join(lines) + "\n"


def events_csv_text(record) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(("t", "code", "text"))
    for t, code, text in record.events:
        writer.writerow((repr(float(t)) if math.isfinite(t) else "nan", code, text))
    return buf.getvalue()


def _mat_value(value):
    """A root attribute as MATLAB likes it: numbers and logicals as they are,
    numeric lists as arrays, text as text, anything else as JSON text."""
    if isinstance(value, (bool, np.bool_)):
        return np.bool_(value)
    if isinstance(value, (int, np.integer)):
        return float(value) if abs(int(value)) > 2**53 else np.int64(value)
    if isinstance(value, (float, np.floating)):
        return float(value)
    if isinstance(value, (list, tuple)) and value and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in value):
        return np.asarray(value, dtype=np.float64)
    if isinstance(value, str):
        return value
    return json.dumps(value, sort_keys=True)


def _cells(texts) -> np.ndarray:
    cells = np.empty((len(texts), 1), dtype=object)
    for i, text in enumerate(texts):
        cells[i, 0] = str(text)
    return cells


def mat_dict(record) -> dict:
    names = _ordered_signals(record)
    signals = {n: np.asarray(record.signals[n], dtype=np.float64).reshape(-1, 1) for n in names}
    metrics = {k: float(v) for k, v in record.metrics.items()
               if isinstance(v, (int, float, np.number)) and not isinstance(v, bool)}
    attrs = {k: _mat_value(v) for k, v in record.attrs.items()}
    attrs["interrupted"] = np.bool_(record.interrupted)
    if record.interrupted:
        attrs["note"] = _NOTE
    events = {"t": np.array([e[0] for e in record.events], dtype=np.float64).reshape(-1, 1),
              "code": _cells([e[1] for e in record.events]),
              "text": _cells([e[2] for e in record.events])}
    units = {k: str(v) for k, v in record.units.items()}
    munits = {k: v for k, v in metric_units(record).items() if k in metrics}
    return {"signals": signals, "events": events, "metrics": metrics, "metric_units": munits, "attrs": attrs,
            "units": units}


def events_path(out: Path) -> Path:
    """The CSV export's events file: ``<name>-events.csv`` beside ``<name>.csv``."""
    out = Path(out)
    return out.with_name(f"{out.stem}-events.csv")


def _write(path: Path, write) -> None:
    """Whole or not at all (a temporary name, then renamed): no 0-byte file on a full disk."""
    from pservo.store.atomic import write_atomic

    write_atomic(path, write)


def export_files(run_path, fmt: str, out_path=None):
    """Write the export of one run file; returns (the paths written, the run record).

    The main file defaults to the run's name with ``.csv`` or ``.mat``, beside
    it; the csv format also writes :func:`events_path` of it."""
    from pservo.store.runfile import open_run

    if fmt not in FORMATS:
        raise BadInput(f"unknown export format {fmt!r}: expected csv or mat")
    run_path = Path(run_path)
    record = open_run(run_path)
    out = Path(out_path) if out_path is not None else run_path.with_suffix(f".{fmt}")
    targets = [out] + ([events_path(out)] if fmt == "csv" else [])
    for target in targets:
        if target.resolve() == run_path.resolve():
            raise BadInput(f"the export would overwrite the run file {run_path}")
    if fmt == "csv":
        main_text, ev_text = csv_text(record), events_csv_text(record)
        _write(out, lambda p: p.write_text(main_text))
        _write(targets[1], lambda p: p.write_text(ev_text))
    else:
        from scipy.io import savemat

        data = mat_dict(record)

        def write_mat(p):
            with open(p, "wb") as fh:
                savemat(fh, data, oned_as="column")

        _write(out, write_mat)
    trace = record.attrs.get("can_trace")  # a CAN run's bus trace (BLF): exported beside the data
    if trace and (run_path.parent / trace).is_file():
        source, target = run_path.parent / trace, out.with_suffix(Path(trace).suffix)
        if target.resolve() != source.resolve():
            _write(target, lambda p: p.write_bytes(source.read_bytes()))
        targets.append(target)
    return targets, record


def export_run(run_path, fmt: str, out_path=None) -> Path:
    """Write the export of one run file; returns the main file's path (see :func:`export_files`)."""
    return export_files(run_path, fmt, out_path)[0][0]

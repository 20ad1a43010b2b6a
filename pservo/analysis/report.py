"""Reports of runs in the layout of the paper's Table 1 (pure: records in, tables out).

One row per run (:func:`run_row`) with the design card's json keys; grouped
into tables (:func:`tables`):

- ``track`` runs on ``model:`` devices (the simulation study): references as
  rows, plant x controller as columns, like Table 1's simulation half;
- ``track`` runs on the rig (``sim`` or ``can``): references as rows,
  controllers as columns, and which controller had the lowest ISE;
- every other run (warm-up, identification): one line each.

Runs are compared only when they ran the same test: a row of a track table
is one reference *and* one set of its parameters (amplitude, offset, frequency,
levels, test duration, sample time: the run's ``protocol`` attribute), a
column one plant and controller. When runs of one reference differ in these,
each set gets its own row, labelled by what differs (``sine 0.5 Hz 14 s``,
``sine 2 Hz 4 s``); the usual case, one set per reference, keeps the plain
reference name.

A cell holds the mean ISE of the *complete* runs that fall in it (and their
count when more than one); interrupted, aborted or failed runs are shown by
their status and never averaged in.

``duration`` (json and csv; "time (s)" in the tables), in seconds: for a
complete run the length of its test window (the span the metrics are over;
the whole record when the file names no window); for a run that is not
complete (aborted, failed, interrupted) the time it recorded, from the first
to the last sample of its ``t`` signal, since the planned window was never
run through. The track tables show the longest in each row.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from pservo.errors import BadInput

#: The paper's order of the references.
REF_ORDER = ("sine", "step", "ramp", "multistep")
ROW_KEYS = ("file", "kind", "status", "ref", "plant", "controller", "ise", "iae", "max_abs_error", "duration")


def _finite_or_none(value):
    try:
        x = float(value)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def plant_label(record) -> str:
    """``sim``, ``can``, or the model of a ``model:`` device (its spec, e.g. a file stem)."""
    device = record.attrs.get("device")
    if not isinstance(device, dict):
        return str(device) if device else "?"
    kind = device.get("kind", "?")
    if kind != "model":
        return str(kind)
    spec = str(device.get("model") or device.get("expression") or "model")
    if spec.endswith(".toml"):
        spec = Path(spec).stem
    return f"model:{spec}"


def controller_label(record) -> str:
    """The controller's name as given on the command line (``pid``, ``fopid``, a file stem, an expression)."""
    c = record.attrs.get("controller")
    protocol = record.attrs.get("protocol")
    spec = protocol.get("controller") if isinstance(protocol, dict) else None
    if isinstance(spec, str) and spec:
        return Path(spec).stem if spec.endswith(".toml") else spec
    if isinstance(c, dict):
        for key in ("name", "spec", "type"):
            if c.get(key):
                return str(c[key])
    return str(c) if c else "?"


def _controller_of(record) -> str | None:
    """The controller a run ran (every kind closes a loop: track, warm-up and the
    identifications' P loop); None for a run whose file names none."""
    protocol = record.attrs.get("protocol")
    spec = protocol.get("controller") if isinstance(protocol, dict) else None
    c = record.attrs.get("controller")
    if record.kind == "track" or (isinstance(spec, str) and spec) or (isinstance(c, dict) and c) or \
            (isinstance(c, str) and c):
        return controller_label(record)
    return None


def reference_label(record) -> str | None:
    if record.kind != "track":
        return None
    ref = record.attrs.get("ref")
    if not ref and isinstance(record.attrs.get("protocol"), dict):
        ref = record.attrs["protocol"].get("ref")
    return str(ref) if ref else None


#: The protocol's parameters that make two track runs comparable: (key, label format).
REF_PARAMS = (
    ("amplitude_m", "amplitude {} m"),
    ("offset_m", "offset {} m"),
    ("frequency_hz", "{} Hz"),
    ("levels", "levels {}"),
    ("duration_s", "{} s"),
    ("ts", "ts {} s"),
)


def _param_value(value):
    if isinstance(value, bool) or value is None:
        return value
    if isinstance(value, (int, float)):
        return float(value)
    if isinstance(value, (list, tuple)):
        return tuple(_param_value(v) for v in value)
    return str(value)


def reference_params(record) -> tuple:
    """The reference's parameters of a track run (see :data:`REF_PARAMS`), from its
    ``protocol`` attribute (``ts`` also from the root attribute); None where not recorded."""
    protocol = record.attrs.get("protocol")
    protocol = protocol if isinstance(protocol, dict) else {}
    out = []
    for key, _ in REF_PARAMS:
        value = protocol.get(key)
        if value is None and key == "ts":
            value = record.attrs.get("ts")
        out.append(_param_value(value))
    return tuple(out)


def _fmt_param(value) -> str:
    if value is None:
        return "?"
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, tuple):
        return "[" + " ".join(_fmt_param(v) for v in value) + "]"
    return str(value)


def _duration(record) -> float | None:
    """See the module doc: the test window of a complete run, the recorded time of any other."""
    w = record.attrs.get("test_window_s")
    if record.status_text == "complete" and isinstance(w, (list, tuple)) and len(w) == 2:
        try:
            return _finite_or_none(float(w[1]) - float(w[0]))
        except (TypeError, ValueError):
            pass
    t = record.signals.get("t")
    if t is not None and len(t) > 1:
        return _finite_or_none(t[-1] - t[0])
    return None


def run_row(record) -> dict:
    """One run as the json object of ``pservo report --format json``.

    Metrics are those of the run file's ``metrics`` group, for complete track
    runs only (null otherwise: a partial window is not comparable)."""
    status = record.status_text
    complete = status == "complete"
    track = record.kind == "track"
    m = record.metrics if (complete and track) else {}
    return {
        "file": str(record.path),
        "kind": record.kind or None,
        "status": status,
        "ref": reference_label(record),
        "plant": plant_label(record),
        "controller": _controller_of(record),
        "ise": _finite_or_none(m.get("ise")),
        "iae": _finite_or_none(m.get("iae")),
        "max_abs_error": _finite_or_none(m.get("max_abs_error")),
        "duration": _duration(record),
        "reason": record.reason or None,
        "ref_params": reference_params(record) if track else None,
    }


@dataclass
class Table:
    title: str
    columns: list  #: column headers (the first is the reference)
    rows: list  #: lists of cell texts
    values: dict = field(default_factory=dict)  #: (row name, column name) -> mean ISE (complete runs)


def _cell(rows_in_cell: list[dict]) -> tuple[str, float | None]:
    done = [r["ise"] for r in rows_in_cell if r["status"] == "complete" and r["ise"] is not None]
    other = sorted({r["status"] for r in rows_in_cell if r["status"] != "complete"})
    text = ""
    mean = None
    if done:
        mean = sum(done) / len(done)
        text = f"{mean:.3g}" + (f" (n={len(done)})" if len(done) > 1 else "")
    if other:
        text = (text + " " if text else "") + "[" + ", ".join(other) + "]"
    return text or "-", mean


def _ref_key(ref):
    return (REF_ORDER.index(ref) if ref in REF_ORDER else len(REF_ORDER), str(ref))


def _sortable(params: tuple) -> tuple:
    return tuple((v is None, repr(type(v)), v if v is not None else 0) for v in params)


def _reference_rows(rows: list[dict]) -> list[tuple[str, object, tuple]]:
    """(label, ref, params) of each row of a track table: one per reference and
    set of its parameters, in the paper's order; see the module doc for the labels."""
    out = []
    for ref in sorted({r["ref"] for r in rows}, key=_ref_key):
        sets = sorted({r.get("ref_params") or () for r in rows if r["ref"] == ref}, key=_sortable)
        if len(sets) == 1:
            out.append((str(ref), ref, sets[0]))
            continue
        width = max(len(p) for p in sets)
        sets_full = [tuple(p) + (None,) * (width - len(p)) for p in sets]
        differ = [i for i in range(width) if len({p[i] for p in sets_full}) > 1]
        for params, full in zip(sets, sets_full):
            parts = [REF_PARAMS[i][1].format(_fmt_param(full[i])) if i < len(REF_PARAMS) else _fmt_param(full[i])
                     for i in differ]
            out.append((" ".join([str(ref)] + parts), ref, params))
    return out


def _track_table(title: str, rows: list[dict], column_of, winner: bool) -> Table:
    columns = sorted({column_of(r) for r in rows})
    header = ["reference"] + columns + ["time (s)"] + (["lowest ISE"] if winner and len(columns) > 1 else [])
    out_rows, values = [], {}
    for ref_label, ref_name, params in _reference_rows(rows):
        ref = ref_label
        line = [ref_label]
        best, best_col = None, None
        durations = []
        for col in columns:
            cell_rows = [r for r in rows if r["ref"] == ref_name and (r.get("ref_params") or ()) == params
                         and column_of(r) == col]
            text, mean = _cell(cell_rows)
            line.append(text)
            durations += [r["duration"] for r in cell_rows if r["duration"] is not None]
            if mean is not None:
                values[(ref, col)] = mean
                if best is None or mean < best:
                    best, best_col = mean, col
        line.append(f"{max(durations):.3g}" if durations else "-")
        if winner and len(columns) > 1:
            complete = [c for c in columns if (ref, c) in values]
            line.append(best_col if len(complete) > 1 else "-")
        out_rows.append(line)
    return Table(title, header, out_rows, values)


def tables(rows: list[dict]) -> list[Table]:
    """The report's tables (see the module doc)."""
    out = []
    track = [r for r in rows if r["kind"] == "track" and r["ref"]]
    sim = [r for r in track if str(r["plant"]).startswith("model:")]
    rig = [r for r in track if not str(r["plant"]).startswith("model:")]
    if sim:
        out.append(_track_table("Simulation (model devices): ISE (m^2 s), plant x controller", sim,
                                lambda r: f"{r['plant'][6:]} + {r['controller']}", winner=False))
    for plant in sorted({r["plant"] for r in rig}):
        out.append(_track_table(f"Rig ({plant}): ISE (m^2 s) by controller", [r for r in rig if r["plant"] == plant],
                                lambda r: r["controller"], winner=True))
    others = [r for r in rows if r not in track]
    if others:
        header = ["file", "kind", "status", "plant", "time (s)", "reason"]
        lines = [[Path(r["file"]).name, str(r["kind"] or "-"), r["status"], str(r["plant"] or "-"),
                  f"{r['duration']:.3g}" if r["duration"] is not None else "-", r["reason"] or ""] for r in others]
        out.append(Table("Other runs", header, lines))
    return out


#: the status of a run file that cannot be read (damaged, truncated, not a run)
UNREADABLE = "unreadable"


def unreadable_row(path, reason: str) -> dict:
    """The row of a run file that cannot be read: status ``unreadable``, the reason."""
    row = {k: None for k in ROW_KEYS}
    row.update(file=str(path), status=UNREADABLE, reason=reason)
    return row


def rows_of(paths) -> list[dict]:
    """Read run files (pservo.store.runfile.open_run) into rows; BadInput if none.
    A file that cannot be read gets an :func:`unreadable_row` with the reason."""
    from pservo.store.runfile import open_run

    paths = list(paths)
    if not paths:
        raise BadInput("no run files to report on")
    rows = []
    for p in paths:
        try:
            rows.append(run_row(open_run(Path(p))))
        except BadInput as exc:
            rows.append(unreadable_row(p, str(exc)))
    return rows


def to_json(rows: list[dict]) -> str:
    """The rows' ROW_KEYS; an unreadable file's row also has its ``reason``."""
    return json.dumps([{k: r.get(k) for k in ROW_KEYS} | ({"reason": r["reason"]} if r["status"] == UNREADABLE else {})
                       for r in rows], indent=2)


def to_csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(ROW_KEYS)
    for r in rows:
        writer.writerow(["" if r.get(k) is None else r.get(k) for k in ROW_KEYS])
    return buf.getvalue()

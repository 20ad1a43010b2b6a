"""The results dataset of a sweep (HDF5, schema ``pservo-sweep/1``; docs/sweep.md).

- root attributes: ``schema``, ``pservo_version``, ``kind = "sweep"``,
  ``status`` (running, complete, aborted, failed), ``reason``, ``started``,
  ``finished``, and JSON strings ``spec`` (the sweep, paths resolved),
  ``controllers``, ``references``, ``varied`` (names of the varied parameters);
  ``fingerprint`` (of the spec: --resume checks it), ``seed``, ``n_cases``,
  ``n_rows``.
- group ``cases``, one entry per case: ``seed`` (the device seed: ``pservo
  --seed``) and one float64 dataset per varied parameter, under its name.
- group ``rows``, one entry per case x controller x reference (row r = (case *
  n_controllers + controller) * n_references + reference): ``case``,
  ``controller``, ``ref`` (indices into the root lists), ``ise`` (m^2 s),
  ``iae`` (m s), ``itae`` (m s^2), ``max_abs_error`` (m), ``saturated_fraction``
  (-), ``duration`` (s), ``seconds`` (wall time of the row in its worker),
  ``cpu_seconds`` (its CPU time: the cost whatever the load), ``status`` (pending,
  complete, failed, error) and ``reason``.

All rows exist from the start as ``pending``; each finished chunk is written
and the file flushed, so a killed sweep leaves every finished row readable.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
from pathlib import Path

import h5py
import numpy as np

from pservo import __version__
from pservo.errors import BadInput

SCHEMA = "pservo-sweep/1"
FLOATS = ("ise", "iae", "itae", "max_abs_error", "saturated_fraction", "duration", "seconds", "cpu_seconds")
UNITS = {"ise": "m^2 s", "iae": "m s", "itae": "m s^2", "max_abs_error": "m", "saturated_fraction": "1",
         "duration": "s", "seconds": "s", "cpu_seconds": "s"}
_TEXT = h5py.string_dtype("utf-8")


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds").replace("+00:00", "Z")


def is_sweep_file(path) -> bool:
    try:
        with h5py.File(path, "r") as h5:
            return h5.attrs.get("schema") == SCHEMA
    except (OSError, ValueError):
        return False


class ResultsWriter:
    """Create (or reopen, for --resume) the results file and fill in rows."""

    def __init__(self, h5: h5py.File, path: Path):
        self.h5, self.path = h5, path
        self.rows = h5["rows"]

    @classmethod
    def create(cls, path: Path, spec, values: dict, seeds: np.ndarray) -> "ResultsWriter":
        path = Path(path)
        if path.exists():
            raise BadInput(f"{path} exists: give another -o, or --resume to finish it")
        n_cases = len(seeds)
        nc, nr = len(spec.controllers), len(spec.references)
        n = n_cases * nc * nr
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            h5 = h5py.File(path, "x")
        except OSError as exc:
            raise BadInput(f"cannot write the results file {path}: {exc}") from None
        a = h5.attrs
        a["schema"], a["pservo_version"], a["kind"] = SCHEMA, __version__, "sweep"
        a["status"], a["reason"], a["started"], a["finished"] = "running", "", _now(), ""
        a["spec"] = json.dumps(spec.to_dict())
        a["fingerprint"] = spec.fingerprint()
        a["controllers"] = json.dumps(list(spec.controller_names))
        a["references"] = json.dumps(list(spec.references))
        a["varied"] = json.dumps([v.name for v in spec.vary])
        a["seed"], a["n_cases"], a["n_rows"], a["device"] = spec.seed, n_cases, n, spec.device
        cases = h5.create_group("cases")
        cases.create_dataset("seed", data=seeds.astype(np.int64))
        for name, column in values.items():
            cases.create_dataset(name, data=np.asarray(column, dtype=float))
        rows = h5.create_group("rows")
        idx = np.arange(n)
        rows.create_dataset("case", data=(idx // (nc * nr)).astype(np.int64))
        rows.create_dataset("controller", data=((idx // nr) % nc).astype(np.int16))
        rows.create_dataset("ref", data=(idx % nr).astype(np.int16))
        for name in FLOATS:
            ds = rows.create_dataset(name, data=np.full(n, math.nan))
            ds.attrs["units"] = UNITS[name]
        rows.create_dataset("status", data=np.array(["pending"] * n, dtype=object), dtype=_TEXT)
        rows.create_dataset("reason", data=np.array([""] * n, dtype=object), dtype=_TEXT)
        h5.flush()
        return cls(h5, path)

    @classmethod
    def reopen(cls, path: Path, spec, mark: bool = True) -> "ResultsWriter":
        path = Path(path)
        if not path.is_file():
            raise BadInput(f"--resume: no results file {path}")
        try:
            h5 = h5py.File(path, "r+")
        except OSError as exc:
            raise BadInput(f"--resume: cannot open {path}: {exc}") from None
        if h5.attrs.get("schema") != SCHEMA:
            h5.close()
            raise BadInput(f"--resume: {path} is not a sweep results file")
        if h5.attrs.get("fingerprint") != spec.fingerprint():
            h5.close()
            raise BadInput(f"--resume: {path} holds another sweep (its spec differs from this file's)")
        if mark:
            h5.attrs["status"], h5.attrs["reason"], h5.attrs["finished"] = "running", "", ""
        return cls(h5, path)

    def pending(self) -> np.ndarray:
        status = self.rows["status"].asstr()[...]
        return np.nonzero(status == "pending")[0]

    def write(self, results: list) -> None:
        """results: [(row, dict with FLOATS, status and reason)], then flush."""
        results = sorted(results, key=lambda x: x[0])
        rows = np.array([r for r, _ in results])
        # contiguous runs: one slice write per dataset and run
        breaks = np.nonzero(np.diff(rows) != 1)[0] + 1
        for part in np.split(np.arange(len(rows)), breaks):
            a, b = int(rows[part[0]]), int(rows[part[-1]]) + 1
            chunk = [results[i][1] for i in part]
            for name in FLOATS:
                self.rows[name][a:b] = np.array([float(d.get(name, math.nan)) for d in chunk])
            self.rows["status"][a:b] = np.array([d["status"] for d in chunk], dtype=object)
            self.rows["reason"][a:b] = np.array([d.get("reason", "") for d in chunk], dtype=object)
        self.h5.flush()

    def close(self, status: str, reason: str = "") -> None:
        if not self.h5.id.valid:
            return
        self.h5.attrs["status"], self.h5.attrs["reason"], self.h5.attrs["finished"] = status, reason, _now()
        self.h5.flush()
        self.h5.close()


class SweepResults:
    """A sweep results file read whole (numpy arrays)."""

    def __init__(self, path):
        self.path = Path(path)
        try:
            h5 = h5py.File(self.path, "r")
        except OSError as exc:
            raise BadInput(f"cannot read {path}: {exc}") from None
        with h5:
            if h5.attrs.get("schema") != SCHEMA:
                raise BadInput(f"{path} is not a sweep results file")
            a = h5.attrs
            self.status, self.reason = str(a["status"]), str(a["reason"])
            self.spec = json.loads(a["spec"])
            self.controllers = json.loads(a["controllers"])
            self.references = json.loads(a["references"])
            self.varied = json.loads(a["varied"])
            self.n_cases, self.n_rows = int(a["n_cases"]), int(a["n_rows"])
            self.case_seed = h5["cases/seed"][...]
            self.case_values = {name: h5["cases"][name][...] for name in self.varied}
            r = h5["rows"]
            self.case = r["case"][...]
            self.controller = r["controller"][...]
            self.ref = r["ref"][...]
            self.metrics = {name: r[name][...] for name in FLOATS}
            self.row_status = r["status"].asstr()[...]
            self.row_reason = r["reason"].asstr()[...]

    @property
    def interrupted(self) -> bool:
        return self.status == "running"

    def records(self) -> list[dict]:
        """One dict per row (case x controller x reference), for --format json."""
        out = []
        for i in range(self.n_rows):
            c = int(self.case[i])
            d = {"case": c, "seed": int(self.case_seed[c]), "controller": self.controllers[self.controller[i]],
                 "ref": self.references[self.ref[i]]}
            for name in ("ise", "iae", "itae", "max_abs_error", "saturated_fraction"):
                x = float(self.metrics[name][i])
                d[name] = x if math.isfinite(x) else None
            d["status"], d["reason"] = str(self.row_status[i]), str(self.row_reason[i])
            for name in self.varied:
                d[name] = float(self.case_values[name][c])
            out.append(d)
        return out

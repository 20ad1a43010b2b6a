"""HDF5 run files (design.md "Files"): one file per run, written while it goes.

Layout (schema ``pservo-run/1``)::

    /                 attrs: schema, pservo_version, kind, status, reason,
                             started, finished (ISO 8601 UTC), seed, command_line,
                             device, rig, protocol, controller (JSON strings);
                             from the runner also ts (s), test_window_s and
                             test_window_samples (JSON [start, stop)), kind-specific
                             ones (steps, dft, final_errors_m, ref) and, on a paced
                             loop, clock_origin_unix / clock_origin: the wall time of
                             run time 0
    /signals/t        (s)    equal-length 1-D float64, chunked, resizable
    /signals/reference (m)
    /signals/position (m)
    /signals/valve    (V, absolute 0..10)
    /signals/p1, p2   (Pa, NaN where not measured)
    /signals/lateness (s, tick start minus its deadline; NaN on a virtual clock,
                      for tick 0, which anchors the schedule, and the final centring sample)
    /events/t (s), /events/code, /events/text     (phase boundaries, warnings, the stop)
    /metrics          attrs: ise, iae, itae, max_abs_error, lateness_p50,
                             lateness_p99, lateness_max, overruns

Every dataset has a ``units`` attribute.

Crash safety: the file uses HDF5's default (earliest) format and is flushed
after every block of samples and every event (the runner completes a block at
least every 0.2 s of run time; a paced loop writes it in steps,
:meth:`RunFile.stage` and :meth:`RunFile.write_step`). design.md reports that such a file survived
61 of 61 ``kill -9`` and reopens with plain h5py, whereas ``libver="latest"``
without SWMR does not; so no ``libver`` is set here. ``status`` stays
``running`` until :meth:`RunFile.close`: a reader seeing ``running`` knows the
run was interrupted (:attr:`RunRecord.interrupted`).
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from pservo import __version__
from pservo.errors import BadInput

SCHEMA = "pservo-run/1"
KINDS = ("warmup", "identify-step", "identify-dft", "track")
STATUSES = ("running", "complete", "aborted", "failed")

#: The signals, in column order of a block, with their units.
SIGNALS: tuple[tuple[str, str], ...] = (
    ("t", "s"),
    ("reference", "m"),
    ("position", "m"),
    ("valve", "V"),
    ("p1", "Pa"),
    ("p2", "Pa"),
    ("lateness", "s"),
)
SIGNAL_NAMES = tuple(name for name, _ in SIGNALS)

#: Units of the metrics attributes (stored as the metrics group's ``units`` JSON attribute).
METRIC_UNITS = {
    "ise": "m^2 s",
    "iae": "m s",
    "itae": "m s^2",
    "max_abs_error": "m",
    "lateness_p50": "s",
    "lateness_p99": "s",
    "lateness_max": "s",
    "overruns": "1",
}

#: Root attributes stored as JSON strings.
JSON_ATTRS = ("device", "rig", "protocol", "controller")

_CHUNK = 4096  # samples per chunk: 32 kB per float64 signal, about 4 s at 1 kHz


def utc_now() -> _dt.datetime:
    return _dt.datetime.now(_dt.timezone.utc)


def iso_utc(moment: _dt.datetime) -> str:
    """ISO 8601 in UTC with millisecond precision, e.g. ``2026-12-13T18:51:27.123Z``."""
    return moment.astimezone(_dt.timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _json_default(value):
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        return float(value)
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    return str(value)


def to_json(value) -> str:
    """JSON text of a description (numpy scalars and paths allowed; NaN kept as ``NaN``)."""
    return json.dumps(value, default=_json_default, sort_keys=True)


def ensure_runs_dir(runs_dir: Path) -> Path:
    """Make the runs folder if needed and check it is writable; BadInput if not."""
    runs_dir = Path(runs_dir)
    try:
        runs_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BadInput(f"cannot make the runs folder {runs_dir}: {exc.strerror or exc}") from None
    if not runs_dir.is_dir():
        raise BadInput(f"the runs folder {runs_dir} is not a folder")
    if not os.access(runs_dir, os.W_OK | os.X_OK):
        raise BadInput(f"cannot write run files in {runs_dir}: permission denied")
    return runs_dir


def _create_unique(runs_dir: Path, kind: str, moment: _dt.datetime) -> tuple[Path, h5py.File]:
    """Create ``<UTC time>-<kind>.h5`` exclusively; ``-2``, ``-3``... if taken."""
    stamp = moment.astimezone(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    for n in range(1, 1000):
        suffix = "" if n == 1 else f"-{n}"
        path = runs_dir / f"{stamp}-{kind}{suffix}.h5"
        try:
            return path, h5py.File(path, "x")  # "x": fail if it exists (two runs in one second)
        except FileExistsError:
            continue
        except OSError as exc:
            if path.exists():
                continue
            raise BadInput(f"cannot write run file {path}: {exc}") from None
    raise BadInput(f"cannot find a free run-file name in {runs_dir} for {stamp}-{kind}")


_TEXT = h5py.string_dtype("utf-8")


def _write_at(dsid, start: int, values: np.ndarray) -> None:
    """Write 1-D ``values`` at ``start`` of a resizable 1-D dataset, growing it to fit.
    h5py's low-level calls: a third of the cost of ``ds.resize`` + ``ds[a:b] = v``."""
    end = start + values.size
    if dsid.shape[0] < end:
        dsid.set_extent((end,))
    file_space = dsid.get_space()
    file_space.select_hyperslab((start,), (values.size,))
    dsid.write(h5py.h5s.create_simple((values.size,)), file_space, values)


class RunFile:
    """The writer of one run file.

    Create it with :meth:`create` (picks the name), :meth:`append` blocks of
    samples, add :meth:`event`\\ s, :meth:`set_metrics`, then :meth:`close` with
    the final status and reason. Every append and event is flushed to disk.
    """

    def __init__(self, h5: h5py.File, path: Path):
        self._h5 = h5
        self.path = Path(path)
        self.n_samples = 0
        self.n_events = 0
        self.closed = False
        self._pending: list = []
        # The datasets stay open while the file is: opening one by path costs ~50 us,
        # and closing it drops its chunk cache, so that the next write of a partial
        # chunk read it back from disk first (a pread per write).
        self._signal_ids = {name: h5["signals"][name].id for name in SIGNAL_NAMES}
        self._event_ds = tuple(h5["events"][name] for name in ("t", "code", "text"))

    @classmethod
    def create(
        cls,
        runs_dir: Path,
        kind: str,
        *,
        device: dict,
        rig: dict,
        protocol: dict,
        controller: dict,
        seed: int | None,
        command_line: str = "",
        attrs: dict | None = None,
    ) -> RunFile:
        """A new run file in ``runs_dir`` with status ``running``, flushed to disk.

        ``attrs``: extra root attributes (numbers or strings; dicts and lists are
        stored as JSON).
        """
        if kind not in KINDS:
            raise BadInput(f"unknown run kind {kind!r}; expected one of {', '.join(KINDS)}")
        runs_dir = ensure_runs_dir(runs_dir)
        started = utc_now()
        path, h5 = _create_unique(runs_dir, kind, started)
        try:
            a = h5.attrs
            a["schema"] = SCHEMA
            a["pservo_version"] = __version__
            a["kind"] = kind
            a["status"] = "running"
            a["reason"] = ""
            a["started"] = iso_utc(started)
            a["finished"] = ""
            a["seed"] = -1 if seed is None else int(seed)
            a["command_line"] = command_line
            for name, value in (("device", device), ("rig", rig), ("protocol", protocol), ("controller", controller)):
                a[name] = to_json(value)
            for name, value in (attrs or {}).items():
                a[name] = to_json(value) if isinstance(value, (dict, list, tuple)) else value
            signals = h5.create_group("signals")
            for name, unit in SIGNALS:
                ds = signals.create_dataset(name, shape=(0,), maxshape=(None,), dtype="f8", chunks=(_CHUNK,))
                ds.attrs["units"] = unit
            events = h5.create_group("events")
            text = h5py.string_dtype("utf-8")
            for name, dtype, unit in (("t", "f8", "s"), ("code", text, "text"), ("text", text, "text")):
                ds = events.create_dataset(name, shape=(0,), maxshape=(None,), dtype=dtype, chunks=(64,))
                ds.attrs["units"] = unit
            metrics = h5.create_group("metrics")
            metrics.attrs["units"] = to_json(METRIC_UNITS)
            h5.flush()
        except Exception:
            h5.close()
            path.unlink(missing_ok=True)
            raise
        return cls(h5, path)

    # writing ---------------------------------------------------------------
    # A block is written in steps (one signal per step, then the events, then
    # the flush) so that a paced loop can spread it over several ticks. With
    # the datasets kept open, one step costs ~20..50 us alone (an event field
    # ~50 us, the flush ~20 us; h5py 3.16, measured here), 3..5x that next to
    # a running CAN loop; the whole block at once is too much for one tick's slack.
    @property
    def pending(self) -> bool:
        """A staged block is not yet fully written."""
        return bool(self._pending)

    def stage(self, block: np.ndarray, events: list[tuple[float, str, str]] = ()) -> None:
        """Stage samples (shape (7, n), rows in :data:`SIGNALS` order) and events
        to be written by :meth:`write_step` calls; the last step flushes."""
        if self._pending:
            raise RuntimeError("the previous block is still being written")
        block = np.array(block, dtype=np.float64)  # a copy: the caller may reuse its buffer
        if block.ndim != 2 or block.shape[0] != len(SIGNALS):
            raise ValueError(f"a block has shape ({len(SIGNALS)}, n), not {block.shape}")
        steps = []
        n = block.shape[1]
        if n:
            end = self.n_samples + n
            steps += [("signal", name, block[row], end) for row, name in enumerate(SIGNAL_NAMES)]
        if events:
            events = list(events)
            start = self.n_events
            self.n_events += len(events)
            steps += [("events", index, start, events) for index in range(3)]
        if steps:
            steps.append(("flush", n))
        self._pending = steps

    def write_step(self) -> bool:
        """Write one staged step; True when nothing is left to write."""
        if not self._pending:
            return True
        step = self._pending.pop(0)
        if step[0] == "signal":
            _, name, values, end = step
            _write_at(self._signal_ids[name], end - values.size, values)
        elif step[0] == "events":
            _, index, start, events = step
            self._write_event_field(index, start, events)
        else:
            self.n_samples += step[1]
            self._h5.flush()
        return not self._pending

    def write_all(self) -> None:
        """Finish the staged block."""
        while not self.write_step():
            pass

    def append(self, block: np.ndarray) -> None:
        """Append samples (shape (7, n), rows in :data:`SIGNALS` order) and flush."""
        self.write_all()
        self.stage(block)
        self.write_all()

    def event(self, t: float, code: str, text: str = "") -> None:
        """Record an event at run time ``t`` (s) now and flush: ``code`` a short word, ``text`` free."""
        self.write_all()
        start = self.n_events
        self.n_events += 1
        for index in range(3):
            self._write_event_field(index, start, [(t, code, text)])
        self._h5.flush()

    def _write_event_field(self, index: int, start: int, events: list[tuple[float, str, str]]) -> None:
        if index == 0:
            values = np.array([float(e[0]) for e in events], dtype=np.float64)
        else:
            values = np.array([str(e[index]) for e in events], dtype=_TEXT)
        _write_at(self._event_ds[index].id, start, values)

    def set_attrs(self, **attrs) -> None:
        """Set root attributes (dicts and lists as JSON)."""
        for name, value in attrs.items():
            self._h5.attrs[name] = to_json(value) if isinstance(value, (dict, list, tuple)) else value
        self._h5.flush()

    def set_metrics(self, metrics: dict) -> None:
        """Store the metrics (numbers) as attributes of the ``metrics`` group."""
        group = self._h5["metrics"]
        for name, value in metrics.items():
            group.attrs[name] = value
        self._h5.flush()

    def close(self, status: str, reason: str = "") -> None:
        """Final status (``complete``, ``aborted``, ``failed``) and reason; then close.
        Safe to call twice (the second call does nothing)."""
        if self.closed:
            return
        if status not in STATUSES[1:]:
            raise ValueError(f"final status must be one of {STATUSES[1:]}, not {status!r}")
        try:
            self.write_all()
            self._h5.attrs["status"] = status
            self._h5.attrs["reason"] = reason
            self._h5.attrs["finished"] = iso_utc(utc_now())
            self._h5.flush()
        finally:
            self.closed = True
            self._h5.close()

    def __enter__(self) -> RunFile:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if not self.closed:
            self.close("failed" if exc_type else "complete", f"{exc_type.__name__}: {exc}" if exc_type else "")


# reading -------------------------------------------------------------------
@dataclass
class RunRecord:
    """A run file read into memory."""

    path: Path
    attrs: dict  #: root attributes, JSON ones decoded (device, rig, protocol, controller)
    signals: dict[str, np.ndarray]  #: name -> 1-D float64 array, all of one length
    events: list[tuple[float, str, str]]  #: (t, code, text)
    metrics: dict = field(default_factory=dict)
    units: dict = field(default_factory=dict)  #: dataset name -> units

    @property
    def kind(self) -> str:
        return self.attrs.get("kind", "")

    @property
    def status(self) -> str:
        return self.attrs.get("status", "")

    @property
    def reason(self) -> str:
        return self.attrs.get("reason", "")

    @property
    def interrupted(self) -> bool:
        """True when the file still says ``running``: the writing process died."""
        return self.status == "running"

    @property
    def status_text(self) -> str:
        """``interrupted`` for a run whose writer died, else the status."""
        return "interrupted" if self.interrupted else self.status

    @property
    def ts(self) -> float:
        """The sample time (s), from the protocol description or the time signal."""
        ts = self.attrs.get("protocol", {}).get("ts") if isinstance(self.attrs.get("protocol"), dict) else None
        if ts:
            return float(ts)
        t = self.signals.get("t", np.empty(0))
        return float(np.median(np.diff(t))) if t.size > 1 else math.nan

    @property
    def test_window(self) -> tuple[int, int]:
        """The samples [start, stop) the metrics are over (the whole record if not given)."""
        window = self.attrs.get("test_window_samples")
        n = self.signals.get("t", np.empty(0)).size
        if isinstance(window, list) and len(window) == 2:
            return int(window[0]), min(int(window[1]), n)
        return 0, n

    def events_with(self, code: str) -> list[tuple[float, str, str]]:
        return [e for e in self.events if e[1] == code]


def _decode(value):
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, bytes):
        value = value.decode("utf-8", "replace")
    if isinstance(value, str):
        # h5py gives bytes that are not UTF-8 as lone surrogates ("surrogateescape"),
        # which no text file or terminal can take: replace them, as for bytes.
        try:
            value = value.encode("utf-8", "surrogateescape").decode("utf-8", "replace")
        except UnicodeEncodeError:
            value = value.encode("utf-8", "replace").decode("utf-8")
    return value


def open_run(path: Path) -> RunRecord:
    """Read a run file. An interrupted run (status ``running``) reads fine:
    its signals are cut to the length all of them reached. A file that is not
    a pservo run, or whose HDF5 structure is damaged: BadInput naming the file."""
    path = Path(path)
    if not path.is_file():
        raise BadInput(f"run file not found: {path}")
    try:
        h5 = h5py.File(path, "r")
    except OSError as exc:
        if "unable to lock file" in str(exc):  # HDF5 file locking: the writer is still running
            raise BadInput(f"{path} is being written by a run that is still going (the file is locked); "
                           "read it when the run has ended") from None
        raise BadInput(f"{path} is not a readable HDF5 run file ({_one_line(exc)})") from None
    try:
        with h5:
            return _read_run(h5, path)
    except BadInput:
        raise
    except (OSError, RuntimeError, KeyError, ValueError, TypeError, IndexError, MemoryError) as exc:
        # h5py's errors on damaged internals (a bad heap, an object header or
        # attribute message that does not decode, data past the end of the file)
        raise BadInput(f"{path} is not a readable HDF5 run file ({_one_line(exc)})") from None


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()).strip("'\"")
    return text or type(exc).__name__


def _read_run(h5: h5py.File, path: Path) -> RunRecord:
    schema = _decode(h5.attrs.get("schema", ""))
    if schema != SCHEMA:
        raise BadInput(f"{path} is not a pservo run file (schema {schema!r}, expected {SCHEMA!r})")
    attrs = {}
    for name, value in h5.attrs.items():
        name, value = _decode(name), _decode(value)  # a damaged name may not be UTF-8
        if name in JSON_ATTRS or (isinstance(value, str) and value[:1] in "{["):
            try:
                value = json.loads(value)
            except (json.JSONDecodeError, TypeError):
                pass
        attrs[name] = value
    for name, allowed in (("kind", KINDS), ("status", STATUSES)):
        if attrs.get(name) not in allowed:
            raise BadInput(f"{path}: damaged run file: {name} {attrs.get(name)!r} is not one of {', '.join(allowed)}")
    units = {}
    signals = {}
    group = h5.get("signals")
    if not isinstance(group, h5py.Group):
        raise BadInput(f"{path}: run file without a signals group")
    # Uncompressed: no dataset holds more than the file (a block beyond it at most,
    # from a writer killed between resizing and writing). A larger shape is damage.
    most = path.stat().st_size // 8 + (1 << 20)
    for name in group:
        ds = group[name]
        if not isinstance(ds, h5py.Dataset) or ds.ndim != 1 or ds.size > most:
            raise BadInput(f"{path}: damaged run file: signals/{name} is not a 1-D series the file can hold "
                           f"(shape {getattr(ds, 'shape', None)})")
        name = _decode(name)
        signals[name] = np.asarray(ds[()], dtype=np.float64)
        units[name] = _decode(ds.attrs.get("units", ""))
    if signals:
        # A writer killed between resizing two datasets leaves them unequal.
        n = min(a.size for a in signals.values())
        signals = {k: v[:n] for k, v in signals.items()}
    events = []
    group = h5.get("events")
    if isinstance(group, h5py.Group) and {"t", "code", "text"} <= set(group):
        ts = group["t"][()]
        codes = group["code"][()]
        texts = group["text"][()]
        n = min(len(ts), len(codes), len(texts))
        events = [(float(ts[i]), _decode(codes[i]), _decode(texts[i])) for i in range(n)]
    metrics = {}
    group = h5.get("metrics")
    if isinstance(group, h5py.Group):
        metrics = {_decode(k): _decode(v) for k, v in group.attrs.items() if k != "units"}
    return RunRecord(path=path, attrs=attrs, signals=signals, events=events, metrics=metrics, units=units)

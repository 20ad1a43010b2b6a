"""HDF5 run files (docs/CONTRACTS.md "Files"): one file per run, written while it goes.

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
:meth:`RunFile.stage` and :meth:`RunFile.write_step`). docs/CONTRACTS.md reports that such a file survived
61 of 61 ``kill -9`` and reopens with plain h5py, whereas ``libver="latest"``
without SWMR does not; so no ``libver`` is set here. ``status`` stays
``running`` until :meth:`RunFile.close`: a reader seeing ``running`` knows the
run was interrupted (:attr:`RunRecord.interrupted`).
"""

from __future__ import annotations

import datetime as _dt
import errno
import fcntl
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
STATUSES = ("running", "complete", "aborted", "failed", "recovered")  # recovered: pservo recover (store/recover.py)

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

#: samples per chunk when the writer is not told (the runner uses its block: at most 0.2 s of samples)
DEFAULT_CHUNK = 1024


def _size_text(n: int) -> str:
    return f"{n / 1e6:.2f} MB" if n >= 1e6 else f"{n / 1e3:.0f} kB"


def _errno_text(exc: OSError) -> str:
    name = errno.errorcode.get(exc.errno or 0, "")
    return f"{exc.strerror or exc} ({name})" if name else str(exc.strerror or exc)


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


def _create_unique(runs_dir: Path, kind: str, moment: _dt.datetime) -> tuple[Path, int]:
    """Create ``<UTC time>-<kind>.h5`` exclusively (``-2``, ``-3``... if taken): its path and fd."""
    stamp = moment.astimezone(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    for n in range(1, 1000):
        suffix = "" if n == 1 else f"-{n}"
        path = runs_dir / f"{stamp}-{kind}{suffix}.h5"
        try:
            # O_EXCL: fail if it exists (two runs in one second)
            return path, os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o644)
        except FileExistsError:
            continue
        except OSError as exc:
            raise BadInput(f"cannot write run file {path}: {exc.strerror or exc}") from None
    raise BadInput(f"cannot find a free run-file name in {runs_dir} for {stamp}-{kind}")


def free_bytes(folder: Path) -> int:
    """Bytes an unprivileged writer may still use in ``folder``'s file system."""
    st = os.statvfs(folder)
    return st.f_bavail * st.f_frsize


def _fallocate_keep_size(fd: int, offset: int, length: int) -> None:
    """Reserve disk blocks for [offset, offset + length) without changing the
    file's size (Linux ``fallocate(FALLOC_FL_KEEP_SIZE)``); OSError if refused."""
    global _libc_fallocate
    if _libc_fallocate is None:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        func = libc.fallocate
        func.argtypes = (ctypes.c_int, ctypes.c_int, ctypes.c_int64, ctypes.c_int64)
        _libc_fallocate = (func, ctypes)
    func, ctypes = _libc_fallocate
    if func(fd, 1, offset, length) != 0:  # 1 = FALLOC_FL_KEEP_SIZE
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err))


_libc_fallocate = None


#: the most metadata (chunk index nodes, object headers) a writer caches (bytes)
METADATA_CACHE_BYTES = 2 << 20


def _bound_metadata_cache(h5: h5py.File) -> None:
    config = h5.id.get_mdc_config()
    config.set_initial_size = True
    config.initial_size = min(config.initial_size, METADATA_CACHE_BYTES)
    config.min_size = min(config.min_size, METADATA_CACHE_BYTES)
    config.max_size = METADATA_CACHE_BYTES
    h5.id.set_mdc_config(config)


class StorageFault(Exception):
    """The run file cannot take more data (a write failed, the disk is full, the
    file was removed); the message names the file and the cause."""


class _GuardedIO:
    """The run file's bytes as a file object for h5py's ``fileobj`` driver.

    Why not HDF5's own (sec2) driver: once one of its writes fails (ENOSPC,
    EIO), HDF5's caches no longer match the disk, the next flush or close may
    crash the process (seen: segmentation faults and bus errors on a full
    tmpfs), and a flush cut in the middle leaves an index pointing past the
    end of the file ("addr overflow") or at chunks never written (zeros).
    Here:

    - HDF5's writes are held in memory until the writer's flush is complete
      (:meth:`commit`, at most 0.2 s of run time later). They then go to disk
      new space first (the new chunks and index nodes, past the end of what is
      on disk, which nothing on disk points to yet), the metadata rewritten in
      place last (object headers, index nodes, the superblock's end of file).
      A write that fails among the new space leaves the file on disk exactly
      as it was after the previous flush: readable, with everything flushed
      before. Only a failure among the last in-place writes (a few hundred
      bytes; a dying disk, EIO) can still damage the file.
    - A write never fails as far as HDF5 knows: after the first error
      (:attr:`error`) nothing more reaches the disk; the writes stay in memory,
      where reads find them, so HDF5 stays consistent and closes cleanly.
    - Space is reserved ahead (``fallocate`` with KEEP_SIZE: the file's size
      does not change, a reader sees nothing of it): :meth:`reserve` keeps at
      least ``ahead`` bytes beyond the end of the data and says when it cannot
      (the disk is filling up) while the reserve still holds the run's last
      writes. So HDF5's writes do not meet ENOSPC in practice.
    - Writes are whole (a short write is continued); ``truncate`` is applied
      only at :meth:`finish` (HDF5 asks for it at every flush; the reserve needs
      the blocks past the end).
    """

    def __init__(self, fd: int, path: Path):
        self.fd = fd
        self.path = path
        self.pos = 0
        self.size = os.fstat(fd).st_size  # the end of the data HDF5 wrote (its EOF)
        self.on_disk = self.size  # the end of what is committed to disk
        self.reserved = self.size  # blocks reserved up to here
        self.eoa = None  # the size HDF5 last asked to truncate to
        self.error: OSError | None = None
        self.can_reserve = True
        self._pending: list[tuple[int, bytes]] = []  # (offset, bytes) not on disk yet, in order
        st = os.fstat(fd)
        self._ident = (st.st_dev, st.st_ino)

    # the file-object interface h5py's fileobj driver calls -------------------
    def seek(self, pos: int, whence: int = 0) -> int:
        self.pos = pos if whence == 0 else (self.pos + pos if whence == 1 else self.size + pos)
        return self.pos

    def tell(self) -> int:
        return self.pos

    def readinto(self, buf) -> int:
        view = memoryview(buf).cast("B")
        n = len(view)
        got = 0
        if self.pos < self.on_disk:
            try:
                data = os.pread(self.fd, min(n, self.on_disk - self.pos), self.pos)
            except OSError:
                data = b""
            got = len(data)
            view[:got] = data
        view[got:] = bytes(n - got)
        for start, chunk in self._pending:  # later writes win
            lo, hi = max(start, self.pos), min(start + len(chunk), self.pos + n)
            if lo < hi:
                view[lo - self.pos:hi - self.pos] = chunk[lo - start:hi - start]
        self.pos += n
        return n

    def read(self, size: int = -1) -> bytes:
        buf = bytearray(max(0, self.size - self.pos) if size is None or size < 0 else size)
        self.readinto(buf)
        return bytes(buf)

    def write(self, buf) -> int:
        data = bytes(memoryview(buf).cast("B"))
        self._pending.append((self.pos, data))
        self.pos += len(data)
        self.size = max(self.size, self.pos)
        return len(data)

    def truncate(self, size: int | None = None) -> int:
        self.eoa = self.pos if size is None else int(size)
        return self.eoa

    def flush(self) -> None:
        pass  # the writer commits when its flush is complete (commit)

    def commit(self) -> None:
        """Put the held writes on disk: new space first, in-place rewrites last."""
        if self.error is not None or not self._pending:
            return
        edge = self.on_disk
        fresh, rewrite = [], []
        for start, data in self._pending:
            end = start + len(data)
            if end <= edge:
                rewrite.append((start, data))
            elif start >= edge:
                fresh.append((start, data))
            else:
                rewrite.append((start, data[:edge - start]))
                fresh.append((edge, data[edge - start:]))
        # The superblock (the first bytes: the end of file HDF5 trusts) first among the
        # rewrites, so that the rest of the metadata never points past it.
        rewrite.sort(key=lambda item: item[0] >= 512)
        try:
            for start, data in (*fresh, *rewrite):
                done = 0
                while done < len(data):
                    done += os.pwrite(self.fd, data[done:], start + done)
        except OSError as exc:
            self.error = exc  # from now on nothing reaches the disk; the writes stay readable here
            return
        self._pending = []
        self.on_disk = max(self.on_disk, self.size)

    # the writer's side ---------------------------------------------------------
    def reserve(self, ahead: int) -> None:
        """Keep ``ahead`` bytes reserved past the data; StorageFault if the disk has no room."""
        if not self.can_reserve or self.error is not None or self.reserved >= self.size + ahead:
            return
        start = max(self.reserved, self.size)
        want = self.size + 2 * ahead
        try:
            try:
                _fallocate_keep_size(self.fd, start, want - start)
            except OSError as exc:
                if exc.errno != errno.ENOSPC:
                    raise
                want = self.size + ahead  # the least that still keeps the margin
                _fallocate_keep_size(self.fd, start, want - start)
        except OSError as exc:
            if exc.errno in (errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL):
                self.can_reserve = False  # this file system cannot reserve: the free-space check stays
                return
            raise StorageFault(f"the disk holding the run file {self.path} is full ({exc.strerror}); "
                               f"{free_bytes(self.path.parent) / 1e3:.0f} kB free") from None
        self.reserved = want

    def removed(self) -> bool:
        """The path no longer names the file being written (deleted or replaced)."""
        try:
            st = os.stat(self.path)
        except OSError:
            return True
        return (st.st_dev, st.st_ino) != self._ident

    def finish(self) -> None:
        """After HDF5 closed: its last writes committed, the file cut to HDF5's end
        (the reserve released), closed."""
        try:
            self.commit()
            if self.error is None:
                end = self.eoa if self.eoa is not None else self.size
                # Growing by one byte, then cutting back, frees the blocks reserved past the end on
                # every file system (a truncate to the same size may keep them).
                os.ftruncate(self.fd, end + 1)
                os.ftruncate(self.fd, end)
        except OSError:
            pass
        finally:
            os.close(self.fd)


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


def estimate_bytes(samples: int, events: int = 0, header_bytes: int = 0, chunk: int = DEFAULT_CHUNK) -> int:
    """An upper bound of the size (bytes) of a run file of ``samples`` samples
    and ``events`` events: the signals uncompressed (8 bytes per value; the
    compression only makes them smaller), the chunk index (measured: under 64
    bytes per chunk of a signal), the events (under 300 bytes each), the
    header's descriptions and 40 kB of HDF5 structure."""
    chunks = -(-int(samples) // max(1, int(chunk))) * len(SIGNALS)
    return int(samples) * len(SIGNALS) * 8 + 64 * chunks + 300 * int(events) + int(header_bytes) + 40_000


def reserve_bytes(chunk: int, batch_bytes: int = 0) -> int:
    """Bytes the writer keeps reserved past the data (see :class:`_GuardedIO`): the
    next write (``batch_bytes`` of samples, new chunks of every signal, index
    nodes, events in the heap) and the run's last writes (the centring sample,
    the stop event, metrics, status), twice over."""
    block = max(int(batch_bytes), len(SIGNALS) * int(chunk) * 8) + len(SIGNALS) * (int(chunk) * 8 + 1024) + 16_384
    return 2 * block + 65_536


class RunFile:
    """The writer of one run file.

    Create it with :meth:`create` (picks the name), :meth:`append` blocks of
    samples, add :meth:`event`\\ s, :meth:`set_metrics`, then :meth:`close` with
    the final status and reason. Every append and event is flushed to disk.

    Storage faults (module docstring "Storage faults"): :meth:`check_storage`
    raises :class:`StorageFault` when the file cannot take more (a failed
    write, the disk about to fill, the file removed); :attr:`fault` then names
    the cause and :meth:`close` writes nothing more to a file that failed.
    """

    def __init__(self, h5: h5py.File, path: Path, io: _GuardedIO | None = None, chunk: int = DEFAULT_CHUNK,
                 batch_bytes: int = 0):
        self._h5 = h5
        self._io = io
        self.path = Path(path)
        self.n_samples = 0
        self.n_events = 0
        self.closed = False
        self.fault: str | None = None  #: why the file could take no more (None: it could)
        self._pending: list = []
        self.reserve_bytes = reserve_bytes(chunk, batch_bytes)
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
        chunk: int | None = None,
        compress: bool = True,
        expected_samples: int | None = None,
        expected_events: int = 0,
        batch_bytes: int = 0,
    ) -> RunFile:
        """A new run file in ``runs_dir`` with status ``running``, flushed to disk.

        ``attrs``: extra root attributes (numbers or strings; dicts and lists are
        stored as JSON). ``chunk``: samples per chunk of every signal (the runner
        gives its block, so that each chunk is written once); ``compress``:
        deflate (level 1) with byte shuffle on the signals. ``expected_samples``:
        refuse (BadInput) before creating anything when a file of that many
        samples (:func:`estimate_bytes`) would not fit in the free space.
        ``batch_bytes``: the most sample bytes one write carries (the reserve kept ahead).
        """
        if kind not in KINDS:
            raise BadInput(f"unknown run kind {kind!r}; expected one of {', '.join(KINDS)}")
        runs_dir = ensure_runs_dir(runs_dir)
        chunk = DEFAULT_CHUNK if chunk is None else max(1, int(chunk))
        header = [to_json(v) for v in (device, rig, protocol, controller, attrs or {})] + [command_line]
        header_bytes = sum(len(text.encode("utf-8", "replace")) for text in header)
        if expected_samples is not None:
            # one write never carries more than the whole run's samples
            batch_bytes = min(int(batch_bytes), int(expected_samples) * len(SIGNALS) * 8)
            data_bytes = estimate_bytes(expected_samples, expected_events, header_bytes, chunk)
            spare = reserve_bytes(chunk, batch_bytes)
            need = data_bytes + spare
            free = free_bytes(runs_dir)
            if need > free:
                raise BadInput(
                    f"the run file needs up to {_size_text(need)} ({_size_text(data_bytes)} for {expected_samples} "
                    f"samples of {len(SIGNALS)} signals, uncompressed, and {_size_text(spare)} kept in reserve for "
                    f"its last writes) but {runs_dir} has {_size_text(free)} free: refused before moving; "
                    "free some space, use --runs on another disk, or shorten the run")
        started = utc_now()
        path, fd = _create_unique(runs_dir, kind, started)
        io = None
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # readers see "still being written", as with HDF5's lock
            except OSError:
                pass
            io = _GuardedIO(fd, path)
            # Bounded caches: HDF5 2.0 keeps up to 8 MB of chunks per dataset (7 signals: 56 MB)
            # and up to 32 MB of metadata; a run writes each chunk once and never reads it back.
            h5 = h5py.File(io, "w", rdcc_nbytes=max(262_144, 4 * chunk * 8), rdcc_nslots=521, rdcc_w0=1.0)
            _bound_metadata_cache(h5)
        except BaseException as exc:
            os.close(fd)
            path.unlink(missing_ok=True)
            if isinstance(exc, OSError):
                raise BadInput(f"cannot write run file {path}: {_one_line(exc)}") from None
            raise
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
            options = dict(compression="gzip", compression_opts=1, shuffle=True) if compress else {}
            for name, unit in SIGNALS:
                ds = signals.create_dataset(name, shape=(0,), maxshape=(None,), dtype="f8", chunks=(chunk,),
                                            **options)
                ds.attrs["units"] = unit
            events = h5.create_group("events")
            text = h5py.string_dtype("utf-8")
            for name, dtype, unit in (("t", "f8", "s"), ("code", text, "text"), ("text", text, "text")):
                ds = events.create_dataset(name, shape=(0,), maxshape=(None,), dtype=dtype, chunks=(64,))
                ds.attrs["units"] = unit
            metrics = h5.create_group("metrics")
            metrics.attrs["units"] = to_json(METRIC_UNITS)
            h5.flush()
            io.commit()
            run = cls(h5, path, io, chunk, batch_bytes)
            run.check_storage()
        except BaseException as exc:
            h5.close()
            io.finish()
            path.unlink(missing_ok=True)
            if isinstance(exc, StorageFault):
                raise BadInput(f"{exc}: refused before moving") from None
            raise
        return run

    def _flush(self) -> None:
        self._h5.flush()
        if self._io is not None:
            self._io.commit()

    # storage faults -----------------------------------------------------------
    def check_storage(self) -> None:
        """StorageFault (and :attr:`fault` set) if the file cannot take more:
        a write failed, it was removed, or the disk has no room for the reserve
        (then the reserve still holds the run's last writes)."""
        if self.fault is not None:
            raise StorageFault(self.fault)
        io = self._io
        if io is None:
            return
        if io.error is not None:
            self.fault = f"writing the run file {self.path} failed: {_errno_text(io.error)}"
        elif io.removed():
            self.fault = f"the run file {self.path} was removed or replaced while the run was writing it"
        else:
            try:
                io.reserve(self.reserve_bytes)
            except StorageFault as exc:
                self.fault = str(exc)
        if self.fault is not None:
            raise StorageFault(self.fault)

    @property
    def writable(self) -> bool:
        """The file can still take its last writes (no failed write, not removed)."""
        io = self._io
        return io is None or (io.error is None and not io.removed())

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
            self._flush()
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
        self._flush()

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
        self._flush()

    def set_metrics(self, metrics: dict) -> None:
        """Store the metrics (numbers) as attributes of the ``metrics`` group."""
        group = self._h5["metrics"]
        for name, value in metrics.items():
            group.attrs[name] = value
        self._flush()

    def close(self, status: str, reason: str = "") -> None:
        """Final status (``complete``, ``aborted``, ``failed``) and reason; then close.
        Safe to call twice (the second call does nothing). A file that cannot
        take more (:attr:`writable` false) is closed without writing: what is
        on disk stays as it was."""
        if self.closed:
            return
        if status not in STATUSES[1:]:
            raise ValueError(f"final status must be one of {STATUSES[1:]}, not {status!r}")
        try:
            if self.writable:
                self.write_all()
                self._h5.attrs["status"] = status
                self._h5.attrs["reason"] = reason
                self._h5.attrs["finished"] = iso_utc(utc_now())
                self._flush()
        finally:
            self.closed = True
            self._pending = []
            try:
                self._h5.close()
            finally:
                if self._io is not None:
                    self._io.finish()
        if self._io is not None and self._io.error is not None and self.fault is None:
            self.fault = f"writing the run file {self.path} failed: {_errno_text(self._io.error)}"

    def abandon(self) -> None:
        """Let go of the file as a killed writer would: nothing more is written
        (the status stays ``running``), the lock is released. For tests."""
        if self.closed:
            return
        self.closed = True
        if self._io is not None:
            self._io.error = self._io.error or OSError(0, "abandoned")
        try:
            self._h5.close()
        finally:
            if self._io is not None:
                os.close(self._io.fd)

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

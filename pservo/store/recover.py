"""Salvage a truncated or damaged run file (``pservo recover FILE``).

A run file cut short (a copy that stopped, a disk that filled up under
another writer, a file system that lost its tail) no longer opens: its
superblock says the file ends at an address past the bytes there are.
What is left is mostly intact, because the writer appends: the superblock,
the object headers and the first index nodes come first, the signals' chunks
and later index nodes follow in the order they were written.

:func:`recover` reads the file through a view that has its missing tail as
zeros (nothing is copied or changed), then for every signal walks its chunks
in order (HDF5's chunk index: ``H5Dget_chunk_info_by_coord``) and keeps each
one that lies wholly within the bytes on disk and reads back, up to the first
that does not. All signals are cut to the length they all reached (a run
file's signals are of one length). Events up to the last sample kept,
attributes and metrics are copied where they can be read.

The result is a new, valid run file (never the damaged one changed) with
status ``recovered``, the reason saying what was kept, and the root
attribute ``recovered_from`` (JSON: the file, its size, the samples kept and
the samples its index held). See docs/run-file.md.
"""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import h5py
import numpy as np

from pservo.errors import BadInput
from pservo.store.runfile import JSON_ATTRS, SCHEMA, SIGNALS, iso_utc, to_json, utc_now

_SIGNATURE = b"\x89HDF\r\n\x1a\n"


class _PaddedReader:
    """A read-only view of a file that is ``eoa`` bytes long: the bytes past its
    real end read as zeros (for h5py's ``fileobj`` driver)."""

    def __init__(self, fd: int, real: int, eoa: int):
        self.fd, self.real, self.size, self.pos = fd, real, max(real, eoa), 0

    def seek(self, pos: int, whence: int = 0) -> int:
        self.pos = pos if whence == 0 else (self.pos + pos if whence == 1 else self.size + pos)
        return self.pos

    def tell(self) -> int:
        return self.pos

    def readinto(self, buf) -> int:
        view = memoryview(buf).cast("B")
        n = len(view)
        got = 0
        if self.pos < self.real:
            data = os.pread(self.fd, min(n, self.real - self.pos), self.pos)
            got = len(data)
            view[:got] = data
        view[got:] = bytes(n - got)
        self.pos += n
        return n

    def read(self, size: int = -1) -> bytes:
        buf = bytearray(max(0, self.size - self.pos) if size is None or size < 0 else size)
        self.readinto(buf)
        return bytes(buf)

    def write(self, buf) -> int:
        raise OSError("read-only")

    def truncate(self, size=None) -> int:
        return self.size

    def flush(self) -> None:
        pass


def _end_of_file_address(head: bytes) -> int:
    """The end of file the superblock (version 0 or 1, as pservo writes) records."""
    if head[:8] != _SIGNATURE:
        raise BadInput("it does not start with the HDF5 signature: not an HDF5 file, or its start is lost")
    version, offsets = head[8], head[13]
    if version not in (0, 1) or offsets != 8:
        raise BadInput(f"its HDF5 superblock is version {version} with {offsets}-byte addresses; "
                       "pservo writes version 0 with 8-byte ones")
    at = 24 if version == 0 else 28
    base, _free, eoa = struct.unpack_from("<QQQ", head, at)
    return base + eoa


def _salvage_signal(ds: h5py.Dataset, real: int) -> tuple[np.ndarray, int]:
    """The leading chunks of ``ds`` that lie within the file's ``real`` bytes and
    read back; (values, samples its index and shape claimed)."""
    n = int(ds.shape[0])
    chunk = int(ds.chunks[0]) if ds.chunks else n
    kept = []
    k0 = 0
    while k0 < n:
        k1 = min(n, k0 + chunk)
        try:
            info = ds.id.get_chunk_info_by_coord((k0,))
        except Exception:
            break
        if info.byte_offset is None or info.byte_offset + info.size > real:
            break
        try:
            values = np.asarray(ds[k0:k1], dtype=np.float64)
        except Exception:
            break
        kept.append(values)
        k0 = k1
    return (np.concatenate(kept) if kept else np.empty(0)), n


def recover(path: Path, out: Path | None = None) -> tuple[Path, dict]:
    """Salvage run file ``path`` into ``out`` (default ``<name>-recovered.h5``
    beside it); returns (the new file, what was kept). BadInput when nothing
    can be salvaged, with the reason."""
    from pservo.store.atomic import write_atomic

    path = Path(path)
    if not path.is_file():
        raise BadInput(f"run file not found: {path}")
    out = Path(out) if out is not None else path.with_name(f"{path.stem}-recovered.h5")
    if out.resolve() == path.resolve():
        raise BadInput(f"recover writes a new file: {out} is the damaged file itself")
    fd = os.open(path, os.O_RDONLY)
    try:
        real = os.fstat(fd).st_size
        head = os.pread(fd, 96, 0)
        if len(head) < 56:
            raise BadInput(f"cannot recover {path}: only {real} bytes left, not even the HDF5 superblock; "
                           "nothing of the run can be read")
        try:
            eoa = _end_of_file_address(head)
        except BadInput as exc:
            raise BadInput(f"cannot recover {path}: {exc}") from None
        try:
            h5 = h5py.File(_PaddedReader(fd, real, eoa), "r")
        except Exception as exc:
            raise BadInput(f"cannot recover {path}: its HDF5 structure does not open even with the missing "
                           f"{max(0, eoa - real)} bytes as zeros ({' '.join(str(exc).split())})") from None
        with h5:
            attrs = {}
            try:
                for key in h5.attrs:
                    try:
                        attrs[key] = h5.attrs[key]
                    except Exception:
                        continue
            except Exception:
                pass
            if str(_text(attrs.get("schema", ""))) != SCHEMA:
                raise BadInput(f"cannot recover {path}: it is not a pservo run file "
                               f"(schema {_text(attrs.get('schema', ''))!r}, expected {SCHEMA!r})")
            signals, claimed = {}, {}
            group = h5.get("signals")
            for name, _unit in SIGNALS:
                try:
                    values, n = _salvage_signal(group[name], real)
                except Exception:
                    values, n = np.empty(0), 0
                signals[name], claimed[name] = values, n
            n = min(v.size for v in signals.values())
            if n == 0:
                raise BadInput(
                    f"cannot recover {path}: {real} of its {eoa} bytes are left and the chunk index of its signals "
                    "cannot locate one whole chunk of every signal in them (the old HDF5 format's index moves the "
                    "first entries into nodes written later, which are in the part lost); see docs/run-file.md")
            signals = {k: v[:n] for k, v in signals.items()}
            t_last = float(signals["t"][-1])
            events = _salvage_events(h5, t_last)
            metrics = {}
            try:
                metrics = {k: h5["metrics"].attrs[k] for k in h5["metrics"].attrs}
            except Exception:
                pass
    finally:
        os.close(fd)

    before = _text(attrs.get("status", ""))
    found = max(claimed.values())
    summary = {"file": str(path), "bytes": real, "bytes_expected": eoa, "samples_kept": n,
               "samples_in_index": found, "status_before": before, "events_kept": len(events),
               "recovered": iso_utc(utc_now())}
    reason = (f"recovered from {path.name} ({real} of {eoa} bytes): {n} of {found} samples "
              f"({n / max(found, 1):.1%}) up to t = {t_last:.6g} s, {len(events)} events"
              + (f"; it was {before}" + (f": {_text(attrs.get('reason', ''))}" if _text(attrs.get('reason', '')) else "")
                 if before else ""))

    def write(tmp: Path) -> None:
        with h5py.File(tmp, "w") as new:
            for key, value in attrs.items():
                if key in ("status", "reason"):
                    continue
                try:
                    new.attrs[key] = value
                except Exception:
                    continue
            new.attrs["status"] = "recovered"
            new.attrs["reason"] = reason
            new.attrs["recovered_from"] = to_json(summary)
            if not new.attrs.get("finished", ""):
                new.attrs["finished"] = ""
            for key in ("kind", "started", "seed", "command_line", *JSON_ATTRS):
                if key not in new.attrs:
                    new.attrs[key] = "" if key != "seed" else -1
            group = new.create_group("signals")
            for name, unit in SIGNALS:
                ds = group.create_dataset(name, data=signals[name], maxshape=(None,), chunks=True)
                ds.attrs["units"] = unit
            group = new.create_group("events")
            text = h5py.string_dtype("utf-8")
            for i, (name, dtype, unit) in enumerate((("t", "f8", "s"), ("code", text, "text"), ("text", text, "text"))):
                column = [e[i] for e in events]
                ds = group.create_dataset(name, data=np.array(column, dtype=dtype) if column else np.empty(0, dtype),
                                          maxshape=(None,), chunks=(64,))
                ds.attrs["units"] = unit
            group = new.create_group("metrics")
            for key, value in metrics.items():
                group.attrs[key] = value

    write_atomic(out, write, "the recovered run file")
    return out, summary


def _text(value) -> str:
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    if isinstance(value, np.generic):
        value = value.item()
    return str(value)


def _salvage_events(h5: h5py.File, t_last: float) -> list[tuple[float, str, str]]:
    """The events readable in order, up to the last sample kept."""
    group = h5.get("events")
    if not isinstance(group, h5py.Group):
        return []
    out = []
    try:
        n = min(group[name].shape[0] for name in ("t", "code", "text"))
    except Exception:
        return []
    for i in range(n):
        try:
            t = float(group["t"][i])
            code = _text(group["code"][i])
            text = _text(group["text"][i])
        except Exception:
            break
        if not np.isfinite(t) or t > t_last + 1e-9 or not code:  # an event always has a code: else lost text
            break
        out.append((t, code, text))
    return out


def describe(summary: dict) -> str:
    return json.dumps(summary)

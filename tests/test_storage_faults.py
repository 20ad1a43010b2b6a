"""Storage faults during a run (issue 10): a real small file system (a 1 MiB
tmpfs, mounted here when the test may; skipped with the reason otherwise) at
several fill levels, a write that fails (EIO), a disk that fills up without
the writer's reservation, and the run file removed under the run.

What must hold every time: no crash; exit 1 with one line naming the file and
the cause (or exit 2 before anything moves when the file cannot fit); every
sample flushed before the fault readable with plain h5py; the valve centred
on the device first; the file says why it stopped when it can take the write.
"""

from __future__ import annotations

import errno
import os
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

import pservo.store.runfile as runfile_mod
from pservo.runner import run_track
from pservo.store.runfile import open_run

PSERVO = [sys.executable, "-m", "pservo"]


@pytest.fixture
def small_fs(tmp_path):
    """A 1 MiB tmpfs at tmp_path/fs (root and mount(2) needed)."""
    where = tmp_path / "fs"
    where.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1M", "tmpfs", str(where)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here: {(done.stderr or done.stdout).strip() or 'mount failed'}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True)


def _fill(where: Path, name: str, kb: int | None) -> None:
    """A filler file of ``kb`` kB, or (None) as big as the file system lets it grow."""
    with open(where / name, "wb", buffering=0) as f:
        if kb is not None:
            f.write(b"\0" * (kb * 1024))
            return
        for size in (65536, 4096, 512, 1):
            try:
                while True:
                    f.write(b"\0" * size)
            except OSError as exc:
                assert exc.errno == errno.ENOSPC


def _valid_signals(path: Path) -> dict:
    with h5py.File(path, "r") as h5:  # plain h5py
        sig = {name: h5["signals"][name][:] for name in h5["signals"]}
        attrs = dict(h5.attrs)
    n = {v.size for v in sig.values()}
    assert len(n) == 1, f"signals of unequal length {n}"
    return sig | {"attrs": attrs}


@pytest.mark.parametrize("filler_kb", [300, 600, 850])
def test_a_run_that_cannot_fit_is_refused_before_moving(small_fs, filler_kb):
    _fill(small_fs, "filler", filler_kb)
    runs = small_fs / "runs"
    done = subprocess.run([*PSERVO, "--runs", str(runs), "-q", "--seed", "1", "track", "--ref", "sine",
                           "--controller", "4"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "refused before moving" in lines[0] and "MB" in lines[0] and "free" in lines[0]
    assert done.stdout == "" and list(runs.iterdir()) == []


@pytest.mark.parametrize("filler_kb,duration", [(300, "30"), (600, "20")])
def test_disk_filled_during_a_run_stops_it_cleanly(small_fs, filler_kb, duration):
    """Another writer fills the disk while a paced run writes: the run stops
    within a block, the valve centred, exit 1 with one line; the file (whose
    reserve still holds the last writes) is readable, failed, and says why."""
    _fill(small_fs, "filler", filler_kb)
    runs = small_fs / "runs"
    # 10 ms samples: a slow data rate, so that the run fits at the start and the filler comes first
    proc = subprocess.Popen([*PSERVO, "--runs", str(runs), "-q", "--seed", "2", "--realtime", "track", "--ref",
                             "sine", "--controller", "4", "--ts", "0.01", "--duration", duration],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        path = None
        while path is None and time.monotonic() < deadline:
            found = list(runs.glob("*.h5")) if runs.is_dir() else []
            if found:
                path = found[0]
            elif proc.poll() is not None:
                pytest.fail(f"pservo ended before its run file appeared: {proc.communicate()}")
            else:
                time.sleep(0.02)
        assert path is not None
        # some blocks on disk first, then fill the disk to the last byte
        while True:
            try:
                with h5py.File(path, "r", locking=False) as h5:
                    before = h5["signals/t"].shape[0]
            except OSError:
                before = 0
            if before >= 50 or proc.poll() is not None:
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the run ended before the disk could be filled"
        _fill(small_fs, "filler2", None)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and "full" in lines[0], err
    assert out.strip() == str(path)
    sig = _valid_signals(path)
    attrs = sig.pop("attrs")
    assert attrs["status"] == "failed" and "full" in attrs["reason"] and str(path) in attrs["reason"]
    t = sig["t"]
    assert t.size >= before
    np.testing.assert_allclose(t, np.arange(t.size) * 0.01, rtol=0, atol=1e-9)  # nothing lost or zeroed
    assert sig["valve"][-1] == 5.0 and np.isfinite(sig["position"]).all() and (sig["position"] > 0.1).all()
    rec = open_run(path)
    assert rec.events[-1][1] == "stop" and rec.events[-1][0] == pytest.approx(t[-1])


class _Watched:
    """A sim device that logs its valve commands and, through ``log``, the run file's writes."""

    def __init__(self):
        from pservo.devices import open_device

        self.dev = open_device("sim", None, 3)
        self.log = []
        centre = self.dev.centre

        def centred():
            self.log.append("centre")
            centre()

        self.dev.centre = centred


def _track(runs, watched: _Watched | None = None, duration=3.0, **kw):
    device = watched.dev if watched is not None else "sim"
    return run_track("sine", "4", duration=duration, device=device, runs_dir=runs, seed=3, **kw)


def _eio_in_new_space(after_bytes: int, log: list | None = None):
    """os.pwrite that fails with EIO on every write into new space (past the
    file's end on disk) once the file holds ``after_bytes``: a disk refusing new blocks."""
    real = os.pwrite

    def pwrite(fd, data, offset):
        size = os.fstat(fd).st_size
        if size >= after_bytes and offset >= size:
            if log is not None:
                log.append("write failed")
            raise OSError(errno.EIO, os.strerror(errno.EIO))
        return real(fd, data, offset)

    return pwrite


def test_a_failing_write_stops_the_run_and_keeps_what_was_flushed(tmp_path, monkeypatch):
    """EIO on a write into new space once 2 MB are on disk (a simulation writes at most 1.1 MB at once): the run stops at
    the end of that block, the file is not touched again; what was on disk
    before reads with plain h5py (the status could not be written: interrupted)."""
    real = os.pwrite
    watched = _Watched()
    pwrite = _eio_in_new_space(2_000_000, watched.log)

    monkeypatch.setattr(runfile_mod.os, "pwrite", pwrite)
    result = _track(tmp_path, watched, duration=60.0)
    monkeypatch.setattr(runfile_mod.os, "pwrite", real)
    # the loop stopped at the end of the block whose write failed, then centred the valve
    assert watched.log[0] == "write failed" and "centre" in watched.log
    assert watched.dev.last_command_v == 5.0
    assert result.status == "failed" and "Input/output error (EIO)" in result.reason, (result.status, result.reason)
    assert str(result.path) in result.reason and result.storage_fault
    assert result.summary["samples"] < 60000  # it stopped, before the end of the plan
    sig = _valid_signals(result.path)
    attrs = sig.pop("attrs")
    assert attrs["status"] == "running"  # the file could not take the status: it says "interrupted"
    t = sig["t"]
    assert t.size > 0
    np.testing.assert_allclose(t, np.arange(t.size) * 1e-3, rtol=0, atol=1e-12)
    assert open_run(result.path).interrupted


def test_cli_one_line_for_a_failing_write(tmp_path):
    code = (
        "import errno, os, sys\n"
        "import pservo.store.runfile as m\n"
        "from tests.test_storage_faults import _eio_in_new_space\n"
        "m.os.pwrite = _eio_in_new_space(2_000_000)\n"
        "from pservo.cli.main import main\n"
        f"sys.argv = ['pservo', '--runs', {str(tmp_path)!r}, '--seed', '1', 'track', '--ref', 'sine', '--controller', '4', '--duration', '60']\n"
        "main()\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                          cwd=Path(__file__).resolve().parent.parent)
    assert done.returncode == 1, done.stderr
    lines = done.stderr.strip().splitlines()
    path = Path(done.stdout.strip())
    assert len(lines) == 1 and str(path) in lines[0] and "EIO" in lines[0]
    assert _valid_signals(path)["t"].size > 0


def test_disk_full_without_a_reservation_is_still_safe(small_fs, monkeypatch):
    """A file system that cannot reserve (no fallocate) fills up under the run:
    HDF5's writes then meet ENOSPC for real. No crash; the run stops, the valve
    centred; the file keeps every block written before the fault."""

    def no_fallocate(fd, offset, length):
        raise OSError(errno.EOPNOTSUPP, os.strerror(errno.EOPNOTSUPP))

    monkeypatch.setattr(runfile_mod, "_fallocate_keep_size", no_fallocate)
    monkeypatch.setattr(runfile_mod, "free_bytes", lambda folder: 1 << 40)  # the preflight believes it fits
    _fill(small_fs, "filler", 700)  # 324 kB left: the header and a few writes
    runs = small_fs / "runs"
    result = _track(runs, duration=60.0)
    assert result.status == "failed" and "No space left on device (ENOSPC)" in result.reason, result.reason
    sig = _valid_signals(result.path)
    t = sig["t"]
    np.testing.assert_allclose(t, np.arange(t.size) * 1e-3, rtol=0, atol=1e-12)
    assert result.summary["samples"] < 60000


def test_run_file_removed_under_the_run(tmp_path):
    seen = {}

    def progress(p):
        if p.t_s >= 1.0 and not seen:
            path = next(tmp_path.glob("*.h5"))
            seen["path"], seen["t"] = path, p.t_s
            path.unlink()

    result = _track(tmp_path, progress=progress)
    assert result.status == "failed" and "removed" in result.reason and str(seen["path"]) in result.reason
    # noticed at the loop's next write (a simulation writes every 0.2 s of wall time) or its stop
    assert seen["t"] < result.summary["duration_s"]
    assert not seen["path"].exists()

"""`pservo recover`: real run files (a simulated track run, and a compressed
file as a paced run writes it) cut at several points; the new file is a
valid run file marked recovered whose signals are exactly the original's
first samples, every whole chunk still in the file kept."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from pservo.errors import BadInput
from pservo.runner import run_track
from pservo.store.recover import recover
from pservo.store.runfile import SIGNAL_NAMES, RunFile, open_run


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory) -> Path:
    runs = tmp_path_factory.mktemp("runs")
    return run_track("sine", "4", duration=10.0, device="sim", runs_dir=runs, seed=11).path


@pytest.fixture(scope="module")
def compressed_run(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("compressed")
    run = RunFile.create(folder, "track", device={"kind": "sim"}, rig={}, protocol={"ts": 1e-3}, controller={},
                         seed=1, chunk=189, compress=True)
    rng = np.random.default_rng(1)
    n = 12000
    k = np.arange(n)
    data = np.vstack([k * 1e-3, 0.3 + 0.1 * np.sin(k * 1e-3), 0.3 + 1e-5 * np.round(rng.normal(0, 100, n)),
                      5 + rng.normal(0, 0.1, n), np.full(n, 6e5), np.full(n, 5e5), rng.uniform(0, 5e-5, n)])
    for k0 in range(0, n, 189):
        run.append(data[:, k0:k0 + 189])
    run.event(1.0, "phase", "test")
    run.close("complete")
    return run.path


def _cut(src: Path, fraction: float, folder: Path) -> Path:
    data = src.read_bytes()
    out = folder / f"cut-{fraction}.h5"
    out.write_bytes(data[: int(len(data) * fraction)])
    return out


def _whole_chunks_before(src: Path, cut: int) -> int:
    """From the intact file's own index: the samples of every signal whose leading
    chunks lie wholly before byte ``cut`` (the least over the signals)."""
    with h5py.File(src, "r") as h5:
        least = None
        for name in SIGNAL_NAMES:
            ds = h5["signals"][name]
            n, chunk, kept = ds.shape[0], ds.chunks[0], 0
            while kept < n:
                info = ds.id.get_chunk_info_by_coord((kept,))
                if info.byte_offset + info.size > cut:
                    break
                kept = min(n, kept + chunk)
            least = kept if least is None else min(least, kept)
    return least


@pytest.mark.parametrize("fraction", [0.75, 0.9, 0.99, 0.999, 1.0 - 1e-6])
@pytest.mark.parametrize("which", ["sim_run", "compressed_run"])
def test_recover_keeps_every_whole_chunk_left(tmp_path, request, which, fraction):
    src = request.getfixturevalue(which)
    original = open_run(src)
    cut = _cut(src, fraction, tmp_path)
    expected = _whole_chunks_before(src, cut.stat().st_size)
    if expected == 0:
        pytest.skip(f"no whole chunk of every signal before {fraction:.0%} of this file")
    with pytest.raises(BadInput):
        open_run(cut)  # truncated: it does not open
    out, summary = recover(cut)
    rec = open_run(out)  # a valid run file
    assert rec.status == "recovered" and "recovered from" in rec.reason
    n = rec.signals["t"].size
    assert n == expected  # every whole chunk left, and nothing more
    for name in SIGNAL_NAMES:
        np.testing.assert_array_equal(rec.signals[name], original.signals[name][:n])
    with h5py.File(out, "r") as h5:  # plain h5py
        assert json.loads(h5.attrs["recovered_from"])["samples_kept"] == n == summary["samples_kept"]
    assert rec.attrs["kind"] == original.attrs["kind"] and rec.attrs["device"] == original.attrs["device"]
    assert all(e in original.events for e in rec.events)


def test_a_file_cut_too_early_says_why(tmp_path, sim_run):
    cut = tmp_path / "tiny.h5"
    cut.write_bytes(sim_run.read_bytes()[:40])
    done = subprocess.run([sys.executable, "-m", "pservo", "recover", str(cut)], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 2 and done.stderr.count("\n") == 1
    assert "cannot recover" in done.stderr and "superblock" in done.stderr
    assert not (tmp_path / "tiny-recovered.h5").exists()


def test_cli_recover(tmp_path, sim_run):
    cut = _cut(sim_run, 0.95, tmp_path)
    done = subprocess.run([sys.executable, "-m", "pservo", "recover", str(cut), "-o", str(tmp_path / "r.h5")],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == str(tmp_path / "r.h5") and "kept" in done.stderr
    report = subprocess.run([sys.executable, "-m", "pservo", "report", done.stdout.strip()], capture_output=True,
                            text=True, timeout=120)
    assert report.returncode == 0 and "recovered" in report.stdout

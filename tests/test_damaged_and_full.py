"""`report` over a damaged run file among good ones (the table of the
readable runs, the damaged one listed as unreadable with its reason, exit 1),
and the analysis commands on a full disk: no 0-byte PNG, CSV, .mat, header or
C file left behind (each is written to a temporary name and renamed)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.test_report import _run
from tests.test_storage_faults import _fill, small_fs  # noqa: F401  (a fixture)

PSERVO = [sys.executable, "-m", "pservo"]


def _pservo(*args, cwd=None):
    return subprocess.run([*PSERVO, *map(str, args)], capture_output=True, text=True, timeout=300, cwd=cwd)


def _damaged(tmp_path) -> Path:
    good = _run(tmp_path, ref="sine", controller="pid", ise=4e-3, n=3000)
    data = good.read_bytes()
    bad = tmp_path / "damaged.h5"
    bad.write_bytes(data[: len(data) // 2])  # truncated at half: its index points past the end
    return bad


def test_report_lists_a_damaged_file_as_unreadable_and_exits_1(tmp_path):
    a = _run(tmp_path, ref="sine", controller="pid", ise=4e-3)
    b = _run(tmp_path, ref="sine", controller="fopid", ise=2e-4)
    (tmp_path / "x").mkdir()
    bad = _damaged(tmp_path / "x")
    done = _pservo("report", a, bad, b)
    assert done.returncode == 1, done.stderr
    assert "H + fopid" in done.stdout and "0.004" in done.stdout and "0.0002" in done.stdout  # both good runs
    assert "damaged.h5" in done.stdout and "unreadable" in done.stdout
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("pservo: error: 1 of 3 run files unreadable:") and "damaged.h5" in lines[0]

    done = _pservo("report", "--format", "json", a, bad, b)
    assert done.returncode == 1
    rows = json.loads(done.stdout)
    assert [r["status"] for r in rows] == ["complete", "unreadable", "complete"]
    assert "not a readable HDF5 run file" in rows[1]["reason"] or "damaged" in rows[1]["reason"]


def test_report_of_good_runs_still_exits_0(tmp_path):
    done = _pservo("report", _run(tmp_path), _run(tmp_path, controller="fopid"))
    assert done.returncode == 0 and done.stderr == ""


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.is_file() and (p.stat().st_size == 0 or ".tmp" in p.name))


def test_figures_and_exports_on_a_full_disk_leave_nothing_behind(tmp_path, small_fs):  # noqa: F811
    run = _run(tmp_path, ref="sine", controller="pid", ise=4e-3, n=20000)
    out = small_fs / "out"
    out.mkdir()
    _fill(small_fs, "filler", None)  # not a byte left
    done = _pservo("report", "--figures", out, run)
    assert done.returncode == 2 and "cannot write figure" in done.stderr and "No space" in done.stderr, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1
    for fmt in ("csv", "mat"):
        done = _pservo("export", "--format", fmt, "-o", out / f"run.{fmt}", run)
        assert done.returncode == 2 and "No space" in done.stderr, done.stderr
    done = _pservo("export-controller", "pid", "-o", out)
    assert done.returncode == 2 and "No space" in done.stderr, done.stderr
    assert list(out.iterdir()) == [], _leftovers(out)


def test_a_good_file_is_not_replaced_by_a_failed_write(tmp_path, small_fs):  # noqa: F811
    run = _run(tmp_path, ref="sine", controller="pid", ise=4e-3, n=20000)
    out = small_fs / "run.csv"
    first = _pservo("export", "--format", "csv", "-o", out, run)
    assert first.returncode == 0, first.stderr
    before = out.read_bytes()
    _fill(small_fs, "filler", None)
    again = _pservo("export", "--format", "csv", "-o", out, run)
    assert again.returncode == 2
    assert out.read_bytes() == before
    assert np.genfromtxt(out, delimiter=",", names=True, comments="#").size == 20000

"""Run files: the docs/CONTRACTS.md layout read back with plain h5py, unique names,
interrupted files (writer killed) read as interrupted, bad files are BadInput."""

import json
import subprocess
import sys
import textwrap

import h5py
import numpy as np
import pytest

from pservo.errors import BadInput
from pservo.store.runfile import SIGNAL_NAMES, RunFile, open_run

DESCR = dict(
    device={"kind": "test"},
    rig={"name": "r"},
    protocol={"name": "p", "ts": 0.001},
    controller={"type": "p", "kp": 4.0},
    seed=7,
    command_line="pservo track --ref sine",
)


def _block(n, start=0, ts=1e-3):
    i = np.arange(start, start + n)
    t = i * ts
    return np.vstack([t, 0.3 + 0 * t, 0.3 + 0.01 * np.sin(t), 5.0 + 0 * t, t * 0 + 6e5, t * 0 + 5e5, np.full(n, np.nan)])


def test_layout_matches_design(tmp_path):
    run = RunFile.create(tmp_path, "track", **DESCR)
    run.append(_block(300))
    run.append(_block(200, start=300))
    run.event(0.0, "phase", "test")
    run.event(0.25, "stop", "done")
    run.set_metrics({"ise": 1.5e-4, "iae": 0.01, "itae": 0.02, "max_abs_error": 0.003, "overruns": 0})
    run.close("complete", "")
    assert run.path.name.endswith("-track.h5")

    with h5py.File(run.path, "r") as h5:  # plain h5py, no pservo code
        a = h5.attrs
        assert a["schema"] == "pservo-run/1"
        assert a["kind"] == "track" and a["status"] == "complete" and a["reason"] == ""
        assert a["started"].endswith("Z") and a["finished"].endswith("Z")
        assert a["seed"] == 7
        assert json.loads(a["controller"]) == {"type": "p", "kp": 4.0}
        assert set(h5["signals"]) == set(SIGNAL_NAMES)
        for name in SIGNAL_NAMES:
            ds = h5["signals"][name]
            assert ds.shape == (500,) and ds.dtype == np.float64
            assert ds.chunks is not None and ds.maxshape == (None,)
            assert "units" in ds.attrs
        assert h5["signals/valve"].attrs["units"] == "V"
        assert h5["signals/position"].attrs["units"] == "m"
        np.testing.assert_array_equal(h5["signals/t"][:], np.arange(500) * 1e-3)
        for name in ("t", "code", "text"):
            assert "units" in h5["events"][name].attrs
        assert list(h5["events/code"].asstr()[:]) == ["phase", "stop"]
        assert h5["metrics"].attrs["ise"] == pytest.approx(1.5e-4)

    rec = open_run(run.path)
    assert rec.status == "complete" and not rec.interrupted
    assert rec.attrs["device"] == {"kind": "test"} and rec.attrs["protocol"]["ts"] == 0.001
    assert rec.events == [(0.0, "phase", "test"), (0.25, "stop", "done")]
    assert rec.metrics["max_abs_error"] == pytest.approx(0.003)
    assert rec.signals["p1"][0] == 6e5 and np.isnan(rec.signals["lateness"]).all()
    assert rec.units["t"] == "s"


def test_two_runs_in_one_second_get_distinct_names(tmp_path):
    paths = [RunFile.create(tmp_path, "warmup", **DESCR) for _ in range(3)]
    names = {r.path.name for r in paths}
    for r in paths:
        r.close("complete")
    assert len(names) == 3


def test_writer_killed_leaves_an_interrupted_readable_file(tmp_path):
    # The writer dies without closing (os._exit skips every clean-up, like kill -9).
    script = textwrap.dedent(
        f"""
        import os, numpy as np
        from pservo.store.runfile import RunFile
        r = RunFile.create({str(tmp_path)!r}, "track", device={{}}, rig={{}}, protocol={{}}, controller={{}}, seed=1)
        for k in range(5):
            i = np.arange(k * 200, (k + 1) * 200) * 1e-3
            r.append(np.vstack([i] * 7))
        print(r.path, flush=True)
        os._exit(0)
        """
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    path = out.stdout.strip()
    with h5py.File(path, "r") as h5:
        assert h5.attrs["status"] == "running"
        assert h5["signals/t"].shape == (1000,)
    rec = open_run(path)
    assert rec.interrupted and rec.status_text == "interrupted"
    assert rec.signals["t"][-1] == pytest.approx(0.999)


def test_not_a_run_file_is_bad_input(tmp_path):
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as h5:
        h5["x"] = [1, 2]
    with pytest.raises(BadInput, match="not a pservo run"):
        open_run(other)
    text = tmp_path / "text.h5"
    text.write_text("hello")
    with pytest.raises(BadInput, match="not a readable HDF5"):
        open_run(text)
    with pytest.raises(BadInput, match="not found"):
        open_run(tmp_path / "missing.h5")


def test_runs_dir_that_cannot_be_made_is_bad_input(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(BadInput, match="cannot make the runs folder"):
        RunFile.create(blocker / "runs", "track", **DESCR)


def test_unknown_kind_and_bad_block(tmp_path):
    with pytest.raises(BadInput, match="unknown run kind"):
        RunFile.create(tmp_path, "dance", **DESCR)
    assert list(tmp_path.iterdir()) == []
    run = RunFile.create(tmp_path, "track", **DESCR)
    with pytest.raises(ValueError):
        run.append(np.zeros((3, 4)))
    run.close("failed", "test")
    assert open_run(run.path).reason == "test"


def test_a_run_still_being_written_is_reported_as_such(tmp_path):
    run = RunFile.create(tmp_path, "track", **DESCR)
    probe = f"from pservo.store.runfile import open_run; open_run({str(run.path)!r})"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True)
    run.close("complete")
    assert out.returncode != 0 and "still going" in out.stderr
    assert open_run(run.path).status == "complete"

"""A `pservo track` run in a subprocess, paced to the wall clock (--realtime):
SIGKILL leaves a readable file with the data to within 0.2 s of the kill and
status `running` (readers say interrupted); SIGINT and SIGTERM abort it
cleanly with the valve at centre as the last sample."""

import datetime as dt
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import pytest

from pservo.store.runfile import open_run

PSERVO = [sys.executable, "-m", "pservo"]


def _start(runs: Path) -> subprocess.Popen:
    cmd = [*PSERVO, "--runs", str(runs), "--seed", "4", "--realtime", "-q",
           "track", "--ref", "sine", "--controller", "4", "--duration", "30"]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))


def _wait_for_file(runs: Path, proc: subprocess.Popen, timeout=30.0) -> Path:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        files = list(runs.glob("*-track.h5"))
        if files:
            return files[0]
        if proc.poll() is not None:
            pytest.fail(f"pservo ended early: {proc.communicate()}")
        time.sleep(0.02)
    proc.kill()
    pytest.fail("no run file appeared")


def _wait_for_samples(path: Path, proc: subprocess.Popen, run_time_s: float, timeout=60.0) -> None:
    """Poll the run file (read without HDF5's file lock, errors from catching the
    writer mid-flush retried) until it holds ``run_time_s`` of recorded data: the
    loop is then certainly running, however slow the machine is today."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with h5py.File(path, "r", locking=False) as h5:
                t = h5["signals/t"]
                if t.shape[0] and t[t.shape[0] - 1] >= run_time_s:
                    return
        except (OSError, KeyError, ValueError):
            pass
        if proc.poll() is not None:
            pytest.fail(f"pservo ended early: {proc.communicate()}")
        time.sleep(0.05)
    proc.kill()
    pytest.fail(f"the run file did not reach {run_time_s} s of data")


def _origin(h5) -> float:
    """Wall time (s since the epoch) of run time 0, and its ISO form agrees."""
    origin = float(h5.attrs["clock_origin_unix"])
    iso = dt.datetime.fromisoformat(h5.attrs["clock_origin"].replace("Z", "+00:00")).timestamp()
    assert abs(iso - origin) < 1e-3
    return origin


def test_sigkill_leaves_a_readable_interrupted_file(tmp_path):
    proc = _start(tmp_path)
    path = _wait_for_file(tmp_path, proc)
    _wait_for_samples(path, proc, 1.0)
    killed_at = time.time()
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    with h5py.File(path, "r") as h5:  # plain h5py
        assert h5.attrs["status"] == "running"
        t = h5["signals/t"][:]
        late = h5["signals/lateness"][:]
        lengths = {h5["signals"][name].shape[0] for name in h5["signals"]}
        run_time_at_kill = killed_at - _origin(h5)
    assert lengths == {t.size}
    # The data reach to within 0.2 s of the kill: the last sample on disk was taken (at its
    # deadline t plus its lateness) at most 0.2 s before the kill (+ 30 ms for delivering the signal).
    assert run_time_at_kill - 0.2 - 0.03 <= t[-1] + late[-1] <= run_time_at_kill
    rec = open_run(path)
    assert rec.interrupted and rec.status_text == "interrupted"


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_aborts_with_valve_centred(tmp_path, sig):
    proc = _start(tmp_path)
    path = _wait_for_file(tmp_path, proc)
    _wait_for_samples(path, proc, 1.0)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=20)
    assert proc.returncode == 130, err
    assert out.strip() == str(path)
    rec = open_run(path)
    assert rec.status == "aborted" and signal.Signals(sig).name in rec.reason
    t = rec.signals["t"]
    # the last sample, one sample after the loop's last, records the centring command
    assert rec.signals["valve"][-1] == 5.0 and t[-1] - t[-2] == pytest.approx(1e-3)
    assert rec.events[-1][1] == "stop" and rec.events[-1][0] == t[-1]
    # stopped by the signal: after the data we waited for, long before the 30 s reference ends
    assert 1.0 <= t[-1] < 29.0


def test_two_ctrl_c_still_close_the_file(tmp_path):
    proc = _start(tmp_path)
    path = _wait_for_file(tmp_path, proc)
    _wait_for_samples(path, proc, 0.5)
    proc.send_signal(signal.SIGINT)
    time.sleep(0.002)  # not at once: two pending SIGINTs would merge into one
    proc.send_signal(signal.SIGINT)  # in the loop, in the orderly stop or after it: the file is closed
    out, err = proc.communicate(timeout=20)
    assert proc.returncode == 130, err
    assert out.strip() == str(path)  # the result is still reported
    rec = open_run(path)
    assert rec.status == "aborted" and "SIGINT" in rec.reason and rec.attrs["finished"]

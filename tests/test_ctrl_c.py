"""Ctrl-C twice on a running `pservo track` (real signals, a subprocess):
exit 130 every time, whenever the second one lands: at once, during the
orderly stop, or while the process is already exiting (where it used to
die by the signal, returncode -2, because Python's finalisation puts
SIGINT's default action back). No fixed sleeps before an assertion: every
step polls."""

from __future__ import annotations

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
    return subprocess.Popen([*PSERVO, "--runs", str(runs), "-q", "--seed", "5", "--realtime", "track", "--ref",
                             "sine", "--controller", "4", "--duration", "30"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))


def _wait_running(runs: Path, proc: subprocess.Popen, t_s: float = 0.3, timeout: float = 120.0) -> Path:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"pservo ended early: {proc.communicate()}")
        for path in runs.glob("*.h5"):
            try:
                with h5py.File(path, "r", locking=False) as h5:
                    ds = h5["signals/t"]
                    if ds.shape[0] and ds[ds.shape[0] - 1] >= t_s:
                        return path
            except (OSError, KeyError, ValueError):
                pass
        time.sleep(0.02)
    proc.kill()
    pytest.fail("the run did not start")


@pytest.mark.parametrize("second", ["at once", "50 ms later", "while exiting"])
def test_ctrl_c_twice_exits_130(tmp_path, second):
    proc = _start(tmp_path)
    try:
        path = _wait_running(tmp_path, proc)
        proc.send_signal(signal.SIGINT)
        if second != "while exiting":
            # not in the same instant (two pending SIGINTs merge into one): in the loop or its stop
            time.sleep(0.002 if second == "at once" else 0.05)
            proc.send_signal(signal.SIGINT)
            out, err = proc.communicate(timeout=60)
        else:
            proc.stdout.readline()  # the run's path, printed when it is over
            line = proc.stderr.readline()  # "pservo: run aborted: ...", the last thing before exiting
            assert line.startswith("pservo: run aborted"), line
            # more Ctrl-C, every 5 ms until it has exited: one lands in the interpreter's finalisation
            deadline = time.monotonic() + 60
            while proc.poll() is None and time.monotonic() < deadline:
                proc.send_signal(signal.SIGINT)
                time.sleep(0.005)
            out, rest = proc.communicate(timeout=60)
            err = line + rest
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, (proc.returncode, err)
    assert "Traceback" not in err
    rec = open_run(path)
    assert rec.status == "aborted" and "SIGINT" in rec.reason and rec.signals["valve"][-1] == 5.0


def test_an_interrupt_in_a_callback_is_no_traceback():
    # a second Ctrl-C landing in a weakref callback reaches sys.unraisablehook: dropped there
    from types import SimpleNamespace

    from pservo.cli.main import _quiet_interrupts
    from pservo.runner.stopping import HurryStop

    seen = []
    hook = _quiet_interrupts(seen.append)
    hook(SimpleNamespace(exc_type=HurryStop))
    hook(SimpleNamespace(exc_type=KeyboardInterrupt))
    other = SimpleNamespace(exc_type=ValueError)
    hook(other)
    assert seen == [other]

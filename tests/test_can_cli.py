"""``pservo check`` and ``pservo emulate`` from the command line: check on sim,
model and can (the emulator in a separate process over udp_multicast), exit
statuses and one-line errors, emulate stopping cleanly on SIGTERM and --duration."""

from __future__ import annotations

import json
import os
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from pservo.cli.main import cli
from pservo.devices.can import EmulatorProcess
from pservo.errors import DeviceError
from pservo.runner import run_track
from pservo.store.runfile import open_run
from pservo.paths import calibration, calibrations_dir


def invoke(*args):
    return CliRunner().invoke(cli, list(args), catch_exceptions=False)


def udp_rig(tmp_path, layout: str = "dbc", **can) -> str:
    """A copy of the shipped CAN rig on a private multicast group and port."""
    text = calibration(f"laski/rig-can-{layout}.toml").read_text()
    rng = random.Random(os.getpid() * 1000 + time.time_ns() % 1000)
    group = f"239.{rng.randrange(1, 255)}.{rng.randrange(1, 255)}.{rng.randrange(1, 255)}"
    text = text.replace('channel = "239.74.163.2"', f'channel = "{group}"\nbus_options = {{ port = {rng.randrange(40000, 50000)} }}')
    text = text.replace('"../can/', f'"{calibrations_dir().joinpath("can").as_posix()}/')
    for key, value in can.items():  # keys of the shipped [can] section, given new values
        text, n = re.subn(rf"^{key} = .*$", f"{key} = {json.dumps(value)}", text, count=1, flags=re.M)
        assert n == 1, key
    path = tmp_path / f"rig-{layout}.toml"
    path.write_text(text)
    return str(path)


def pservo(*args, **kwargs) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "pservo", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kwargs)


@pytest.fixture
def emulator(tmp_path, request):
    """`pservo emulate` in its own process (the Python API for it); SIGTERM and reaped after."""
    with EmulatorProcess(udp_rig(tmp_path, getattr(request, "param", "dbc")), seed=2) as proc:
        yield proc


def test_check_on_sim_moves_nothing():
    result = invoke("--seed", "1", "check", "--duration", "0.2", "--format", "json")
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    lo, mean, hi = report["position_m"]
    assert mean == pytest.approx(0.3, abs=1e-4)  # rig-sim.toml: initial_position_m = 0.3
    assert hi - lo < 1e-4  # noise and quantisation only: nothing moved
    assert report["valve_v"] == 5.0
    assert report["samples"] == 21


def test_check_on_a_model_prints_a_table():
    result = invoke("--device", "model:2.325/(s*(0.000725*s^2+0.02704*s+1))", "check", "--duration", "0.1")
    assert result.exit_code == 0, result.output
    assert "position (mean)" in result.stdout and "300.000" in result.stdout


@pytest.mark.parametrize("emulator", ["dbc", "canopen"], indirect=True)
def test_check_over_can_against_a_separate_emulator_process(emulator):
    result = invoke("--device", "can", "--rig", emulator.rig_path, "check", "--duration", "0.3", "--format", "json")
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["position_m"][1] == pytest.approx(0.3, abs=1e-4)
    assert 1.0e5 < report["p1_pa"] < 7.4e5  # absolute, between atmosphere and supply
    assert 500 < report["rate_hz"] < 1500  # one sensor frame per 1 ms sample
    assert report["age_max_s"] < 0.05
    assert report["link"]["node_state"] == "operational"
    assert emulator.banner.startswith("emulating laski-can-")
    assert emulator.stop() == 0  # SIGTERM: a clean stop
    assert "valve centred" in emulator.stderr


def test_check_without_a_node_exits_1_with_one_line(tmp_path):
    rig = udp_rig(tmp_path, "dbc", open_timeout_s=0.2)
    result = CliRunner().invoke(cli, ["--device", "can", "--rig", rig, "check"])
    assert result.exit_code == 1
    lines = [line for line in result.stderr.splitlines() if line.startswith("pservo: error")]
    assert len(lines) == 1 and "no sensor frame" in lines[0]


def test_bad_rig_exits_2(tmp_path):
    rig = tmp_path / "rig.toml"
    rig.write_text('[device]\nkind = "can"\n[can]\ninterface = "virtual"\nchannel = "x"\nlayout = "morse"\n'
                   '[valve]\ncentre_v = 5.0\nmin_v = 0.0\nmax_v = 10.0\n'  # a CAN rig must give its valve and limits
                   '[limits]\nposition_min_m = 0.05\nposition_max_m = 0.55\nwatchdog_s = 0.05\nmax_error_m = 0.25\n')
    for args in (["--device", "can", "--rig", str(rig), "check"], ["emulate", "--rig", str(rig)]):
        result = CliRunner().invoke(cli, args)
        assert result.exit_code == 2
        assert "layout must be one of dbc, canopen" in result.stderr


def test_emulate_duration_exits_0(tmp_path):
    proc = pservo("emulate", "--rig", udp_rig(tmp_path), "--duration", "0.3", "--drop", "0.5")
    try:
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    assert proc.returncode == 0, err
    assert out.startswith("emulating") and "dropped" in err


def test_emulator_process_that_cannot_start_is_one_device_error(tmp_path):
    rig = tmp_path / "rig.toml"
    rig.write_text('[device]\nkind = "sim"\n')
    with pytest.raises(DeviceError, match="did not start: .*not a CAN one"):
        EmulatorProcess(rig).start()


def test_emulate_ctrl_c_exits_0_with_the_valve_centred(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "pservo", "emulate", "--rig", udp_rig(tmp_path, "canopen")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().startswith("emulating")
        proc.send_signal(signal.SIGINT)  # Ctrl-C
        _, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert "valve centred" in err


def test_track_over_can_to_a_separate_emulator_process(tmp_path):
    """The production path: --device can (open_device -> the CAN device, free-running)
    and the emulator in its own process over udp_multicast."""
    protocol = tmp_path / "track.toml"
    protocol.write_text('kind = "track"\nts = 0.001\ncontroller = "4"\n[approach]\nspeed_m_s = 0.2\nsettle_s = 0.01\n'
                        '[step]\noffset_m = 0.3\namplitude_m = 0.05\nduration_s = 0.5\n')
    rig = Path(udp_rig(tmp_path, "dbc"))
    # two processes on 2 cores: a loaded machine may starve the sensor for 50 ms; what
    # is tested here is the path, not the watchdog (tests/test_emulator_faults.py is)
    text, n = re.subn(r"^watchdog_s = .*$", "watchdog_s = 0.5", rig.read_text(), count=1, flags=re.M)
    assert n == 1
    text, n = re.subn(r"^max_delay_s = .*$", "max_delay_s = 0.5", text, count=1, flags=re.M)  # likewise the delay
    assert n == 1
    # ... and the heartbeat (its timeout is 3 periods + 50 ms: 1.55 s here)
    text, n = re.subn(r"^heartbeat_period_s = [0-9.]+", "heartbeat_period_s = 0.5", text, count=1, flags=re.M)
    assert n == 1
    rig.write_text(text)
    with EmulatorProcess(str(rig), seed=4) as emulator:
        result = run_track("step", device="can", rig_path=emulator.rig_path, runs_dir=tmp_path / "runs", seed=4, protocol=protocol)
    assert result.status == "complete", result.reason
    # P loop 4 V/m on the sim: t63 about 0.12 s, so after 0.5 s the 5 cm step is mostly done
    y = open_run(result.path).signals["position"]
    assert 0.335 < y[-2] < 0.36
    assert emulator.returncode == 0

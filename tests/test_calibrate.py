"""`pservo calibrate` recovers a valve null and a sensor offset/gain the rig file's
[sim] section hides (on the simulator, where the truth is known), writes them into
a new rig file, and `check` warns on a rig file never calibrated."""

from __future__ import annotations

import copy
import json
from dataclasses import replace

import pytest
from click.testing import CliRunner

from pservo.cli.main import cli
from pservo.paths import calibration
from pservo.store.rigfile import load_rig

HIDDEN = {"valve_centre_v": 5.07, "sensor_offset_m": 0.012, "sensor_gain": 1.03}


def hidden_rig(tmp_path, **hidden):
    text = calibration("laski/rig-sim.toml").read_text()
    for key, value in {**HIDDEN, **hidden}.items():
        lines = [ln for ln in text.splitlines() if ln.startswith(f"{key} = ")]
        assert len(lines) == 1, key
        text = text.replace(lines[0], f"{key} = {value}")
    path = tmp_path / "hidden.toml"
    path.write_text(text)
    return path


def run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)


@pytest.mark.slow  # some 70 s of simulated moves: 5..10 s
def test_calibrate_recovers_the_hidden_null_and_sensor_scale_on_the_sim(tmp_path):
    rig = hidden_rig(tmp_path)
    before = rig.read_text()
    out = tmp_path / "calibrated.toml"
    result = run("--rig", rig, "--seed", "1", "calibrate", "-o", out, "--format", "json")
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    cal = report["calibration"]
    assert cal["valve_centre_v"] == pytest.approx(5.07, abs=0.005)  # within 5 mV
    assert 0 < cal["valve_centre_u_v"] < 0.005
    assert cal["sensor_offset_m"] == pytest.approx(0.012, abs=0.5e-3)  # within 0.5 mm
    assert cal["sensor_gain"] * 0.6 == pytest.approx(1.03 * 0.6, abs=0.5e-3)  # the scale, over the stroke
    assert rig.read_text() == before  # the input untouched
    new = load_rig(out)
    assert new.valve.centre_v == pytest.approx(cal["valve_centre_v"], abs=1e-5)
    assert new.raw["sim"]["valve_centre_v"] == 5.07  # the hidden truth stays hidden in [sim]
    assert (tmp_path / "calibrated-calibration.png").stat().st_size > 10_000
    # the calibrated rig file reads the true position (the sim starts at 0.3 m) and check is quiet
    checked = CliRunner().invoke(cli, ["--rig", str(out), "--seed", "1", "check", "--duration", "0.1", "--format", "json"])
    assert checked.exit_code == 0
    assert json.loads(checked.stdout)["position_m"][1] == pytest.approx(0.3, abs=0.5e-3)
    assert "never calibrated" not in checked.stderr
    uncal = CliRunner().invoke(cli, ["--rig", str(rig), "--seed", "1", "check", "--duration", "0.1", "--format", "json"])
    assert json.loads(uncal.stdout)["position_m"][1] == pytest.approx(0.012 + 1.03 * 0.3, abs=0.5e-3)
    assert "pservo: warning:" in uncal.stderr and "never calibrated" in uncal.stderr


def test_calibrate_never_overwrites_unless_asked(tmp_path):
    rig = hidden_rig(tmp_path)
    for target in (rig, tmp_path / "exists.toml"):
        target.touch()
        before = target.read_bytes()
        result = CliRunner().invoke(cli, ["--rig", str(rig), "calibrate", "-o", str(target)])
        assert result.exit_code == 2
        assert result.stderr.startswith("pservo: error:") and "--overwrite" in result.stderr
        assert len(result.stderr.strip().splitlines()) == 1
        assert target.read_bytes() == before
    assert not list(tmp_path.glob("*.png"))


@pytest.mark.slow  # lockstep round trips: some 20 s on the 2-core machine
def test_a_calibrated_can_rig_folds_the_sensor_into_its_signal_scaling(tmp_path):
    """On the CAN rig (lockstep, in process) the hidden sensor offset/gain of the
    emulated node end in [can.signals.position], and the null in [valve]."""
    from test_can_support import can_rig, no_emulator_threads_left, served  # noqa: F401
    from pservo.devices.can import Emulator, CanDevice, parse_can_section
    from pservo.runner.calibrate import CalibrationOptions, calibrate, calibrated_rig

    # command timeout 1 s: a loaded test host may stall the master 0.1 s (the node would rightly send EMCY)
    # (the node's INTEGER16 input ends at 32767 counts = 0.614 m: a sensor reading 0.63 m at the stop would clip)
    hidden = {"valve_centre_v": 5.07, "sensor_offset_m": 0.004, "sensor_gain": 1.01, "cold_state": 0.0}
    rig = can_rig("canopen", "lockstep", sim=hidden, command_timeout_s=1.0, reply_timeout_s=0.5)
    raw = copy.deepcopy(rig.raw)
    raw["cylinder"] = {"stroke_m": 0.6}
    rig = replace(rig, raw=raw)
    fast = CalibrationOptions(hold_s=1.0, resolution_v=0.004, stop_offset_v=0.1, reposition_s=3.0)
    with served(rig) as (emulator, device):
        result = calibrate(device, rig, fast)
    assert result.valve_centre.value == pytest.approx(5.07, abs=0.005)
    new = calibrated_rig(rig, result, "test")
    pos = new["can"]["signals"]["position"]
    config = parse_can_section(new, rig.path)
    scaling = config.signals["position"].scaling
    # a count the node sends for true x = 0.45 m: (0.004 + 1.01 x) / 1.875e-5; the new scaling reads x back
    count = round((0.004 + 1.01 * 0.45) / 1.875e-5)
    assert scaling.to_physical(count) == pytest.approx(0.45, abs=0.5e-3)
    assert pos["gain"] == pytest.approx(1.875e-5 / 1.01, rel=1e-3)
    assert new["valve"]["centre_v"] == pytest.approx(result.valve_centre.value, abs=1e-4)


def test_check_warns_on_an_uncalibrated_can_rig():
    from pservo.runner.calibrate import needs_calibration

    can = load_rig(calibration("laski/rig-can-dbc.toml"))
    assert "never calibrated" in needs_calibration(can)
    assert needs_calibration(load_rig(calibration("laski/rig-sim.toml"))) is None  # nothing hidden: nominal
    assert needs_calibration(replace(can, raw={**can.raw, "calibration": {"date": "x"}})) is None


@pytest.mark.slow  # some 100 s of simulated moves
def test_friction_map_recovers_the_sims_stribeck_parameters(tmp_path):
    """Steady moves at constant valve offsets (warm seals: cold_state 0): the
    Stribeck fit's Fs, Fc and b within 15 % of the sim's 30 N, 22 N, 110 N s/m."""
    rig = hidden_rig(tmp_path, cold_state=0.0)
    out = tmp_path / "calibrated.toml"
    result = run("--rig", rig, "--seed", "2", "calibrate", "-o", out, "--friction", "--format", "json")
    assert result.exit_code == 0, result.output
    friction = json.loads(result.stdout)["calibration"]["friction"]
    assert friction["static_n"] == pytest.approx(30.0, rel=0.15)
    assert friction["coulomb_n"] == pytest.approx(22.0, rel=0.15)
    assert friction["viscous_n_s_m"] == pytest.approx(110.0, rel=0.15)
    assert len(friction["points"]) >= 10 and {p[0] > 0 for p in friction["points"]} == {True, False}
    assert (tmp_path / "calibrated-calibration-friction.png").stat().st_size > 10_000
    assert load_rig(out).raw["calibration"]["friction"]["coulomb_n"] == friction["coulomb_n"]

"""The acquisition commands from the command line (click's CliRunner): runs on
sim and model:SPEC, the path alone on stdout, reproducible signals for one
seed, and bad input as exit 2 with one line and no file left behind."""

import uuid
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from pservo.cli.main import cli
from pservo.store.runfile import open_run


def _run(tmp_path, *args, device="sim", seed="3"):
    runs = tmp_path / "runs"
    pre = []
    if args[:1] == ("--rig",):
        pre, args = list(args[:2]), args[2:]
    result = CliRunner().invoke(cli, ["--device", device, *pre, "--runs", str(runs), "--seed", seed, *args])
    return result, runs


def _files(runs):
    return sorted(runs.glob("*.h5")) if runs.exists() else []


def test_track_on_sim_prints_the_path_and_a_summary(tmp_path):
    result, runs = _run(tmp_path, "track", "--ref", "step", "--controller", "pid", "--amplitude", "0.05")
    assert result.exit_code == 0, result.output
    (path,) = _files(runs)
    assert result.stdout.strip() == str(path)
    assert "ISE" in result.stderr and "max |error|" in result.stderr
    rec = open_run(path)
    assert rec.status == "complete" and rec.kind == "track"
    assert rec.attrs["protocol"]["ref"] == "step" and rec.attrs["protocol"]["amplitude_m"] == 0.05
    assert rec.attrs["controller"]["type"] == "pid"
    assert "track --ref step" in rec.attrs["command_line"]
    assert rec.metrics["ise"] > 0


def test_track_on_model_device(tmp_path):
    result, runs = _run(tmp_path, "track", "--ref", "ramp", "--controller", "4", device="model:H")
    assert result.exit_code == 0, result.output
    rec = open_run(_files(runs)[0])
    assert rec.attrs["device"]["kind"].startswith("model")
    assert rec.status == "complete"


def test_same_command_and_seed_give_identical_signals(tmp_path):
    args = ("track", "--ref", "sine", "--duration", "2", "--controller", "fopid")
    r1, runs1 = _run(tmp_path / "a", *args)
    r2, runs2 = _run(tmp_path / "b", *args)
    r3, runs3 = _run(tmp_path / "c", *args, seed="4")
    assert r1.exit_code == r2.exit_code == r3.exit_code == 0
    s1, s2, s3 = (open_run(_files(r)[0]).signals for r in (runs1, runs2, runs3))
    for name in ("t", "reference", "position", "valve", "p1", "p2"):
        np.testing.assert_array_equal(s1[name], s2[name])
    assert not np.array_equal(s1["position"], s3["position"])  # the sensor noise follows the seed


def test_warmup_and_identify_commands(tmp_path):
    result, runs = _run(tmp_path, "warmup", "--moves", "4")
    assert result.exit_code == 0, result.output
    assert "final error per move" in result.stderr
    result, _ = _run(tmp_path, "identify", "step")
    assert result.exit_code == 0, result.output
    result, _ = _run(tmp_path, "identify", "dft", "--period", "0.4", "--m", "2", "--amplitude", "0.03")
    assert result.exit_code == 0, result.output
    kinds = sorted(open_run(p).kind for p in _files(runs))
    assert kinds == ["identify-dft", "identify-step", "warmup"]
    dft = next(open_run(p) for p in _files(runs) if "dft" in p.name)
    assert dft.attrs["dft"]["samples_per_period"] == 400 and dft.attrs["dft"]["amplitude_m"] == 0.03


@pytest.mark.parametrize(
    "args, message",
    [
        (["track", "--ref", "triangle"], "Invalid value for '--ref'"),
        (["track", "--ref", "sine", "--amplitude", "0.4"], "soft limits"),
        (["track", "--ref", "sine", "--protocol", "nope"], "unknown protocol"),
        (["track", "--ref", "sine", "--ts", "0"], "Invalid value for '--ts'"),
        (["track", "--ref", "step", "--frequency", "2"], "does not apply"),
        (["track", "--ref", "sine", "--controller", "__import__('os')"], ""),
        (["identify", "dft", "--period", "0.0015"], "whole number"),
        (["warmup", "--moves", "0"], "Invalid value for '--moves'"),
    ],
)
def test_bad_input_exits_2_without_a_file(tmp_path, args, message):
    result, runs = _run(tmp_path, *args)
    assert result.exit_code == 2, result.output
    assert message in result.output
    assert _files(runs) == []


def test_malformed_protocol_file_exits_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("kind = 'track'\nts = 'fast'\n")
    result, runs = _run(tmp_path, "track", "--ref", "sine", "--protocol", str(bad))
    assert result.exit_code == 2 and "ts must be a number" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert _files(runs) == []


def test_unwritable_runs_folder_exits_2(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    result = CliRunner().invoke(cli, ["--runs", str(blocker / "runs"), "track", "--ref", "sine"])
    assert result.exit_code == 2
    assert result.stderr.startswith("pservo: error: cannot make the runs folder")


def _can_rig(tmp_path) -> Path:
    """The shipped CAN rig (DBC layout) on a private in-process python-can
    ``virtual`` bus, in lockstep mode: the node steps its plant once per SYNC,
    so the run does not depend on how busy this shared machine is. (The
    separate-process emulator over udp_multicast is what bench/loop_timing.py runs.)"""
    from pservo.paths import calibrations_dir

    base = calibrations_dir() / "laski"
    text = (base / "rig-can-dbc.toml").read_text()
    for old, new in (
        ('interface = "udp_multicast"', 'interface = "virtual"'),
        ('channel = "239.74.163.2"', f'channel = "h5-test-{uuid.uuid4().hex}"'),
        ('mode = "free"', 'mode = "lockstep"'),
        ('file = "../can/analog-io-node.dbc"', f'file = "{(base / "../can/analog-io-node.dbc").resolve()}"'),
    ):
        assert old in text
        text = text.replace(old, new)
    path = tmp_path / "rig-can.toml"
    path.write_text(text)
    return path


def test_every_acquisition_command_over_can_to_the_emulator(tmp_path):
    from pservo.devices.can import Emulator
    from pservo.store.rigfile import resolve_rig

    rig = _can_rig(tmp_path)
    steps = tmp_path / "steps.toml"
    steps.write_text(
        'kind = "identify-step"\nts = 0.001\ncontroller = "4"\n'
        "[steps]\nlevels_m = [0.3, 0.35, 0.3]\nhold_s = 0.4\n[approach]\nspeed_m_s = 0.2\nsettle_s = 0.2\n"
    )
    commands = [
        ["track", "--ref", "step", "--controller", "4", "--amplitude", "0.03", "--offset", "0.3", "--duration", "0.5"],
        ["warmup", "--moves", "1"],
        ["identify", "step", "--protocol", str(steps)],
        ["identify", "dft", "--period", "0.2", "--m", "1"],
    ]
    with Emulator(resolve_rig(rig, "can"), seed=1) as emulator:
        for args in commands:
            result, runs = _run(tmp_path, "--rig", str(rig), *args, device="can")
            assert result.exit_code == 0, (args, result.output)
    assert emulator.error is None
    records = [open_run(p) for p in _files(runs)]
    assert sorted(r.kind for r in records) == ["identify-dft", "identify-step", "track", "warmup"]
    for rec in records:
        assert rec.status == "complete" and rec.attrs["device"]["kind"] == "can"
        late = rec.signals["lateness"][1:-1]
        assert np.isfinite(late).all()  # a real device is always paced
        assert rec.signals["valve"][-1] == 5.0
    assert emulator.valve_v == 5.0  # the node's valve output ends centred

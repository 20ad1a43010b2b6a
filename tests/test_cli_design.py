"""``pservo design`` and what the CLI says when a controller is designed at load (issue 12)."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest
from click.testing import CliRunner

from pservo.cli.main import cli
from pservo.controllers import load_controller
from pservo.paths import calibration


def run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


def test_design_of_a_shipped_controller_writes_its_file_with_the_same_realisation(tmp_path):
    out = tmp_path / "fopid.toml"
    result = run("design", "fopid", "-o", out)
    assert result.exit_code == 0, result.output
    assert result.stdout.strip() == str(out)
    assert "13 states in 2 operator(s)" in result.stderr and "loop trim -0.042 dB" in result.stderr
    shipped_text = calibration("laski/fopid.toml").read_text()
    assert out.read_text() == shipped_text  # comments kept; the shipped file is what design writes
    assert load_controller(str(out)).realisation.source == "stored"


def test_design_with_another_ts_rewrites_ts_and_keeps_comments(tmp_path):
    out = tmp_path / "fast.toml"
    result = run("design", calibration("laski/fopid-study.toml"), "--ts", "5e-4", "-o", out)
    assert result.exit_code == 0, result.output
    text = out.read_text()
    data = tomllib.loads(text)
    assert data["ts"] == 0.0005 and data["realisation"]["ts"] == 0.0005
    assert text.count("[realisation]") == 1 and "# The paper's simulation study" in text
    ctrl = load_controller(str(out))
    assert ctrl.realisation.source == "stored" and ctrl.ts == 5e-4
    # and in place again: idempotent
    assert run("design", out, "-o", out).exit_code == 0
    assert out.read_text() == text


def test_design_of_an_expression_writes_a_controller_file(tmp_path):
    out = tmp_path / "c.toml"
    result = run("design", "2+0.5*s^-0.5+0.1*s^0.7", "-o", out)
    assert result.exit_code == 0, result.output
    ctrl = load_controller(str(out))
    assert ctrl.realisation.source == "stored" and len(ctrl.realisation.operators) == 2


@pytest.mark.parametrize(
    "args, message",
    [
        (["nowhere.toml"], "controller file not found: nowhere.toml"),
        (["fopid", "--ts", "0"], "--ts"),
        (["4*s^3"], "outside (0, 2)"),
    ],
)
def test_design_bad_input_is_one_line_exit_2_nothing_written(tmp_path, args, message):
    out = tmp_path / "x.toml"
    result = run("design", *args, "-o", out)
    assert result.exit_code == 2
    assert result.stderr.count("\n") == 1 and result.stderr.startswith("pservo: error:") and message in result.stderr
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_design_into_a_missing_folder_is_bad_input(tmp_path):
    result = run("design", "pid", "-o", tmp_path / "no" / "pid.toml")
    assert result.exit_code == 2 and "cannot write controller file" in result.stderr


def test_a_run_with_an_edited_controller_says_it_designed_and_how_to_store_it(tmp_path):
    ctrl = tmp_path / "mine.toml"
    ctrl.write_text(calibration("laski/fopid-study.toml").read_text().replace("ki = 29.365", "ki = 30.0"))
    args = ["--device", "model:H", "--runs", tmp_path / "runs", "track", "--ref", "step", "--duration", "0.05",
            "--controller", ctrl]
    first = run(*args)
    assert first.exit_code == 0, first.output
    notes = [line for line in first.stderr.splitlines() if line.startswith("pservo: note:")]
    assert len(notes) == 1
    assert "its stored realisation is for other parameters" in notes[0]
    assert f"pservo design {ctrl} -o {ctrl}" in notes[0]
    second = run(*args)  # cached: no design, no note
    assert second.exit_code == 0 and "pservo: note:" not in second.stderr
    assert run("design", ctrl, "-o", ctrl).exit_code == 0
    assert load_controller(str(ctrl)).realisation.source == "stored"


def test_quiet_runs_print_no_note(tmp_path):
    result = run("-q", "bode", "1.5+0.3*s^0.4", "--ts", "1e-3", "--format", "csv")
    assert result.exit_code == 0 and result.stderr == ""

"""Start-up (issue 12): what each command imports. Speed itself is bench/startup.py's;
here only which heavy modules a command loads, which does not depend on the machine."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

HEAVY = ("numpy", "scipy", "scipy.optimize", "scipy.signal", "numba", "matplotlib", "control", "h5py", "rich")

# Runs pservo's entry point in this interpreter and writes the heavy modules it loaded.
WRAPPER = """
import atexit, json, sys
out = sys.argv.pop(1)
heavy = {heavy!r}
def dump():
    with open(out, "w") as fh:
        json.dump(sorted(m for m in heavy if m in sys.modules), fh)
atexit.register(dump)
sys.argv[0] = "pservo"
from pservo.cli.main import main
main()
"""


def loaded(tmp_path: Path, *args: str) -> list[str]:
    out = tmp_path / "modules.json"
    code = WRAPPER.format(heavy=HEAVY)
    done = subprocess.run([sys.executable, "-c", code, str(out), *args], cwd=tmp_path, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return json.loads(out.read_text())


@pytest.mark.parametrize("args", [["--help"], ["--version"], ["track", "--help"]])
def test_help_and_version_import_nothing_heavy(tmp_path, args):
    assert loaded(tmp_path, *args) == []


def test_a_model_track_with_a_stored_controller_needs_no_scipy_numba_or_plots(tmp_path):
    mods = loaded(tmp_path, "-q", "--device", "model:H", "--runs", "runs", "track", "--ref", "step",
                  "--duration", "0.05", "--controller", "fopid")
    assert not {"scipy", "numba", "matplotlib", "control"} & set(mods), mods


def test_a_sim_track_and_check_need_no_optimiser_signal_or_plots(tmp_path):
    for args in (["-q", "--runs", "runs", "track", "--ref", "step", "--duration", "0.05"], ["check"]):
        mods = loaded(tmp_path, *args)
        assert not {"scipy.optimize", "scipy.signal", "matplotlib", "control"} & set(mods), (args, mods)


def test_report_without_figures_needs_no_scipy_numba_or_plots(tmp_path):
    from pservo.runner import run_track

    run = run_track("step", "pid", duration=0.05, device="model:H", runs_dir=tmp_path / "runs", seed=2).path
    mods = loaded(tmp_path, "report", str(run))
    assert not {"scipy", "numba", "matplotlib", "control"} & set(mods), mods


def test_the_cli_choices_are_the_protocols():
    from pservo.cli import acquire
    from pservo.controllers.params import TS_RANGE as CONTROLLER_TS
    from pservo.protocols import TRACK_REFS
    from pservo.protocols.files import TS_RANGE

    assert acquire.TRACK_REFS == TRACK_REFS and acquire.TS_RANGE == TS_RANGE == CONTROLLER_TS

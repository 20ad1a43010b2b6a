"""The shipped data (protocols/, calibrations/) is found from a clone and from a
non-editable install (a wheel carries it as pservo/_data/)."""

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from pservo.paths import calibration, calibrations_dir, protocols_dir

ROOT = Path(__file__).resolve().parents[1]


def test_data_found_from_the_clone():
    assert calibrations_dir() == ROOT / "calibrations"
    assert protocols_dir() == ROOT / "protocols"
    assert calibration("laski/H_fo.toml").is_file()


@pytest.mark.slow
def test_non_editable_install_finds_shipped_data(tmp_path):
    pytest.importorskip("hatchling")
    wheel_dir = tmp_path / "wheel"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation", "-w", str(wheel_dir), str(ROOT)],
        check=True,
    )
    (wheel,) = wheel_dir.glob("pservo-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "pservo/_data/calibrations/laski/H_fo.toml" in names
    assert any(n.startswith("pservo/_data/protocols/") for n in names)
    for static in ("index.html", "view.js", "view.css", "uPlot.iife.min.js", "uPlot.min.css", "uPlot.LICENSE"):
        assert f"pservo/view/static/{static}" in names  # the live view's page, nothing fetched at run time
    target = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(target)
    probe = (
        "import pservo.paths as p;"
        "print(p.calibrations_dir()); print(p.protocols_dir()); print(p.calibration('laski/H.toml'))"
    )
    env = dict(os.environ, PYTHONPATH=str(target))
    out = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, env=env, capture_output=True, text=True, check=True)
    lines = out.stdout.split()
    assert all(line.startswith(str(target / "pservo" / "_data")) for line in lines), out.stdout

"""Export of run files: the csv and .mat files read back with numpy and scipy."""

import numpy as np
import pytest
from scipy.io import loadmat

from pservo.analysis.export import export_run
from pservo.store.runfile import SIGNAL_NAMES, RunFile, open_run


@pytest.fixture
def run(tmp_path):
    rf = RunFile.create(tmp_path, "track", device={"kind": "sim"}, rig={}, protocol={"ref": "sine"},
                        controller={"type": "pid"}, seed=3)
    n = 50
    t = np.arange(n) * 1e-3
    block = np.vstack([t, 0.3 + 0.1 * np.sin(t), 0.3 + 0.09 * np.sin(t), 5 + np.cos(t), np.full(n, 6e5),
                       np.full(n, np.nan), np.full(n, np.nan)])
    rf.append(block)
    rf.set_metrics({"ise": 1.5e-4})
    rf.close("complete")
    return rf.path


def test_csv_round_trip(run, tmp_path):
    out = export_run(run, "csv", tmp_path / "r.csv")
    text = out.read_text().splitlines()
    meta = [line for line in text if line.startswith("#")]
    assert any(line.startswith("# kind: track") for line in meta)
    assert any(line.startswith("# metrics.ise: 0.00015") for line in meta)
    header = text[len(meta)]
    assert header.split(",") == list(SIGNAL_NAMES)
    data = np.genfromtxt(out, delimiter=",", skip_header=len(meta) + 1)
    rec = open_run(run)
    for i, name in enumerate(SIGNAL_NAMES):
        np.testing.assert_array_equal(data[:, i], rec.signals[name])  # repr precision: exact, NaN kept


def test_mat_round_trip(run, tmp_path):
    out = export_run(run, "mat")
    assert out == run.with_suffix(".mat")
    m = loadmat(out, simplify_cells=True)
    rec = open_run(run)
    np.testing.assert_array_equal(m["signals"]["position"], rec.signals["position"])
    assert m["metrics"]["ise"] == pytest.approx(1.5e-4)
    assert m["attrs"]["kind"] == "track" and m["units"]["valve"] == "V"


def test_bad_export(run, tmp_path):
    from click.testing import CliRunner

    from pservo.cli.main import cli

    res = CliRunner().invoke(cli, ["export", str(run), "--format", "xls"])
    assert res.exit_code == 2
    res = CliRunner().invoke(cli, ["export", str(run), "--format", "csv", "-o", str(tmp_path / "no" / "x.csv")])
    assert res.exit_code == 2 and "cannot write" in res.output
    res = CliRunner().invoke(cli, ["export", str(run), "--format", "mat", "-o", str(tmp_path / "x.mat")])
    assert res.exit_code == 0 and (tmp_path / "x.mat").exists()


def test_interrupted_run_exports_what_it_holds_and_says_so(tmp_path):
    rf = RunFile.create(tmp_path, "track", device={"kind": "sim"}, rig={}, protocol={}, controller={}, seed=1)
    n = 20
    rf.append(np.vstack([np.arange(n) * 1e-3] + [np.zeros(n)] * 6))
    rf._h5.close()  # the writer dies: status stays "running"
    out = export_run(rf.path, "csv")
    text = out.read_text()
    assert "# status: running" in text and "# note: interrupted run" in text
    assert len([line for line in text.splitlines() if not line.startswith("#")]) == 1 + n

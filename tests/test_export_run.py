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
    header = text[0]  # first, so that readers take it as the names (see test_csv_reads_with_names)
    assert header.split(",") == list(SIGNAL_NAMES)
    data = np.genfromtxt(out, delimiter=",", skip_header=1, comments="#")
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
    rf.abandon()  # the writer dies: status stays "running"
    out = export_run(rf.path, "csv")
    text = out.read_text()
    assert "# status: running" in text and "# note: interrupted run" in text and "# interrupted: true" in text
    assert len([line for line in text.splitlines() if not line.startswith("#")]) == 1 + n


# QA's defects of the export (events, interrupted runs, types, metric units, names)
def _qa_run(tmp_path, close=True):
    rf = RunFile.create(tmp_path, "track", device={"kind": "model", "model": "H"}, rig={},
                        protocol={"ref": "sine", "ts": 0.001}, controller={"type": "pid"}, seed=1,
                        attrs={"ref": "sine", "ts": 0.001, "test_window_s": [0.0, 0.02]})
    n = 20
    t = np.arange(n) * 1e-3
    rf.append(np.vstack([t, np.full(n, 0.3), np.full(n, 0.29), np.full(n, 5.5)] + [np.full(n, np.nan)] * 3))
    rf.event(0.0, "phase", "sine")
    rf.event(0.005, "saturation", '{"from_s": 0.005, "valve_v": 10.0}')
    rf.event(0.019, "stop", "complete")
    rf.set_metrics({"ise": 2e-6, "iae": 2e-4, "max_abs_error": 0.01, "overruns": 0})
    if close:
        rf.close("complete")
    else:
        rf.abandon()  # kill -9: status stays "running"
    return rf.path


def test_csv_writes_the_events_beside_it(tmp_path):
    import csv

    run = _qa_run(tmp_path)
    out = export_run(run, "csv", tmp_path / "x.csv")
    events = tmp_path / "x-events.csv"
    with open(events, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [(float(r["t"]), r["code"], r["text"]) for r in rows] == open_run(run).events
    assert rows[1]["text"] == '{"from_s": 0.005, "valve_v": 10.0}'  # commas and quotes survive
    assert out == tmp_path / "x.csv"


def test_mat_has_the_events(tmp_path):
    run = _qa_run(tmp_path)
    m = loadmat(export_run(run, "mat"), simplify_cells=True)
    np.testing.assert_array_equal(m["events"]["t"], [0.0, 0.005, 0.019])
    assert list(m["events"]["code"]) == ["phase", "saturation", "stop"]
    assert list(m["events"]["text"])[0] == "sine"


def test_cli_export_prints_every_path_and_warns_of_an_interrupted_run(tmp_path):
    from click.testing import CliRunner

    from pservo.cli.main import cli

    run = _qa_run(tmp_path, close=False)
    res = CliRunner().invoke(cli, ["export", str(run), "--format", "csv"])
    assert res.exit_code == 0, res.output
    assert res.stdout.splitlines() == [str(run.with_suffix(".csv")), str(run.with_name(run.stem + "-events.csv"))]
    (warning,) = res.stderr.splitlines()
    assert str(run) in warning and "interrupted run (its writer died): exported as recorded" in warning
    assert "# interrupted: true" in run.with_suffix(".csv").read_text()
    res = CliRunner().invoke(cli, ["export", str(run), "--format", "mat"])
    assert res.exit_code == 0 and res.stdout.splitlines() == [str(run.with_suffix(".mat"))]
    assert "interrupted run" in res.stderr
    m = loadmat(run.with_suffix(".mat"), simplify_cells=True)
    assert m["attrs"]["interrupted"] == 1 and m["attrs"]["status"] == "running"
    done = _qa_run(tmp_path / "done")
    res = CliRunner().invoke(cli, ["export", str(done), "--format", "mat"])
    assert res.exit_code == 0 and res.stderr == ""
    assert loadmat(done.with_suffix(".mat"), simplify_cells=True)["attrs"]["interrupted"] == 0


def test_mat_numbers_stay_numbers(tmp_path):
    run = _qa_run(tmp_path)
    attrs = loadmat(export_run(run, "mat"), simplify_cells=True)["attrs"]
    assert attrs["seed"] == 1 and not isinstance(attrs["seed"], str)
    assert attrs["ts"] == 0.001 and not isinstance(attrs["ts"], str)
    np.testing.assert_array_equal(attrs["test_window_s"], [0.0, 0.02])
    assert attrs["kind"] == "track" and isinstance(attrs["protocol"], str)
    record = open_run(run)
    for key, value in record.attrs.items():  # every field keeps its kind
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            assert isinstance(attrs[key], (int, float, np.number)), (key, attrs[key])
        elif isinstance(value, str) and value:
            assert isinstance(attrs[key], str), key


def test_metric_units_in_both_formats(tmp_path):
    run = _qa_run(tmp_path)
    m = loadmat(export_run(run, "mat"), simplify_cells=True)
    assert m["metric_units"]["ise"] == "m^2 s" and m["metric_units"]["max_abs_error"] == "m"
    text = export_run(run, "csv").read_text()
    assert "# metric_units.ise: m^2 s\n" in text and "# metric_units.iae: m s\n" in text


def test_csv_reads_with_names(tmp_path):
    run = _qa_run(tmp_path)
    out = export_run(run, "csv")
    data = np.genfromtxt(out, delimiter=",", names=True, comments="#")
    assert data.dtype.names == SIGNAL_NAMES
    rec = open_run(run)
    np.testing.assert_array_equal(data["position"], rec.signals["position"])
    np.testing.assert_array_equal(data["t"], rec.signals["t"])
    assert np.loadtxt(out, delimiter=",", skiprows=1).shape == (20, 7)
    from pservo.analysis import export

    assert 'names=True, comments="#"' in export.__doc__ and 'comment="#"' in export.__doc__

"""Reports from run files written with the real writer: the Table 1 layout,
json and csv, and interrupted or failed runs never averaged in."""

import json

import numpy as np
import pytest

from pservo.analysis import report
from pservo.store.runfile import RunFile


def _run(tmp, kind="track", ref="sine", device=None, controller="pid", ise=1e-3, status="complete", n=101):
    device = device or {"kind": "model", "model": "H", "valve": {"centre_v": 5.0}}
    attrs = {"test_window_s": [1.0, 2.4], **({"ref": ref} if ref else {})}
    rf = RunFile.create(tmp, kind, device=device, rig={}, protocol={"controller": controller},
                        controller={"type": controller}, seed=1, attrs=attrs)
    t = np.arange(n) * 1e-3
    block = np.vstack([t, np.full(n, 0.3), np.full(n, 0.3), np.full(n, 5.0), np.full(n, np.nan),
                       np.full(n, np.nan), np.full(n, np.nan)])
    rf.append(block)
    rf.set_metrics({"ise": ise, "iae": 2 * ise, "max_abs_error": 0.01})
    if status != "running":  # "running": the writer "dies" (file left as is)
        rf.close(status, "" if status == "complete" else "soft limit left")
    else:
        rf.abandon()
    return rf.path


def test_simulation_table_is_plant_by_controller(tmp_path):
    paths = [
        _run(tmp_path, ref="sine", controller="pid", ise=4e-3),
        _run(tmp_path, ref="sine", controller="fopid", ise=2e-4),
        _run(tmp_path, ref="sine", controller="fopid", ise=1e-4),  # two runs in one cell: mean
        _run(tmp_path, ref="step", device={"kind": "model", "model": "calibrations/laski/H_fo.toml"}, ise=1.4e-2),
        _run(tmp_path, ref="step", controller="pid", ise=9.0, status="running"),  # interrupted: not averaged
    ]
    rows = report.rows_of(paths)
    assert rows[-1]["status"] == "interrupted" and rows[-1]["ise"] is None
    (sim,) = [t for t in report.tables(rows) if t.title.startswith("Simulation")]
    assert sim.columns == ["reference", "H + fopid", "H + pid", "H_fo + pid", "time (s)"]
    assert [r[0] for r in sim.rows] == ["sine", "step"]  # the paper's order
    assert sim.values[("sine", "H + fopid")] == pytest.approx(1.5e-4)
    assert sim.rows[0][1] == "0.00015 (n=2)"
    assert sim.values[("step", "H_fo + pid")] == pytest.approx(1.4e-2)
    assert "[interrupted]" in sim.rows[1][2] and ("step", "H + pid") not in sim.values


def test_rig_table_names_the_lower_ise_and_json_keys(tmp_path):
    sim = {"kind": "sim", "valve": {"centre_v": 5.0}}
    paths = [
        _run(tmp_path, ref="ramp", device=sim, controller="pid", ise=7e-5),
        _run(tmp_path, ref="ramp", device=sim, controller="fopid", ise=5e-5),
        _run(tmp_path, ref="sine", device=sim, controller="fopid", ise=1.0, status="failed"),
        _run(tmp_path, kind="warmup", ref=None, device=sim),
    ]
    rows = report.rows_of(paths)
    tables = report.tables(rows)
    rig = tables[0]
    assert rig.title.startswith("Rig (sim)")
    assert rig.columns[-1] == "lowest ISE"
    ramp = [r for r in rig.rows if r[0] == "ramp"][0]
    assert ramp[-1] == "fopid"
    sine = [r for r in rig.rows if r[0] == "sine"][0]
    assert "[failed]" in sine[1] and sine[-1] == "-"
    assert tables[-1].title == "Other runs" and tables[-1].rows[0][1] == "warmup"
    data = json.loads(report.to_json(rows))
    assert [set(d) for d in data] == [set(report.ROW_KEYS)] * 4
    assert data[0]["ise"] == pytest.approx(7e-5) and data[0]["duration"] == pytest.approx(1.4)
    assert data[2]["status"] == "failed" and data[2]["ise"] is None
    assert data[3]["ref"] is None and data[3]["controller"] == "pid"  # the loop the warm-up ran
    csv_lines = report.to_csv(rows).splitlines()
    assert csv_lines[0] == ",".join(report.ROW_KEYS) and len(csv_lines) == 5


def test_cli_report_formats_and_figures(tmp_path):
    from click.testing import CliRunner

    from pservo.cli.main import cli

    p = _run(tmp_path, ref="sine", controller="pid", ise=4e-3)
    res = CliRunner().invoke(cli, ["report", str(p), "--format", "json"])
    assert res.exit_code == 0 and json.loads(res.output)[0]["ise"] == pytest.approx(4e-3)
    res = CliRunner().invoke(cli, ["report", str(p), "--figures", str(tmp_path / "fig")])
    assert res.exit_code == 0 and "H + pid" in res.output
    assert (tmp_path / "fig" / f"{p.stem}-sine-H-pid.png").stat().st_size > 1000
    res = CliRunner().invoke(cli, ["report", str(tmp_path / "nothing.h5")])
    assert res.exit_code == 2


def test_duration_is_the_recorded_time_of_runs_that_are_not_complete(tmp_path):
    # every run plans the test window [1.0, 2.4] s; 101 samples at 1 ms record 0.1 s
    paths = [_run(tmp_path, status="complete"), _run(tmp_path, status="aborted"),
             _run(tmp_path, status="failed"), _run(tmp_path, status="running"),
             _run(tmp_path, kind="identify-dft", ref=None, status="running", n=2601)]
    rows = report.rows_of(paths)
    assert [r["status"] for r in rows] == ["complete", "aborted", "failed", "interrupted", "interrupted"]
    assert rows[0]["duration"] == pytest.approx(1.4)  # complete: the test window, as before
    assert [r["duration"] for r in rows[1:]] == pytest.approx([0.1, 0.1, 0.1, 2.6])
    data = json.loads(report.to_json(rows))
    assert data[4]["duration"] == pytest.approx(2.6)
    (other,) = [t for t in report.tables(rows) if t.title == "Other runs"]
    assert other.rows[0][4] == "2.6"
    (sim,) = [t for t in report.tables(rows[1:4]) if t.title.startswith("Simulation")]
    assert sim.rows[0][-1] == "0.1"  # "time (s)" of a row of stopped runs
    assert "duration" in report.__doc__ and "recorded" in report.__doc__


# QA: runs of different tests (duration, frequency...) were averaged into one cell
def _sine(tmp, ise, duration=4.0, frequency=0.5, controller="pid-study", ts=0.001, device=None):
    device = device or {"kind": "model", "model": "H"}
    protocol = {"ref": "sine", "controller": controller, "amplitude_m": 0.129, "offset_m": 0.3,
                "frequency_hz": frequency, "duration_s": duration, "ts": ts}
    rf = RunFile.create(tmp, "track", device=device, rig={}, protocol=protocol, controller={"type": "pid"},
                        seed=1, attrs={"ref": "sine", "ts": ts, "test_window_s": [1.0, 1.0 + duration]})
    n = 11
    rf.append(np.vstack([np.arange(n) * 1e-3] + [np.full(n, 0.3)] * 3 + [np.full(n, np.nan)] * 3))
    rf.set_metrics({"ise": ise})
    rf.close("complete")
    return rf.path


def test_runs_of_different_tests_are_never_averaged(tmp_path):
    paths = [_sine(tmp_path, 1e-3, duration=4), _sine(tmp_path, 4e-3, duration=14),
             _sine(tmp_path, 3e-2, duration=4, frequency=2), _sine(tmp_path, 3e-3, duration=4),
             _sine(tmp_path, 9e-3, duration=4, controller="fopid-study")]
    (sim,) = report.tables(report.rows_of(paths))
    assert [r[0] for r in sim.rows] == ["sine 0.5 Hz 4 s", "sine 0.5 Hz 14 s", "sine 2 Hz 4 s"]
    assert sim.columns == ["reference", "H + fopid-study", "H + pid-study", "time (s)"]
    assert sim.rows[0][1:] == ["0.009", "0.002 (n=2)", "4"]  # the same test: averaged
    assert sim.rows[1][1:] == ["-", "0.004", "14"] and sim.rows[2][1:] == ["-", "0.03", "4"]
    assert sim.values[("sine 0.5 Hz 14 s", "H + pid-study")] == pytest.approx(4e-3)


def test_rows_are_labelled_by_what_differs(tmp_path):
    sim = {"kind": "sim"}
    paths = [_sine(tmp_path, 1e-3, ts=0.001, device=sim), _sine(tmp_path, 2e-3, ts=0.002, device=sim)]
    (rig,) = report.tables(report.rows_of(paths))
    assert [r[0] for r in rig.rows] == ["sine ts 0.001 s", "sine ts 0.002 s"]
    one = report.tables(report.rows_of(paths[:1]))[0]
    assert [r[0] for r in one.rows] == ["sine"]  # one test per reference: the plain name, as before


def test_cli_report_table_splits_the_rows(tmp_path):
    from click.testing import CliRunner

    from pservo.cli.main import cli

    paths = [_sine(tmp_path, 1e-3, duration=4), _sine(tmp_path, 4e-3, duration=14),
             _sine(tmp_path, 3e-2, duration=4, frequency=2)]
    res = CliRunner().invoke(cli, ["report", *map(str, paths)])
    assert res.exit_code == 0, res.output
    assert "n=3" not in res.output and "sine 0.5 Hz 14 s" in res.output and "sine 2 Hz 4 s" in res.output


# QA: warm-up runs had no figure ("0 figure(s)")
def test_warmup_run_gets_a_figure(tmp_path):
    from click.testing import CliRunner

    from pservo.cli.main import cli

    runs = tmp_path / "runs"
    res = CliRunner().invoke(cli, ["--device", "model:H", "--runs", str(runs), "-q", "warmup", "--moves", "2"])
    assert res.exit_code == 0, res.output
    (warmup,) = runs.glob("*warmup.h5")
    res = CliRunner().invoke(cli, ["report", str(warmup), "--figures", str(tmp_path / "fig")])
    assert res.exit_code == 0, res.output
    assert "1 figure(s)" in res.stderr
    (png,) = (tmp_path / "fig").glob("*.png")
    assert png.name == f"{warmup.stem}-moves.png" and png.stat().st_size > 1000


# QA: identify (and warm-up) runs showed controller null although they ran a P loop ("4")
@pytest.mark.parametrize("kind", ["identify-step", "identify-dft", "warmup"])
def test_identify_runs_report_the_controller_they_ran(tmp_path, kind):
    rf = RunFile.create(tmp_path, kind, device={"kind": "model", "model": "H"}, rig={},
                        protocol={"kind": kind, "controller": "4"},
                        controller={"description": "4", "expression": "4.0", "kp": 4.0, "type": "pid"}, seed=1)
    n = 11
    rf.append(np.vstack([np.arange(n) * 1e-3] + [np.full(n, 0.3)] * 3 + [np.full(n, np.nan)] * 3))
    rf.close("complete")
    rows = report.rows_of([rf.path])
    assert json.loads(report.to_json(rows))[0]["controller"] == "4"
    lines = report.to_csv(rows).splitlines()
    row = dict(zip(lines[0].split(","), lines[1].split(",")))
    assert row["controller"] == "4" and row["kind"] == kind


def test_a_run_without_a_controller_reports_null(tmp_path):
    rf = RunFile.create(tmp_path, "identify-step", device={"kind": "sim"}, rig={}, protocol={}, controller={},
                        seed=1)
    rf.close("complete")
    assert json.loads(report.to_json(report.rows_of([rf.path])))[0]["controller"] is None

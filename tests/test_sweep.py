"""pservo sweep: sweep files, cases, Dask (a real LocalCluster with 2 workers,
and a real `dask scheduler` + `dask worker` as separate processes), results
file, resume, report. Every row is checked against `pservo track` run on the
same rig, gains and seed (bit for bit equal metrics)."""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import distributed
import pytest
from click.testing import CliRunner

from pservo.cli.main import cli
from pservo.errors import BadInput
from pservo.store.runfile import open_run
from pservo.sweep import load_spec
from pservo.sweep.cases import case_count, case_seeds, case_values
from pservo.sweep.results import SweepResults


SIM_SWEEP = """\
device = "sim"
controllers = ["pid-study"]
references = ["step"]
samples = 2
seed = 5
[vary.kp]
dist = "grid"
values = [5.0, 8.0]
[vary.static_friction_n]
dist = "uniform"
low = 24.0
high = 40.0
"""


def _invoke(*args):
    return CliRunner().invoke(cli, [str(a) for a in args], prog_name="pservo")


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def cluster():
    from distributed import LocalCluster

    c = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0")
    try:
        yield c
    finally:
        c.close()


def test_help_does_not_import_dask():
    code = "import sys; import pservo.cli.app; print(sorted(m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "[]", out.stdout + out.stderr


# spec and cases ------------------------------------------------------------
def test_smallest_sweep_file_parses_as_the_issue_writes_it(tmp_path):
    spec = load_spec(_write(tmp_path / "s.toml", """\
device = "model:H"
controllers = ["pid-study"]
references = ["sine", "step"]
samples = 3
seed = 1
[vary.kp]
dist = "grid"
values = [5.0, 6.786, 8.0]
"""))
    assert case_count(spec) == 9  # 3 grid points x 3 samples
    v = case_values(spec)["kp"]
    assert v.tolist() == [5.0] * 3 + [6.786] * 3 + [8.0] * 3


def test_grids_multiply_and_draws_are_seeded(tmp_path):
    text = """\
controllers = ["pid-study", "fopid-study"]
samples = 4000
seed = 11
[vary.a]
dist = "grid"
values = [1.0, 2.0]
""".replace("[vary.a]", "[vary.kp]") + """
[vary.mass_kg]
dist = "normal"
mean = 2.9
std = 0.3
bounds = [2.5, 3.5]
[vary.supply_gauge_pa]
dist = "lognormal"
mean = 6e5
std = 6e4
[vary."fopid-study.mu"]
dist = "uniform"
low = 0.9
high = 1.3
"""
    spec = load_spec(_write(tmp_path / "s.toml", text))
    assert case_count(spec) == 8000
    a, b = case_values(spec), case_values(spec)
    for k in a:
        assert np.array_equal(a[k], b[k])
    assert np.array_equal(case_seeds(spec)[:10], case_seeds(spec)[:10])
    m = a["mass_kg"]
    assert m.min() >= 2.5 and m.max() <= 3.5
    # truncated normal on [mean - 1.33 sd, mean + 2 sd]: its mean is known in closed form
    from scipy.stats import truncnorm

    lo, hi = (2.5 - 2.9) / 0.3, (3.5 - 2.9) / 0.3
    assert abs(m.mean() - truncnorm.mean(lo, hi, loc=2.9, scale=0.3)) < 4 * 0.3 / math.sqrt(8000)
    s = a["supply_gauge_pa"]  # lognormal with the variable's own mean and std
    assert abs(s.mean() - 6e5) < 4 * 6e4 / math.sqrt(8000)
    assert abs(s.std() - 6e4) < 0.05 * 6e4
    mu = a["fopid-study.mu"]
    assert 0.9 <= mu.min() and mu.max() <= 1.3 and abs(mu.mean() - 1.1) < 0.01


@pytest.mark.parametrize("text, words", [
    ("controllers = []", "controllers"),
    ("controllers = ['pid']\n[vary.kp]\ndist = 'gauss'\nmean = 1.0\nstd = 1.0", "dist"),
    ("controllers = ['pid']\n[vary.frobnicate]\ndist = 'grid'\nvalues = [1.0]", "frobnicate"),
    ("controllers = ['pid']\n[vary.kp]\ndist = 'uniform'\nlow = 2.0\nhigh = 1.0", "low < high"),
    ("controllers = ['pid']\n[vary.kp]\ndist = 'normal'\nmean = 1.0", "std"),
    ("controllers = ['pid']\nreferences = ['zigzag']", "references"),
    ("controllers = ['pid']\nsamples = 0", "samples"),
    ("controllers = ['pid']\ndevice = 'can'", "device"),
    ("controllers = ['pid']\n[vary.lam]\ndist = 'grid'\nvalues = [0.9]", "fopid"),
    ("controllers = ['nofile.toml']", "nofile.toml"),
    ("controllers = ['pid'\n", "sweep file"),
])
def test_bad_sweep_file_is_one_line_exit_2_and_nothing_written(tmp_path, text, words):
    spec = _write(tmp_path / "bad.toml", text)
    out = tmp_path / "out.h5"
    r = _invoke("sweep", spec, "-o", out, "--workers", "1")
    lines = r.stderr.strip().splitlines()
    assert r.exit_code == 2, r.output
    assert len(lines) == 1 and lines[0].startswith("pservo: error: ") and words in lines[0], r.stderr
    assert not out.exists()


# the engine ----------------------------------------------------------------
def _track_metrics(tmp_path: Path, res: SweepResults, row: int) -> dict:
    """The same case run by `pservo --seed S --rig RIG track --controller FILE`."""
    from pservo.controllers import resolve_controller_params, save_controller_file
    from pservo.store.modelfile import read_toml, write_toml

    c = int(res.case[row])
    values = {n: float(res.case_values[n][c]) for n in res.varied}
    case_dir = tmp_path / f"track-{row}"
    case_dir.mkdir()
    rig = read_toml(Path(__file__).resolve().parents[1] / "calibrations/laski/rig-sim.toml", "rig")
    rig["sim"].update({k: v for k, v in values.items() if k != "kp"})
    write_toml(case_dir / "rig.toml", rig)
    ctl = res.controllers[res.controller[row]]
    params = resolve_controller_params(ctl, 1e-3).replace(kp=values["kp"])
    save_controller_file(case_dir / "c.toml", params)
    r = _invoke("--seed", int(res.case_seed[c]), "--rig", case_dir / "rig.toml", "--runs", case_dir / "runs",
                "track", "--ref", res.references[res.ref[row]], "--controller", case_dir / "c.toml")
    assert r.exit_code == 0, r.output
    record = open_run(Path(r.stdout.strip().splitlines()[-1]))
    return record.metrics


@pytest.mark.slow
@pytest.mark.subprocess  # a LocalCluster: worker processes
def test_local_cluster_rows_equal_pservo_track_bit_for_bit(tmp_path, cluster):
    spec_path = _write(tmp_path / "s.toml", SIM_SWEEP)
    out = tmp_path / "out.h5"
    r = _invoke("sweep", spec_path, "-o", out, "--scheduler", cluster.scheduler_address)
    assert r.exit_code == 0, r.output
    assert r.stdout.strip() == str(out)
    res = SweepResults(out)
    assert res.status == "complete" and res.n_rows == 4
    assert list(res.row_status) == ["complete"] * 4
    for row in range(res.n_rows):
        m = _track_metrics(tmp_path, res, row)
        for name in ("ise", "iae", "itae", "max_abs_error"):
            assert res.metrics[name][row] == m[name], (row, name)  # the same code path: bit for bit
    # and the sweep is its own file: json report with each varied parameter by name
    r = _invoke("report", out, "--format", "json")
    assert r.exit_code == 0, r.output
    recs = json.loads(r.stdout)
    assert len(recs) == 4
    for d in recs:
        assert {"controller", "ref", "ise", "iae", "max_abs_error", "status", "kp", "static_friction_n"} <= set(d)
    assert sorted({d["kp"] for d in recs}) == [5.0, 8.0]


@pytest.mark.slow
@pytest.mark.subprocess  # a LocalCluster: worker processes
def test_failed_cases_are_rows_with_their_reason(tmp_path, cluster):
    from pservo.sweep.engine import run_sweep

    spec = load_spec(_write(tmp_path / "s.toml", """\
device = "sim"
controllers = ["pid-study"]
references = ["step"]
[vary.static_friction_n]
dist = "grid"
values = [10.0, 30.0]
[vary.kp]
dist = "grid"
values = [6.786, 4000.0]
"""))
    with distributed.Client(cluster) as client:
        summary = run_sweep(spec, tmp_path / "out.h5", client=client)
    res = SweepResults(summary.path)
    by_case = {(res.case_values["static_friction_n"][c], res.case_values["kp"][c]): i
               for i, c in enumerate(res.case)}
    # Fs 10 N is below the Coulomb friction (22 N): the rig cannot exist
    for kp in (6.786, 4000.0):
        i = by_case[(10.0, kp)]
        assert res.row_status[i] == "error" and "coulomb_friction_n" in res.row_reason[i]
    assert res.row_status[by_case[(30.0, 6.786)]] == "complete"
    i = by_case[(30.0, 4000.0)]  # a gain that makes the loop chatter out of bounds, or at least saturate
    assert res.row_status[i] in ("complete", "failed")
    if res.row_status[i] == "failed":
        assert res.row_reason[i]
    assert summary.failed >= 2


@pytest.mark.slow
@pytest.mark.subprocess  # a LocalCluster: worker processes
def test_resume_runs_only_the_pending_rows_and_gives_the_same_file(tmp_path, cluster):
    from pservo.sweep.engine import run_sweep

    spec_path = _write(tmp_path / "s.toml", SIM_SWEEP)
    spec = load_spec(spec_path)
    out = tmp_path / "out.h5"
    with distributed.Client(cluster) as client:
        run_sweep(spec, out, client=client)
    whole = SweepResults(out)
    with h5py.File(out, "r+") as h5:  # as a kill after two rows leaves it
        h5.attrs["status"] = "running"
        for name in ("ise", "iae"):
            h5["rows"][name][2:] = np.nan
        h5["rows/status"][2:] = np.array(["pending", "pending"], dtype=object)
    assert SweepResults(out).interrupted
    r = _invoke("report", out)
    assert r.exit_code == 0 and "interrupted" in r.stderr
    r = _invoke("sweep", spec_path, "-o", out)  # without --resume: refused, file untouched
    assert r.exit_code == 2 and "--resume" in r.stderr
    with distributed.Client(cluster) as client:
        summary = run_sweep(spec, out, client=client, resume=True)
    assert summary.ran == 2
    again = SweepResults(out)
    assert again.status == "complete"
    assert np.array_equal(again.metrics["ise"], whole.metrics["ise"])
    other = load_spec(_write(tmp_path / "o.toml", SIM_SWEEP.replace("seed = 5", "seed = 6")))
    with pytest.raises(BadInput, match="another sweep"):
        run_sweep(other, out, resume=True)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _dask(*args) -> subprocess.Popen:
    """The `dask` command line of this environment (installed with distributed)."""
    exe = Path(sys.executable).with_name("dask")
    assert exe.exists(), f"no {exe}: is distributed installed (make install)?"
    return subprocess.Popen([str(exe), *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.terminate()
        try:
            p.wait(30)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(30)


@pytest.mark.slow
@pytest.mark.subprocess  # a LocalCluster: worker processes
def test_separate_scheduler_and_worker_processes_give_the_same_results(tmp_path, cluster):
    spec_path = _write(tmp_path / "s.toml", SIM_SWEEP)
    from pservo.sweep.engine import run_sweep

    local = tmp_path / "local.h5"
    with distributed.Client(cluster) as client:
        run_sweep(load_spec(spec_path), local, client=client)
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    scheduler = _dask("scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard")
    worker = None
    try:
        worker = _dask("worker", address, "--nworkers", "1", "--nthreads", "1", "--no-dashboard",
                       "--host", "127.0.0.1")
        deadline = time.monotonic() + 180
        while True:  # ready when a client sees the worker
            try:
                with distributed.Client(address, timeout="5s") as c:
                    c.wait_for_workers(1, timeout=5)
                    break
            except (OSError, TimeoutError):
                assert scheduler.poll() is None and worker.poll() is None, "dask scheduler or worker died"
                assert time.monotonic() < deadline, "dask scheduler and worker not ready in 180 s"
        out = tmp_path / "remote.h5"
        r = _invoke("sweep", spec_path, "-o", out, "--scheduler", address)
        assert r.exit_code == 0, r.output
    finally:
        if worker is not None:
            _stop(worker)
        _stop(scheduler)
    a, b = SweepResults(local), SweepResults(out)
    for name in ("ise", "iae", "itae", "max_abs_error"):
        assert np.array_equal(a.metrics[name], b.metrics[name])
    assert list(a.row_status) == list(b.row_status)


def test_unreachable_scheduler_is_bad_input(tmp_path):
    spec_path = _write(tmp_path / "s.toml", SIM_SWEEP)
    r = _invoke("sweep", spec_path, "-o", tmp_path / "o.h5", "--scheduler", "nonsense")
    assert r.exit_code == 2 and "--scheduler" in r.stderr


# report --------------------------------------------------------------------
def _synthetic(tmp_path: Path) -> Path:
    """A results file written row by row with known ISEs (no simulation)."""
    from pservo.sweep.results import ResultsWriter

    spec = load_spec(_write(tmp_path / "s.toml", """\
controllers = ["pid-study", "fopid-study"]
references = ["sine", "step"]
samples = 1
[vary.mass_kg]
dist = "grid"
values = [2.0, 2.5, 3.0, 3.5, 4.0]
"""))
    values, seeds = case_values(spec), case_seeds(spec)
    w = ResultsWriter.create(tmp_path / "syn.h5", spec, values, seeds)
    # ISE: pid = 1 + case, fopid = 3.5 everywhere on sine, pid wins every step; case 4 fopid step fails
    results = []
    for case in range(5):
        for c in range(2):
            for k in range(2):
                row = (case * 2 + c) * 2 + k
                ise = (1.0 + case) if c == 0 else (3.5 if k == 0 else 10.0)
                status = "failed" if (case == 4 and c == 1 and k == 1) else "complete"
                results.append((row, {"ise": ise, "iae": 1.0, "status": status, "reason": "x" if status != "complete" else ""}))
    w.write(results)
    w.close("complete")
    return tmp_path / "syn.h5"


def test_report_statistics_and_win_share_on_known_values(tmp_path):
    from pservo.analysis import sweepreport

    res = SweepResults(_synthetic(tmp_path))
    s = sweepreport.ise_stats(res, 0, 0)  # pid, sine: ISE 1..5
    assert s["median"] == 3.0 and s["worst"] == 5.0 and s["worst_case"] == 4
    assert s["p90"] == pytest.approx(np.percentile([1, 2, 3, 4, 5], 90))
    s = sweepreport.ise_stats(res, 1, 1)  # fopid step: four complete, one failed
    assert s["complete"] == 4 and s["failed"] == 1
    share = sweepreport.win_share(res, 0)  # sine: pid wins cases 0..2 (1, 2, 3 < 3.5)
    assert share["pid-study"] == pytest.approx(0.6) and share["fopid-study"] == pytest.approx(0.4)
    share = sweepreport.win_share(res, None)  # step: pid wins all five
    assert share["pid-study"] == pytest.approx(0.8)
    r = _invoke("report", tmp_path / "syn.h5", "--figures", tmp_path / "figs")
    assert r.exit_code == 0, r.output
    assert "win share" in r.stdout
    assert sorted(p.name for p in (tmp_path / "figs").iterdir()) == ["syn-ise.png", "syn-sensitivity.png"]
    r = _invoke("report", tmp_path / "syn.h5", "--format", "csv")
    assert r.exit_code == 0 and r.stdout.splitlines()[0].startswith("case,seed,controller,ref,ise")
    assert len(r.stdout.splitlines()) == 21


@pytest.mark.slow
def test_a_sweep_killed_with_sigkill_keeps_its_rows_and_resumes(tmp_path):
    # the sweep and its local cluster in their own process group, killed together mid-way
    spec_path = _write(tmp_path / "s.toml", """\
device = "model:H"
controllers = ["pid-study"]
references = ["step"]
[vary.kp]
dist = "grid"
values = [4.0, 4.5, 5.0, 5.5, 6.0, 6.5, 7.0, 7.5, 8.0, 8.5, 9.0, 9.5, 10.0, 10.5, 11.0, 11.5, 12.0, 12.5,
          13.0, 13.5, 14.0, 14.5, 15.0, 15.5, 16.0, 16.5, 17.0, 17.5, 18.0, 18.5]
""")
    out = tmp_path / "out.h5"
    proc = subprocess.Popen([sys.executable, "-m", "pservo", "-q", "sweep", str(spec_path), "-o", str(out),
                             "--workers", "1", "--chunk-seconds", "0.01"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    done = 0
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                with h5py.File(out, "r", locking=False) as h5:
                    status = h5["rows/status"].asstr()[...]
                done = int(np.sum(status != "pending"))
            except (OSError, KeyError, ValueError):
                done = 0
            if done >= 2:
                break
            time.sleep(0.05)
        assert proc.poll() is None, f"the sweep ended before it could be killed: {proc.stderr.read()!r}"
        assert done >= 2, "no rows finished in 300 s"
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(60)
        proc.stderr.close()
    killed = SweepResults(out)  # readable after kill -9, marked as interrupted
    assert killed.interrupted
    kept = int(np.sum(killed.row_status == "complete"))
    assert 2 <= kept < 30
    r = _invoke("sweep", spec_path, "-o", out, "--resume", "--workers", "1")
    assert r.exit_code == 0, r.output
    resumed = SweepResults(out)
    assert resumed.status == "complete" and "pending" not in set(resumed.row_status)
    assert np.sum(resumed.row_status == "complete") >= 20  # the highest gains may leave the limits: failed rows
    done_before = killed.row_status == "complete"
    assert np.array_equal(resumed.metrics["ise"][done_before], killed.metrics["ise"][done_before])
    # each row as a fresh sweep of that case alone computes it
    from pservo.sweep.engine import run_sweep

    single = load_spec(_write(tmp_path / "one.toml", spec_path.read_text().split("[vary.kp]")[0]
                              + "[vary.kp]\ndist = \"grid\"\nvalues = [10.0]\n"))
    run_sweep(single, tmp_path / "one.h5", workers=1)
    assert SweepResults(tmp_path / "one.h5").metrics["ise"][0] == resumed.metrics["ise"][12]

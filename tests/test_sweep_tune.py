"""Robust and multi-start tuning, the criteria, the loopsim sweep engine and
the lambda-mu map as a sweep, each against an independent reference."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import distributed
import pytest
from click.testing import CliRunner

from pservo.analysis.loopsim import Gains, Loop
from pservo.analysis.tune import criterion_value, track_references, tune
from pservo.cli.main import cli
from pservo.fractional import parse


TS = 1e-3
H = parse("2.325/(s*(0.000725*s^2+0.02704*s+1))")


@pytest.fixture(scope="module")
def cluster():
    from distributed import LocalCluster

    c = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0")
    try:
        yield c
    finally:
        c.close()


@pytest.mark.parametrize("kp", [4.0, 20.0])
def test_criteria_against_closed_form_geometric_sums(kp):
    # P control of 1/s, ZOH: e_{n+1} = q e_n, q = 1 - kp ts, e_0 = r: every criterion is a geometric sum
    from pservo.controllers import params_from_terms

    loop = Loop(parse("1/s"), TS)
    params = params_from_terms(parse(str(kp)), text=str(kp)).replace(ts=TS)
    r0, n = 0.01, 20000
    r = np.full(n, r0)
    q = 1.0 - kp * TS
    want = {
        "ise": TS * r0**2 * (1 - q ** (2 * n)) / (1 - q**2),
        "iae": TS * r0 * (1 - q**n) / (1 - q),
        "itae": TS * TS * r0 * q / (1 - q) ** 2,  # n large: q^n ~ 1e-35
        "itse": TS * TS * r0**2 * q**2 / (1 - q**2) ** 2,
    }
    for name, value in want.items():
        assert criterion_value(name, loop, params, r) == pytest.approx(value, rel=1e-9), name


def test_multi_start_is_deterministic_for_a_seed_and_keeps_the_best():
    refs = track_references(TS, refs=("step",))
    a = tune(H, "pid", refs, TS, starts=3, seed=5, max_evals=150)
    b = tune(H, "pid", refs, TS, starts=3, seed=5, max_evals=150)
    assert a.gains == b.gains and [c for _, c in a.optima] == [c for _, c in b.optima]
    assert len(a.optima) == 3
    best = min(c for _, c in a.optima)
    chosen = next(c for g, c in a.optima if g == a.gains)
    assert chosen == best
    single = tune(H, "pid", refs, TS, starts=1, max_evals=150)
    assert single.gains == a.optima[0][0]  # start 0 is the nominal start whatever the seed
    c = tune(H, "pid", refs, TS, starts=3, seed=6, max_evals=150)
    assert c.optima[1][0] != a.optima[1][0]


def test_robust_tuning_over_copies_of_the_model_is_the_nominal_tuning():
    # the 90th percentile of equal values is that value: the same cost, the same search
    refs = track_references(TS, refs=("step",))
    nominal = tune(H, "pid", refs, TS, max_evals=120)
    robust = tune(H, "pid", refs, TS, max_evals=120, population=[H, H, H], percentile=90)
    assert robust.gains == nominal.gains
    assert robust.percentile == 90 and nominal.percentile is None


def test_population_of_a_sweep_file(tmp_path):
    from pservo.errors import BadInput
    from pservo.sweep import load_spec
    from pservo.sweep.simulate import plant_of, population

    f = tmp_path / "p.toml"
    f.write_text('device = "model:H"\ncontrollers = ["pid"]\nsamples = 4\n[vary.plant_gain]\ndist = "grid"\n'
                 'values = [0.5, 2.0]\n[vary.plant_time_scale]\ndist = "uniform"\nlow = 1.0\nhigh = 2.0\n')
    plants = population(load_spec(f), H)
    assert len(plants) == 8
    w = np.array([3.0, 30.0])
    # gain * H(k s), checked on the frequency response
    from pservo.sweep.cases import case_values

    v = case_values(load_spec(f))
    for i in (0, 7):
        k = v["plant_time_scale"][i]
        assert np.allclose(plants[i].freqresp(w), v["plant_gain"][i] * H.freqresp(k * w), rtol=1e-12)
    assert plant_of(H, 1.0, 1.0) is H
    f.write_text('device = "model:H"\ncontrollers = ["pid"]\n[vary.kp]\ndist = "grid"\nvalues = [1.0]\n')
    with pytest.raises(BadInput, match="plant_gain"):
        population(load_spec(f), H)


def test_cli_tune_robust_prints_nominal_and_robust_and_the_spread(tmp_path):
    f = tmp_path / "p.toml"
    f.write_text('device = "model:H"\ncontrollers = ["pid"]\nreferences = ["step"]\nsamples = 3\nseed = 2\n'
                 '[vary.plant_gain]\ndist = "uniform"\nlow = 0.8\nhigh = 1.2\n')
    out = tmp_path / "c.toml"
    r = CliRunner().invoke(cli, ["--seed", "3", "tune", "H", "--controller", "pid", "--robust", str(f),
                                 "--starts", "2", "--criterion", "iae", "-o", str(out)])
    assert r.exit_code == 0, r.output
    assert "nominal" in r.stdout and "robust" in r.stdout and "p90 IAE" in r.stdout
    assert "spread of the optimum" in r.stdout
    assert "IAE over a population" in out.read_text()


@pytest.mark.slow
@pytest.mark.subprocess  # a LocalCluster: worker processes
def test_loopsim_engine_row_equals_pservo_track_on_the_sine(tmp_path, cluster):
    # two implementations of the loop: the runner with the model device, the tuner's compiled loop
    from pservo.store.runfile import open_run
    from pservo.sweep import load_spec
    from pservo.sweep.engine import run_sweep
    from pservo.sweep.results import SweepResults

    f = tmp_path / "s.toml"
    f.write_text('device = "model:H"\ncontrollers = ["pid-study"]\nreferences = ["sine"]\nengine = "loopsim"\n')
    with distributed.Client(cluster) as client:
        run_sweep(load_spec(f), tmp_path / "o.h5", client=client)
    res = SweepResults(tmp_path / "o.h5")
    r = CliRunner().invoke(cli, ["--device", "model:H", "--runs", str(tmp_path / "runs"), "--seed", "1", "track",
                                 "--ref", "sine", "--controller", "pid-study"])
    assert r.exit_code == 0, r.output
    m = open_run(Path(r.stdout.strip().splitlines()[-1])).metrics
    assert res.row_status[0] == "complete"
    assert res.metrics["ise"][0] == pytest.approx(m["ise"], rel=1e-9)
    assert res.metrics["iae"][0] == pytest.approx(m["iae"], rel=1e-9)


@pytest.mark.slow
@pytest.mark.subprocess  # a LocalCluster: worker processes
def test_lambda_mu_map_as_a_sweep_equals_the_in_process_map(tmp_path, cluster):
    from pservo.analysis.tune import ise_map
    from pservo.sweep.maps import map_sweep

    g = Gains(7.609, 29.365, 0.799, 0.5, 1.0)
    lam, mu, values, results = map_sweep("H", g, TS, -5.0, 5.0, 3, tmp_path / "map.png",
                                         scheduler=cluster.scheduler_address)
    assert results.exists() and values.shape == (3, 3)
    refs = track_references(TS)
    direct = ise_map(Loop(H, TS), refs, g, lam, mu)
    both = np.isfinite(direct) & np.isfinite(values)
    assert both.sum() >= 3
    assert np.all(np.isfinite(direct[np.isfinite(values)]))
    # where the sweep has no value, a run left the rig's limits (max error, soft limits): the rig would stop
    from pservo.sweep.results import SweepResults

    res = SweepResults(results)
    assert set(res.row_status) <= {"complete", "failed"}
    assert all(("diverging" in x or "soft limit" in x) for x in res.row_reason[res.row_status == "failed"])
    # the sweep integrates by the trapezoidal rule, the tuner sums rectangles: one end-point term apart
    assert np.allclose(values[both], direct[both], rtol=1e-2)

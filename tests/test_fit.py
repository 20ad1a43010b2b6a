"""The paper's three fits against records of known models.

References: python-control's ZOH discretisation (an independent library) for
the step model; scipy's exact ZOH closed loop for the integer DFT model; the
real acquisition path (runner + model device, seeded sensor noise) for the
fractional one, whose response is compared with the exact FOTF response."""

import numpy as np
import pytest
from scipy import signal

from pservo.analysis.dft import odd_harmonics
from pservo.analysis.fit import (
    _fo_unstable_zeros,
    fit_fo,
    fit_int,
    fit_percent,
    fit_run,
    fit_tf3,
    fo_response,
)
from pservo.errors import BadInput, RunFailed
from pservo.fractional import parse

TS = 1e-3
RNG_SEED = 1234


def test_fit_percent_is_matlab_compare():
    y = np.array([1.0, 2.0, 3.0, 4.0])
    yhat = np.array([1.0, 2.0, 3.0, 5.0])
    # 100 (1 - |(0,0,0,-1)| / |(-1.5,-0.5,0.5,1.5)|) = 100 (1 - 1/sqrt(5))
    assert fit_percent(y, yhat) == pytest.approx(100 * (1 - 1 / np.sqrt(5.0)))
    assert fit_percent(y, y) == 100.0
    with pytest.raises(BadInput):
        fit_percent(np.ones(5), np.ones(5))


def test_tf3_recovers_the_papers_G_from_a_noisy_step_record():
    import control

    K, Tw, zeta, Tp = 1.0034, 0.045, 0.6082, 0.0542
    g = control.tf([K], np.polymul([Tw**2, 2 * zeta * Tw, 1], [Tp, 1]))
    gd = control.sample_system(g, TS, method="zoh")
    levels = [0.25, 0.35, 0.25, 0.15, 0.25]
    r = np.concatenate([np.full(1000, lv) for lv in levels])
    resp = control.forced_response(gd, T=np.arange(len(r)) * TS, U=r - r[0])
    y = r[0] * K + np.asarray(resp.outputs).ravel()
    y = y + np.random.default_rng(RNG_SEED).normal(0, 3e-6, len(y))
    res = fit_tf3(r, y, TS)
    for name, true in (("K", K), ("Tw", Tw), ("zeta", zeta), ("Tp", Tp)):
        assert res.parameters[name] == pytest.approx(true, rel=0.01), name
        assert 0 < res.uncertainties[name] < 0.01 * true
    assert res.fit_percent > 99.0
    assert parse(res.expression)(1e-9) == pytest.approx(res.parameters["K"], rel=1e-5)


def _p_loop_record(b, a, kp, periods, amplitude=0.02, noise=3e-6):
    """An exact discrete P loop around y = (b/a) u (ZOH plant), square set point."""
    r = np.tile(np.r_[np.full(500, amplitude), np.full(500, -amplitude)], periods)
    y = np.zeros(len(r))
    u = np.zeros(len(r))
    for n in range(len(r)):
        acc = sum(b[i] * u[n - i] for i in range(1, len(b)) if n - i >= 0)
        acc -= sum(a[i] * y[n - i] for i in range(1, len(a)) if n - i >= 0)
        y[n] = acc / a[0]
        u[n] = kp * (r[n] - y[n])
    ym = y + np.random.default_rng(RNG_SEED).normal(0, noise, len(y))
    return kp * (r - ym), ym


def test_int_recovers_H_from_an_exact_zoh_loop():
    K, T1, T2 = 2.325, 0.000725, 0.02704
    numd, dend, _ = signal.cont2discrete(([K], [T1, T2, 1, 0]), TS, "zoh")
    u, y = _p_loop_record(np.ravel(numd), dend, 4.0, 6)
    h = odd_harmonics(u, y, TS, 1000, 4)
    res = fit_int(h, TS, u[-4000:], y[-4000:])
    for name, true in (("K", K), ("T1", T1), ("T2", T2)):
        assert res.parameters[name] == pytest.approx(true, rel=0.005), name
    assert res.fit_percent > 99.0
    assert res.J < 1e-10


def test_fo_argument_principle_counts_like_polynomial_roots():
    # integer orders: T1 s^2 + T2 s + 1 has 2 right-half-plane roots when T2 < 0
    for T1, T2 in ((1e-3, 0.03), (1e-3, -0.03), (1e-2, 1e-4)):
        expected = int(np.sum(np.roots([T1, T2, 1]).real > 0))
        assert _fo_unstable_zeros(T1, 2.0, T2, 1.0) == expected


@pytest.fixture(scope="module")
def fo_dft_run(tmp_path_factory):
    """A DFT run through the real acquisition path on a known FO model with sensor noise."""
    from pservo.runner import run_identify

    tmp = tmp_path_factory.mktemp("fo")
    rig = tmp / "rig.toml"
    rig.write_text(
        '[device]\nkind = "sim"\n[valve]\ncentre_v = 5.0\nmin_v = 0.0\nmax_v = 10.0\n'
        "[limits]\nposition_min_m = 0.05\nposition_max_m = 0.55\nwatchdog_s = 0.05\nmax_error_m = 0.25\n"
        "[model]\ninitial_position_m = 0.3\nnoise_m = 3e-6\n"
    )
    result = run_identify("dft", device="model:2.317/(s*(0.00208*s^1.717+0.02287*s^0.978+1))", rig_path=rig,
                          runs_dir=tmp, seed=5)
    assert result.ok, result.reason
    return result.path


def test_fo_recovery_on_the_real_acquisition_path(fo_dft_run):
    from pservo.store.runfile import open_run

    true = {"K": 2.317, "T1": 0.00208, "q1": 1.717, "T2": 0.02287, "q2": 0.978}
    h_true = parse("2.317/(s*(0.00208*s^1.717+0.02287*s^0.978+1))")
    res = fit_run(open_run(fo_dft_run), "fo")
    w = res.extra["harmonics"].w
    fitted = fo_response([res.parameters[k] for k in ("K", "T1", "q1", "T2", "q2")], w)
    assert np.max(np.abs(fitted / h_true.freqresp(w) - 1)) < 0.01
    for name, value in true.items():
        assert res.parameters[name] == pytest.approx(value, rel=0.05), name
    assert res.fit_percent > 95.0


def test_wrong_kind_and_interrupted_runs_are_refused(fo_dft_run, tmp_path):
    import shutil

    import h5py

    from pservo.store.runfile import open_run

    with pytest.raises(BadInput, match="identify-step"):
        fit_run(open_run(fo_dft_run), "tf3")
    copy = tmp_path / "killed.h5"
    shutil.copy(fo_dft_run, copy)
    with h5py.File(copy, "a") as f:
        f.attrs["status"] = "running"  # what a killed writer leaves
    with pytest.raises(RunFailed, match="interrupted"):
        fit_run(open_run(copy), "int")


def test_cli_fit_writes_a_model_file_only_on_success(fo_dft_run, tmp_path):
    from click.testing import CliRunner

    from pservo.cli.main import cli
    from pservo.store.modelfile import load_model_file

    out = tmp_path / "h.toml"
    res = CliRunner().invoke(cli, ["fit", str(fo_dft_run), "--model", "int", "-o", str(out)])
    assert res.exit_code == 0, res.output
    assert "fit %" in res.output and "J" in res.output
    model = load_model_file(out)
    assert model.fit["method"] == "int" and model.fit["J"] > 0
    assert model.parameters["K"] == pytest.approx(2.317, rel=0.05)
    bad = tmp_path / "g.toml"
    res = CliRunner().invoke(cli, ["fit", str(fo_dft_run), "--model", "tf3", "-o", str(bad)])
    assert res.exit_code == 2
    assert res.output.count("\n") == 1 and "identify-step" in res.output
    assert not bad.exists()


def test_too_few_periods_is_bad_input_and_leaves_no_model_file(fo_dft_run, tmp_path):
    import json
    import shutil

    import h5py

    from pservo.analysis.fit import fit_run_file

    copy = tmp_path / "short.h5"
    shutil.copy(fo_dft_run, copy)
    with h5py.File(copy, "a") as f:
        dft = json.loads(f.attrs["dft"])
        i0 = dft["record_samples"][0]
        dft["record_samples"] = [i0, i0 + dft["samples_per_period"]]  # one period only
        f.attrs["dft"] = json.dumps(dft)
    out = tmp_path / "m.toml"
    with pytest.raises(BadInput, match="too few whole periods"):
        fit_run_file(copy, "fo", out)
    assert not out.exists() and not list(tmp_path.glob("*.tmp"))


def test_an_unstable_fitted_model_is_refused():
    from pservo.analysis.fit import FitResult, check_stable

    def result(method, **p):
        return FitResult(method, "1/s", p, {}, 0.0, 0.0, 1)

    with pytest.raises(RunFailed, match="unstable"):
        check_stable(result("int", K=2.0, T1=1e-3, T2=-0.03))
    with pytest.raises(RunFailed, match="right half plane"):
        check_stable(result("fo", K=2.0, T1=1e-3, q1=2.0, T2=-0.03, q2=1.0))
    check_stable(result("fo", K=2.317, T1=0.00208, q1=1.717, T2=0.02287, q2=0.978))  # the paper's H_FO


# ---------------------------------------------------------------------------
# absurd records: refused, never a model file (QA: 1e200 in a position wrote one)
# ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def step_run(tmp_path_factory):
    """A step identification on the default simulator (the QA reproduction's run)."""
    from pservo.runner import run_identify

    tmp = tmp_path_factory.mktemp("step")
    result = run_identify("step", runs_dir=tmp, seed=3)
    assert result.ok, result.reason
    return result.path


def _altered(src, dst, **samples):
    """A copy of run ``src`` with signals[name][index] = value for name=(index, value)."""
    import shutil

    import h5py

    shutil.copy(src, dst)
    with h5py.File(dst, "a") as f:
        for name, (index, value) in samples.items():
            f["signals"][name][index] = value
    return dst


def _without_ranges(path):
    """Drop the rig and device descriptions: the record then says nothing of its signals' ranges."""
    import h5py

    with h5py.File(path, "a") as f:
        for key in ("rig", "device"):
            del f.attrs[key]
    return path


def _run_for(method, step_run, fo_dft_run):
    return step_run if method == "tf3" else fo_dft_run


@pytest.mark.parametrize("method", ["tf3", "int", "fo"])
@pytest.mark.parametrize("value", [1e200, 1e20, 0.9])
def test_a_position_outside_the_soft_limits_is_bad_input_naming_the_sample(method, value, step_run, fo_dft_run,
                                                                           tmp_path):
    import warnings

    from pservo.analysis.fit import fit_run_file

    run = _altered(_run_for(method, step_run, fo_dft_run), tmp_path / "it.h5", position=(5000, value))
    out = tmp_path / "m.toml"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a numpy/scipy RuntimeWarning would fail the test
        with pytest.raises(BadInput, match=r"signals/position\[5000\] = .* outside the rig's soft limits 0.05..0.55 m"):
            fit_run_file(run, method, out)
    assert not out.exists()


@pytest.mark.parametrize("method", ["int", "fo"])
def test_a_valve_sample_outside_the_valve_range_is_bad_input(method, fo_dft_run, tmp_path):
    from pservo.analysis.fit import fit_run_file

    run = _altered(fo_dft_run, tmp_path / "it.h5", valve=(5000, 1e200))
    out = tmp_path / "m.toml"
    with pytest.raises(BadInput, match=r"signals/valve\[5000\] = 1e\+200 V is outside the valve range 0..10 V"):
        fit_run_file(run, method, out)
    assert not out.exists()


@pytest.mark.parametrize("method", ["tf3", "int", "fo"])
def test_a_nan_sample_is_bad_input_naming_it(method, step_run, fo_dft_run, tmp_path):
    from pservo.analysis.fit import fit_run_file

    run = _altered(_run_for(method, step_run, fo_dft_run), tmp_path / "it.h5", position=(5000, np.nan))
    out = tmp_path / "m.toml"
    with pytest.raises(BadInput, match=r"signals/position\[5000\] = nan is not finite"):
        fit_run_file(run, method, out)
    assert not out.exists()


def test_samples_outside_the_analysed_window_are_not_judged(step_run, tmp_path):
    from pservo.analysis.fit import fit_run_file

    run = _altered(step_run, tmp_path / "it.h5", position=(10, 1e200))  # in the approach, before the window
    result, out = fit_run_file(run, "tf3", tmp_path / "m.toml")
    assert out.exists() and result.fit_percent > 90


@pytest.mark.parametrize("method", ["tf3", "int", "fo"])
def test_a_fit_that_overflows_fails_without_a_model_file_or_warnings(method, step_run, fo_dft_run, tmp_path):
    """Without recorded ranges the up-front check cannot judge 1e200: the fit's own guard must."""
    import warnings

    from pservo.analysis.fit import fit_run_file

    run = _without_ranges(_altered(_run_for(method, step_run, fo_dft_run), tmp_path / "it.h5",
                                   position=(5000, 1e200)))
    out = tmp_path / "m.toml"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(RunFailed, match="fit failed") as info:
            fit_run_file(run, method, out)
    assert "\n" not in str(info.value)
    assert not out.exists()


def test_tf3_refuses_a_solution_that_never_left_its_start(step_run):
    """1e20 m in one sample: finite J, but the optimiser stays on its starting guess (K=1, Tw=0.02, zeta=0.7)."""
    from pservo.store.runfile import open_run

    rec = open_run(step_run)
    i0, i1 = rec.test_window
    r, y = rec.signals["reference"][i0:i1], rec.signals["position"][i0:i1].copy()
    y[3750] = 1e20
    with pytest.raises(RunFailed, match="did not move from its start"):
        fit_tf3(r, y, rec.ts)


def test_non_finite_results_are_never_accepted():
    from pservo.analysis.fit import FitResult, _check_result

    good = dict(K=1.0, Tw=0.04, zeta=0.5, Tp=0.09)
    sig = {k: 0.01 for k in good}
    _check_result(FitResult("tf3", "1/s", good, sig, 0.3, 95.0, 100))
    for J, fit, params, sigmas, what in (
        (np.inf, 95.0, good, sig, "J = inf"),
        (0.3, np.nan, good, sig, "fit % = nan"),
        (0.3, 95.0, {**good, "K": np.nan}, sig, "K = nan"),
        (0.3, 95.0, good, {**sig, "Tp": np.inf}, r"sigma\(Tp\) = inf"),
    ):
        with pytest.raises(RunFailed, match=what):
            _check_result(FitResult("tf3", "1/s", params, sigmas, J, fit, 100))


def test_cli_fit_of_an_absurd_position_is_one_line_exit_2_and_no_file(step_run, tmp_path):
    from click.testing import CliRunner

    from pservo.cli.main import cli

    run = _altered(step_run, tmp_path / "it.h5", position=(5000, 1e200))
    out = tmp_path / "m.toml"
    res = CliRunner().invoke(cli, ["fit", str(run), "--model", "tf3", "-o", str(out)])
    assert res.exit_code == 2
    assert res.output.count("\n") == 1 and "signals/position[5000]" in res.output
    assert "Warning" not in res.output
    assert not out.exists()

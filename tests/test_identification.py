"""Identification you can trust (issue 11): noise of each harmonic, the fitted band,
the exact sampled response, parameters on bounds, quality measures, dead time.

References: white noise of known variance (the Fourier coefficients' variance in
closed form), a 40-digit mpmath matrix exponential (the sampled response and
the tf3 discretisation), exact discrete loops built with scipy, the real
acquisition path on known models (the model device, exact ZOH), a whole-sample
shift (an exact delay), and the chi-square law of the Ljung-Box statistic."""

import math

import mpmath as mp
import numpy as np
import pytest
from scipy import signal

from pservo.analysis.dft import (
    Harmonics,
    frf_relative_sigma,
    noise_band,
    odd_harmonics,
    sampled_response,
)
from pservo.analysis.fit import (
    FO_NAMES,
    INT_NAMES,
    delay_asked,
    fit_fo,
    fit_int,
    fit_run,
    int_response,
    ljung_box,
    model_response,
    tf3_discrete,
    to_model,
)
from pservo.errors import RunFailed
from pservo.fractional import parse

TS = 1e-3
N_PER = 1000
H_INT = dict(K=2.325, T1=0.000725, T2=0.02704)
H_FO = dict(K=2.317, T1=0.00208, q1=1.717, T2=0.02287, q2=0.978)
H_FO_TEXT = "2.317/(s*(0.00208*s^1.717+0.02287*s^0.978+1))"


def _square(periods, n=N_PER, amplitude=1.0):
    k = np.arange(periods * n)
    return np.where((k % n) < n // 2, amplitude, -amplitude)


# ---------------------------------------------------------------------------
# noise of each harmonic, band
# ---------------------------------------------------------------------------


def test_period_scatter_gives_the_variance_of_white_noise():
    # y = 0.5 u + e, e white of sigma s: each period's coefficient (2/n) sum e e^{-j..}
    # has variance 4 s^2 / n, the mean of P periods 4 s^2 / (n P); u has none.
    n, periods, s = 200, 40, 1e-3
    u = _square(periods, n)
    e = np.random.default_rng(11).normal(0.0, s, len(u))
    h = odd_harmonics(u, 0.5 * u + e, TS, n, rel_floor=0.0, max_fraction_of_nyquist=1.0)
    expected = 4 * s**2 / (n * periods)
    ratio = h.var_y / expected
    assert len(h.k) == 50
    assert np.mean(ratio) == pytest.approx(1.0, abs=0.08)  # 50 harmonics x 78 dof: 1.6 % spread
    assert np.all(h.var_u < 1e-25)  # rounding of a repeated unit square wave
    assert np.all(np.abs(h.cov_yu) < 1e-12 * expected)
    # and the response's relative sigma is sqrt(var_y) / |Y| when u is noiseless
    assert frf_relative_sigma(h) == pytest.approx(np.sqrt(h.var_y) / np.abs(h.y), rel=1e-9)


def _synthetic(rel_sigma):
    k = np.arange(1, 2 * len(rel_sigma), 2)
    u = np.ones(len(k), dtype=complex)
    y = np.full(len(k), 0.5 + 0.1j)
    return Harmonics(k=k, w=2 * np.pi * k, u=u, y=y, period_s=1.0, n_periods=10, var_u=np.zeros(len(k)),
                     var_y=(np.asarray(rel_sigma) * np.abs(y)) ** 2, cov_yu=np.zeros(len(k), dtype=complex))


def test_the_band_ends_before_the_first_harmonic_at_the_noise():
    h = _synthetic([0.001, 0.01, 0.05, 0.099, 0.2, 0.05, 0.01])
    assert list(noise_band(h)) == [0, 1, 2, 3]  # the 5th is at the noise; what lies above is not fitted
    assert list(noise_band(h, min_snr=4.0)) == [0, 1, 2, 3, 4, 5, 6]
    with pytest.raises(RunFailed, match="even the fundamental is at the noise"):
        noise_band(_synthetic([0.5, 0.01]))


# ---------------------------------------------------------------------------
# the exact sampled response (what removed the noiseless bias)
# ---------------------------------------------------------------------------


def _mp_zoh_response(K, T1, T2, w, ts):
    """H_d(e^{jw ts}) of K/(s (T1 s^2 + T2 s + 1)) with a held input: C (zI - Ad)^-1 Gamma,
    Ad and Gamma from a 40-digit matrix exponential (state space: independent of the alias sum)."""
    mp.mp.dps = 40
    a = mp.matrix([[0, 1, 0], [0, 0, 1], [0, -1 / mp.mpf(T1), -mp.mpf(T2) / mp.mpf(T1)]])
    m = mp.zeros(4, 4)
    for i in range(3):
        for j in range(3):
            m[i, j] = a[i, j] * ts
    m[2, 3] = mp.mpf(ts)
    e = mp.expm(m)
    ad = e[0:3, 0:3]
    gamma = e[0:3, 3]
    c = mp.matrix([[K / mp.mpf(T1), 0, 0]])
    out = []
    for wi in w:
        z = mp.exp(1j * mp.mpf(wi) * ts)
        out.append(complex((c * mp.inverse(z * mp.eye(3) - ad) * gamma)[0]))
    return np.array(out)


def test_sampled_response_is_the_exact_zoh_response():
    w = 2 * np.pi * np.array([1.0, 5.0, 25.0, 63.0, 125.0])  # up to a quarter of the Nyquist frequency
    ref = _mp_zoh_response(H_INT["K"], H_INT["T1"], H_INT["T2"], w, TS)
    mine = sampled_response(lambda x: int_response([H_INT[n] for n in INT_NAMES], x), w, TS)
    assert np.max(np.abs(mine / ref - 1)) < 1e-7
    # the l = 0 term alone (what the fits used before) is 4e-4 off at the top harmonic
    l0 = int_response([H_INT[n] for n in INT_NAMES], w) * (1 - np.exp(-1j * w * TS)) / (1j * w * TS)
    assert np.max(np.abs(l0 / ref - 1)) > 1e-4


def test_tf3_discretisation_against_a_40_digit_matrix_exponential():
    mp.mp.dps = 40
    for K, Tw, zeta, Tp in ((1.0034, 0.045, 0.6082, 0.0542), (1.0, 0.05, 1.0, 0.05), (10.0, 2.0, 3.0, 2.0),
                            (2.0, 0.01, 3.0, 1e-4), (1.0, 0.05, 0.05, 0.0707)):
        den = [mp.mpf(Tw) ** 2 * Tp, mp.mpf(Tw) ** 2 + 2 * zeta * Tw * mp.mpf(Tp), 2 * zeta * mp.mpf(Tw) + Tp, 1]
        # companion form in 40 digits (conditioning is no issue at that precision)
        a = mp.matrix([[0, 1, 0], [0, 0, 1], [-den[3] / den[0], -den[2] / den[0], -den[1] / den[0]]])
        m = mp.zeros(4, 4)
        for i in range(3):
            for j in range(3):
                m[i, j] = a[i, j] * TS
        m[2, 3] = mp.mpf(TS)
        e = mp.expm(m)
        ad, gamma = e[0:3, 0:3], e[0:3, 3]
        c = mp.matrix([[K / den[0], 0, 0]])
        h = [(c * ad**n * gamma)[0] for n in range(3)]
        lam = mp.eig(ad)[0]
        a_ref = [1, -(lam[0] + lam[1] + lam[2]), lam[0] * lam[1] + lam[0] * lam[2] + lam[1] * lam[2],
                 -lam[0] * lam[1] * lam[2]]
        a_ref = np.array([float(mp.re(x)) for x in a_ref])
        b_ref = np.array([0.0, float(h[0]), float(h[1] + a_ref[1] * h[0]),
                          float(h[2] + a_ref[1] * h[1] + a_ref[2] * h[0])])
        b, a_mine = tf3_discrete(K, Tw, zeta, Tp, TS)
        assert np.max(np.abs(a_mine - a_ref)) < 1e-13
        assert np.max(np.abs(b - b_ref)) < 1e-12 * np.max(np.abs(b_ref)), (K, Tw, zeta, Tp)


# ---------------------------------------------------------------------------
# recovery within the reported uncertainty (real acquisition path, known models)
# ---------------------------------------------------------------------------

RIG = ('[device]\nkind = "sim"\n[valve]\ncentre_v = 5.0\nmin_v = 0.0\nmax_v = 10.0\n'
       "[limits]\nposition_min_m = 0.05\nposition_max_m = 0.55\nwatchdog_s = 0.05\nmax_error_m = 0.25\n"
       "[model]\ninitial_position_m = 0.3\n{noise}")


def _model_run(tmp, expression, noise=None, seed=5):
    from pservo.runner import run_identify

    rig = tmp / "rig.toml"
    rig.write_text(RIG.format(noise=f"noise_m = {noise}\n" if noise else ""))
    result = run_identify("dft", device=f"model:{expression}", rig_path=rig, runs_dir=tmp, seed=seed)
    assert result.ok, result.reason
    return result.path


@pytest.fixture(scope="module")
def noiseless_fo_run(tmp_path_factory):
    return _model_run(tmp_path_factory.mktemp("nl"), H_FO_TEXT)


def test_noiseless_fo_recovery_is_within_the_reported_uncertainty(noiseless_fo_run):
    """Before: up to 9.8 sigma off (l = 0 ZOH factor, and a sigma blind to the FO
    transient that is still dying out). Now the exact sampled response, and the
    transient is in the period-to-period scatter that weights the fit."""
    from pservo.store.runfile import open_run

    res = fit_run(open_run(noiseless_fo_run), "fo")
    for name, true in H_FO.items():
        sigma = res.uncertainties[name]
        assert sigma is not None and 0 < sigma < 1e-4 * abs(true), name
        assert abs(res.parameters[name] - true) < 3 * sigma, (name, res.parameters[name], sigma)
    assert res.quality["chi2_per_dof"] < 3


@pytest.fixture(scope="module")
def noisy_fo_run(tmp_path_factory):
    return _model_run(tmp_path_factory.mktemp("noisy"), H_FO_TEXT, noise=3e-6, seed=8)


def test_the_papers_unweighted_J_has_sandwich_sigmas_that_cover_the_truth(noisy_fo_run):
    from pservo.store.runfile import open_run

    paper = fit_run(open_run(noisy_fo_run), "fo", weighting="paper")
    noise = fit_run(open_run(noisy_fo_run), "fo")
    for name, true in H_FO.items():
        assert abs(paper.parameters[name] - true) < 3 * paper.uncertainties[name], name
        # the maximum-likelihood cost is the more precise estimator
        assert noise.uncertainties[name] < paper.uncertainties[name], name
    assert paper.quality["weighting"] == "paper" and to_model(paper, "x").fit["weighting"] == "paper"


def test_noisy_fo_recovery_is_within_the_reported_uncertainty(noisy_fo_run):
    from pservo.store.runfile import open_run

    res = fit_run(open_run(noisy_fo_run), "fo")
    for name, true in H_FO.items():
        assert abs(res.parameters[name] - true) < 3 * res.uncertainties[name], name
    q = res.quality
    assert 1 < q["band_harmonics"][1] < 125  # the top harmonics are at the noise: not fitted
    assert 0.5 < q["chi2_per_dof"] < 2.0  # residuals at the noise
    assert q["whiteness"]["p"] > 1e-3
    # the largest errors are those of the noise: each harmonic's within 4 sigma of it
    h = res.extra["harmonics"]
    from pservo.analysis.fit import predicted_ratio

    err = np.abs(predicted_ratio(res, h.w) / h.ratio - 1)
    assert np.all(err < 4 * frf_relative_sigma(h))
    assert q["max_gain_error_db"] < 1.0 and q["max_phase_error_deg"] < 15.0


# ---------------------------------------------------------------------------
# exact discrete loops: bounds, delay
# ---------------------------------------------------------------------------


def _p_loop(b, a, kp=4.0, periods=8, amplitude=0.02, noise=3e-6, seed=3):
    """u, y of an exact discrete P loop around y = (b/a) u (a ZOH plant), square set point, sensor noise."""
    r = np.tile(np.r_[np.full(N_PER // 2, amplitude), np.full(N_PER // 2, -amplitude)], periods)
    n_e = np.random.default_rng(seed).normal(0, noise, len(r))
    y = np.zeros(len(r))
    u = np.zeros(len(r))
    for n in range(len(r)):
        acc = sum(b[i] * u[n - i] for i in range(1, len(b)) if n - i >= 0)
        acc -= sum(a[i] * y[n - i] for i in range(1, len(a)) if n - i >= 0)
        y[n] = acc / a[0]
        u[n] = kp * (r[n] - y[n] - n_e[n])
    keep = slice(2 * N_PER, None)  # two settling periods dropped
    return u[keep], (y + n_e)[keep]


def _zoh(num, den, delay_samples=0):
    numd, dend, _ = signal.cont2discrete((num, den), TS, "zoh")
    return np.r_[np.zeros(delay_samples), np.ravel(numd)], np.r_[dend, np.zeros(delay_samples)]


@pytest.fixture(scope="module")
def delayed_int_loop():
    K, T1, T2 = H_INT.values()
    return _p_loop(*_zoh([K], [T1, T2, 1, 0], delay_samples=6))


def test_int_delay_is_identified_on_an_exact_discrete_loop(delayed_int_loop):
    u, y = delayed_int_loop
    h = odd_harmonics(u, y, TS, N_PER)
    plain = fit_int(h, TS, u, y)
    asked, res = delay_asked(plain)
    assert asked  # the phase asks for a delay
    truth = dict(H_INT, T=6 * TS)  # six whole samples: exp(-6 ts s), exactly
    for name, true in truth.items():
        assert abs(res.parameters[name] - true) < 3 * res.uncertainties[name], name
    assert res.uncertainties["T"] < 1e-4
    assert res.quality["chi2_per_dof"] < plain.quality["chi2_per_dof"]
    assert res.expression.endswith("*exp(-0.006*s)") or "exp(-0.00" in res.expression
    # the expression parses (fo-core's grammar) to the same exact response, phase -wT included
    w = h.w[:10]
    assert np.max(np.abs(parse(res.expression).freqresp(w) / model_response("int", res.parameters, w) - 1)) < 1e-5


def test_no_delay_is_reported_on_its_bound_without_sigma():
    K, T1, T2 = H_INT.values()
    u, y = _p_loop(*_zoh([K], [T1, T2, 1, 0]))
    h = odd_harmonics(u, y, TS, N_PER)
    plain = fit_int(h, TS, u, y)
    asked, res = delay_asked(plain)
    assert not asked
    if "T" in res.on_bound:  # a delay of 0 is the lower bound
        assert res.parameters["T"] == 0.0 and res.uncertainties["T"] is None
        assert "exp" not in res.expression
    else:  # or a delay indistinguishable from 0
        assert abs(res.parameters["T"]) < 3 * res.uncertainties["T"]


def test_fo_delay_on_the_real_acquisition_path(noiseless_fo_run):
    """The model device's output shifted by 4 whole samples: exactly H_FO(s) exp(-4 ts s)
    sampled (a whole-sample delay commutes with sampling), whatever made u."""
    from pservo.analysis.fit import valve_centre
    from pservo.store.runfile import open_run

    d = 4
    record = open_run(noiseless_fo_run)
    n_per = int(record.attrs["dft"]["samples_per_period"])
    i0, i1 = (int(v) for v in record.attrs["dft"]["record_samples"])
    u = record.signals["valve"][i0:i1] - valve_centre(record)
    y = record.signals["position"][i0 - d:i1 - d]
    h = odd_harmonics(u, y, TS, n_per)
    res = fit_fo(h, TS, u, y, delay=True)
    for name, true in dict(H_FO, T=d * TS).items():
        sigma = res.uncertainties[name]
        assert abs(res.parameters[name] - true) < max(3 * sigma, 1e-9), (name, res.parameters[name], sigma)
    assert abs(res.parameters["T"] - d * TS) < 1e-6


def test_a_parameter_on_its_bound_has_no_sigma_and_the_model_file_says_so():
    # An integer plant with an extra lag: H_FO would need q1 > 2; q1 ends on its bound.
    K, T1, T2 = H_INT.values()
    den = np.polymul([T1, T2, 1, 0], [1 / 150.0, 1])
    u, y = _p_loop(*_zoh([K], den))
    h = odd_harmonics(u, y, TS, N_PER)
    res = fit_fo(h, TS, u, y)
    assert res.on_bound == {"q1": 2.0}
    assert res.uncertainties["q1"] is None
    assert all(res.uncertainties[n] > 0 for n in FO_NAMES if n != "q1")
    model = to_model(res, "synthetic")
    assert model.fit["on_bound"] == {"q1": 2.0}
    assert "q1_sigma" not in model.parameters and "K_sigma" in model.parameters


# ---------------------------------------------------------------------------
# whiteness
# ---------------------------------------------------------------------------


def test_ljung_box_rejects_at_its_nominal_rate_on_white_noise_and_always_on_ar1():
    rng = np.random.default_rng(2024)
    real = [ljung_box(rng.normal(size=64), 10)["p"] for _ in range(2000)]
    cplx = [ljung_box(rng.normal(size=100) + 1j * rng.normal(size=100), 10)["p"] for _ in range(2000)]
    # the p-value of white noise is uniform: 5 % below 0.05 (binomial sd 0.5 %; the test is
    # slightly liberal at small n, about 6.5 % here)
    assert 0.035 < np.mean(np.array(real) < 0.05) < 0.08
    assert 0.035 < np.mean(np.array(cplx) < 0.05) < 0.08
    e = signal.lfilter([1.0], [1.0, -0.7], rng.normal(size=64))
    assert ljung_box(e, 10)["p"] < 1e-4


# ---------------------------------------------------------------------------
# the CLI and the model file
# ---------------------------------------------------------------------------


def test_cli_fit_prints_the_quality_and_writes_band_bounds_and_delay(noiseless_fo_run, tmp_path):
    import shutil

    from click.testing import CliRunner

    from pservo.cli.main import cli
    from pservo.store.modelfile import load_model_file

    run = shutil.copy(noiseless_fo_run, tmp_path / "dft.h5")
    out, png = tmp_path / "fo.toml", tmp_path / "fo.png"
    res = CliRunner().invoke(cli, ["fit", str(run), "--model", "fo", "--delay", "-o", str(out), "--plot", str(png)])
    assert res.exit_code == 0, res.output
    for text in ("largest gain error (dB)", "largest phase error (deg)", "whiteness p (Ljung-Box)", "fitted band",
                 "chi2 / dof"):
        assert text in res.output, text
    model = load_model_file(out)
    fit = model.fit
    assert fit["band_rad_s"][0] == pytest.approx(2 * np.pi) and fit["band_rad_s"][1] <= 2 * np.pi * 125 + 1e-9
    assert fit["points"] == len(fit["harmonics"])
    assert {"Q", "dof", "p", "test", "lags"} <= set(fit["whiteness"])
    assert fit["max_gain_error_db"] >= 0 and fit["max_phase_error_deg"] >= 0
    # no delay in this record: T ends on its lower bound 0, recorded as such, with no sigma
    if "T" in fit.get("on_bound", {}):
        assert model.parameters["T"] == 0.0 and "T_sigma" not in model.parameters
    assert png.stat().st_size > 10_000
    bad = CliRunner().invoke(cli, ["fit", str(run), "--model", "tf3", "--delay"])
    assert bad.exit_code == 2 and bad.output.count("\n") == 1 and "--delay applies" in bad.output


@pytest.mark.parametrize("method", ["int", "fo"])
def test_a_fractional_sample_delay_is_identified_through_the_model_device(method, tmp_path):
    """The real acquisition path on a known model with a dead time of 4.5 samples
    (fo-core's model device: modified z-transform / exact pulse response) and sensor
    noise: every parameter, T included, within 3 of its reported sigmas."""
    from pservo.store.runfile import open_run

    truth = dict(H_INT if method == "int" else H_FO, T=0.0045)
    text = ("2.325/(s*(0.000725*s^2+0.02704*s+1))" if method == "int" else H_FO_TEXT) + "*exp(-0.0045*s)"
    res = fit_run(open_run(_model_run(tmp_path, text, noise=3e-6, seed=4)), method, delay=True)
    for name, true in truth.items():
        assert abs(res.parameters[name] - true) < 3 * res.uncertainties[name], name
    assert res.uncertainties["T"] < 2e-5
    assert res.quality["chi2_per_dof"] < 2.0

"""Controllers: the per-sample filters against independent references (scipy
filtering of the same sections, closed-form sums, the exact C_FO(jw)), the
anti-windup and bumpless behaviour, files and bad input."""

import math

import numpy as np
import pytest
import scipy.signal as sig

from pservo.controllers import (
    ControllerParams,
    Implementation,
    SumOfPowersController,
    load_controller,
    load_controller_file,
    save_controller_file,
)
from pservo.errors import BadInput
from pservo.fractional import FOTF

WIDE = dict(u_min=-1e9, u_max=1e9)


def run(ctrl, errors):
    ctrl.reset()
    return np.array([ctrl.update(float(e), 0.0) for e in errors])


def test_shipped_controllers_have_the_papers_gains():
    pid = load_controller("pid")
    assert (pid.params.kp, pid.params.ki, pid.params.kd) == (6.786, 0.07022, 0.0216)
    fo = load_controller("fopid")
    p = fo.params
    assert (p.kp, p.ki, p.kd, p.lam, p.mu) == (7.609, 29.365, 0.799, 0.011, 1.134)
    assert fo.ts == 1e-3 and (fo.u_min, fo.u_max) == (-5.0, 5.0)
    w = np.array([0.3, 3.0, 30.0])
    ideal = 7.609 + 29.365 * (1j * w) ** -0.011 + 0.799 * (1j * w) ** 1.134
    assert np.allclose(fo.ideal_tf().freqresp(w), ideal, rtol=1e-14)


def test_expression_equals_the_shipped_fopid():
    # the same operators; the shipped file also matches its loop to H_FO, one gain trim
    a = load_controller("7.609+29.365*s^-0.011+0.799*s^1.134")
    b = load_controller("fopid")
    w = np.logspace(-1, 2.5, 20)
    assert 0.99 < b.loop_match.gain < 1.0
    assert np.allclose(b.loop_match.gain * a.discrete_freqresp(w), b.discrete_freqresp(w), rtol=1e-12)


def test_fopid_discrete_response_matches_the_ideal_in_band():
    # issue 3: within 0.1 dB and 0.5 deg of C_FO(jw) from 0.1 to 300 rad/s at ts = 1 ms
    c = load_controller("fopid")
    w = np.logspace(-1, math.log10(300.0), 1000)
    w_ref = w.copy()
    ideal = 7.609 + 29.365 * (1j * w_ref) ** -0.011 + 0.799 * (1j * w_ref) ** 1.134
    ratio = c.discrete_freqresp(w) / ideal
    assert np.max(np.abs(20 * np.log10(np.abs(ratio)))) <= 0.1
    assert np.max(np.abs(np.degrees(np.angle(ratio)))) <= 0.5


def test_p_controller_is_a_clamped_gain():
    c = load_controller("4")
    c.reset()
    assert c.update(1.0, 0.75) == pytest.approx(1.0)
    assert c.update(3.0, 0.0) == 5.0  # clamped to the valve range
    assert c.update(-3.0, 0.0) == -5.0


def test_pid_integral_is_the_trapezoidal_sum():
    ts = 1e-3
    c = SumOfPowersController(ControllerParams(type="pid", ki=2.0, ts=ts, **WIDE))
    u = run(c, np.ones(50))
    n = np.arange(50)
    assert np.allclose(u, 2.0 * ts * (n + 0.5), rtol=1e-13)


@pytest.mark.parametrize("spec", ["fopid", "pid", "1.5+0.7*s^-0.5+0.02*s^0.6+0.3*s^-1.3"])
def test_update_equals_scipy_filtering_of_the_same_sections(spec):
    base = load_controller(spec)
    c = base.__class__(base.params.replace(u_min=-1e9, u_max=1e9))
    rng = np.random.default_rng(7)
    e = np.cumsum(rng.normal(0, 1e-3, 4000))
    u = run(c, e)
    ref = c.kp * e
    for (k, a), op in zip(c._int_terms + c._der_terms, c.operators):
        d = op.design
        y = e.copy()
        for r, cc in zip(d.r, d.c):
            p = 1.0 - cc
            q = p - r * cc
            y = sig.lfilter([1.0, -q], [1.0, -p], y)
        y = d.gain * y
        if d.integrator:
            y = sig.lfilter([d.ts / 2, d.ts / 2], [1.0, -1.0], y)  # trapezoidal integral
        ref = ref + c.gain_trim * k * y  # kp carries the trim already
    assert np.max(np.abs(u - ref)) <= 1e-9 * np.max(np.abs(ref))


def test_time_domain_matches_discrete_freqresp():
    # steady-state sine through the real-time filter vs the claimed response
    c = load_controller("2+0.5*s^0.7", ts=1e-3)
    c = c.__class__(c.params.replace(**WIDE))
    w = 150.0
    n = np.arange(6000)
    e = np.sin(w * n * 1e-3)
    u = run(c, e)[-2000:]
    t = n[-2000:] * 1e-3
    basis = np.column_stack([np.sin(w * t), np.cos(w * t)])
    coef = np.linalg.lstsq(basis, u, rcond=None)[0]
    measured = coef[0] + 1j * coef[1]
    assert measured == pytest.approx(c.discrete_freqresp(np.array([w]))[0], rel=1e-6)


def test_anti_windup_clamps_the_integral():
    c = load_controller("1+10*s^-1")
    c = c.__class__(c.params.replace(u_min=-1.0, u_max=1.0))
    c.reset()
    for _ in range(2000):  # 2 s at the upper limit
        assert c.update(2.0, 0.0) == 1.0
    assert c._i_out == 0.0  # P alone saturates: the integral never advanced
    # the error reverses: the command follows at once (a wound-up integral, 40 V, would hold it at +1)
    u = c.update(-0.5, 0.0)
    assert u == pytest.approx(-0.5 - 10 * 1e-3 * 0.5 * 0.5, abs=1e-12)


def test_fractional_integral_is_clamped_too():
    c = load_controller("7.609+29.365*s^-0.011")
    c.reset()
    for _ in range(1000):
        assert c.update(1.0, 0.0) == 5.0  # saturated all along
    assert c._i_out == 0.0  # the P part alone saturates: the fractional integral is held
    free = SumOfPowersController(c.params.replace(**WIDE))
    u_free = run(free, np.ones(1000))
    assert u_free[-1] - 7.609 > 25.0  # what it would have wound up to
    assert c.update(-0.05, 0.0) < 0


def test_bumpless_start():
    c = load_controller("fopid")
    c.reset(measurement=0.2, output=1.3)
    assert c.update(0.25, 0.2) == pytest.approx(1.3, abs=1e-12)
    # then no bump: the mismatch fades with the slowest time constant
    u = np.array([c.update(0.25, 0.2) for _ in range(200)])
    assert np.max(np.abs(np.diff(np.r_[1.3, u]))) < 1e-4
    p = load_controller("pid")
    p.reset(measurement=0.3, output=-0.4)
    assert p.update(0.3, 0.3) == pytest.approx(-0.4, abs=1e-12)
    assert p.update(0.3, 0.3) == pytest.approx(-0.4, abs=1e-12)


def test_derivative_on_measurement_has_no_kick():
    params = ControllerParams(type="fopid", kp=2.0, kd=0.1, mu=1.0, derivative_on="measurement", **WIDE)
    c = SumOfPowersController(params)
    c.reset()
    c.update(0.0, 0.0)
    assert c.update(1.0, 0.0) == pytest.approx(2.0, abs=1e-12)  # only Kp * step
    on_error = c.__class__(params.replace(derivative_on="error"))
    on_error.reset()
    on_error.update(0.0, 0.0)
    assert on_error.update(1.0, 0.0) > 10.0  # the derivative kick


def test_gl_short_memory_has_bounded_state_and_full_memory_matches_binomial():
    impl = Implementation(method="grunwald-letnikov", memory=50)
    params = ControllerParams(type="fopid", kd=1.0, mu=0.5, implementation=impl, **WIDE)
    c = SumOfPowersController(params)
    u = run(c, np.ones(200))
    assert len(c.operators[0].hist) == 50
    # step response of the GL sum: ts^-a * partial sums of binomial weights
    w = [1.0]
    for j in range(1, 51):
        w.append(w[-1] * (1 - 1.5 / j))
    expect = (1e-3) ** -0.5 * np.cumsum(w)
    assert np.allclose(u[:51], expect, rtol=1e-12)
    # and tends to t^-a / Gamma(1 - a) of the continuous derivative of a step
    full = c.__class__(params.replace(implementation=Implementation(method="grunwald-letnikov", memory=0)))
    uf = run(full, np.ones(2000))
    t = 2000 * 1e-3
    assert uf[-1] == pytest.approx(t**-0.5 / math.gamma(0.5), rel=2e-3)


@pytest.mark.parametrize("method", ["oustaloup", "refined-oustaloup", "fit"])
def test_every_method_runs_and_is_stable(method):
    impl = Implementation(method=method, order=7)
    c = SumOfPowersController(ControllerParams(type="fopid", kp=7.609, ki=29.365, lam=0.011, kd=0.799, mu=1.134, implementation=impl))
    u = run(c, 0.01 * np.sin(np.arange(3000) * 0.01))
    assert np.all(np.isfinite(u)) and np.max(np.abs(u)) < 5.0
    for op in c.operators:
        assert np.all(np.abs(1.0 - np.array(op.design.c)) < 1.0)  # poles inside the unit circle


def test_file_round_trip(tmp_path):
    c = load_controller("fopid", ts=2e-3)
    path = tmp_path / "c.toml"
    save_controller_file(path, c)
    back = load_controller_file(path)
    assert back.params == c.params
    assert load_controller(str(path)).ts == 2e-3
    w = np.logspace(-1, 2, 10)
    assert np.allclose(back.discrete_freqresp(w), c.discrete_freqresp(w), rtol=1e-12)


#: Complete files (every key their type requires), to change one thing in.
FOPID_FILE = 'type = "fopid"\nkp = 1.0\nki = 0.0\nkd = 0.0\nlam = 1.0\nmu = 1.0\n'
PID_FILE = 'type = "pid"\nkp = 1.0\nki = 0.0\nkd = 0.0\n'


@pytest.mark.parametrize(
    "text, fragment",
    [
        (FOPID_FILE.replace("lam = 1.0", "lam = 2.5"), "lam"),
        (FOPID_FILE.replace("mu = 1.0", "mu = 0.0"), "mu"),
        (FOPID_FILE + "ts = 0.0\n", "sample time"),
        (FOPID_FILE + "[implementation]\nw_high = 5000.0\n", "Nyquist"),
        (FOPID_FILE + '[implementation]\nmethod = "magic"\n', "magic"),
        ('type = "fopid"\nkp = [1.0\n', "malformed"),
        ('type = "lqr"\n', "type"),
        (FOPID_FILE.replace("kp = 1.0", 'kp = "one"'), "kp"),
        (FOPID_FILE + "kpp = 1.0\n", "kpp"),
        (FOPID_FILE + "[implementation]\norder = 0\n", "order"),
        (FOPID_FILE + "[implementation]\nmemory = -1\n", "memory"),
        (FOPID_FILE + "[implementation]\nderivative_filter = -5.0\n", "derivative_filter"),
        (FOPID_FILE + "[implementation]\nw_low = 10.0\nw_high = 1.0\n", "w_low"),
        (FOPID_FILE + "[implementation]\nspeed = 1\n", "speed"),
        (FOPID_FILE + "u_min = 2.0\nu_max = 1.0\n", "u_min"),
        (FOPID_FILE + 'derivative_on = "reference"\n', "derivative_on"),
        (PID_FILE + "lam = 0.5\n", "lam"),
        ('type = "terms"\n', "terms"),
        ('type = "terms"\nterms = [[1.0, 2.5]]\n', "outside"),
        (FOPID_FILE.replace("kp = 1.0", "kp = true"), "kp"),
        ("", "type"),
    ],
)
def test_bad_files_are_one_line_bad_input(tmp_path, text, fragment):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(BadInput) as info:
        load_controller(str(path))
    assert fragment in str(info.value)
    assert "\n" not in str(info.value)


def _without_key(text: str, key: str) -> str:
    lines = text.splitlines(keepends=True)
    kept = [ln for ln in lines if not ln.replace(" ", "").startswith(f"{key}=")]
    assert len(kept) == len(lines) - 1, f"{key} not in the file"
    return "".join(kept)


@pytest.mark.parametrize(
    "shipped, key",
    [("pid", k) for k in ("kp", "ki", "kd")] + [("fopid", k) for k in ("kp", "ki", "kd", "lam", "mu")],
)
def test_a_shipped_file_missing_a_gain_or_order_is_bad_input_naming_it(tmp_path, shipped, key):
    """QA: fopid.toml without its kp line ran with kp = 0 (C = 0.799 s^1.134 + 29.365 s^-0.011)."""
    from pservo.controllers import SHIPPED_CONTROLLERS
    from pservo.paths import calibration

    path = tmp_path / f"no{key}.toml"
    path.write_text(_without_key(calibration(SHIPPED_CONTROLLERS[shipped]).read_text(), key))
    with pytest.raises(BadInput, match=f"missing key '{key}'") as info:
        load_controller(str(path))
    assert "\n" not in str(info.value) and str(path) in str(info.value)


def test_every_missing_key_is_named_and_terms_needs_its_terms(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('type = "fopid"\nki = 1.0\nlam = 0.5\n')
    with pytest.raises(BadInput, match="missing keys 'kp', 'kd', 'mu'"):
        load_controller(str(path))
    path.write_text('type = "terms"\n')
    with pytest.raises(BadInput, match="missing key 'terms'"):
        load_controller(str(path))


def test_required_keys_given_as_zero_load_and_the_rest_keep_their_defaults(tmp_path):
    from pservo.controllers.params import DEFAULT_TS, DEFAULT_U_MAX, DEFAULT_U_MIN, PID_IMPLEMENTATION

    path = tmp_path / "c.toml"
    path.write_text(FOPID_FILE)
    p = load_controller(str(path)).params
    assert (p.kp, p.ki, p.kd, p.lam, p.mu) == (1.0, 0.0, 0.0, 1.0, 1.0)
    assert (p.ts, p.u_min, p.u_max, p.derivative_on, p.description) == (DEFAULT_TS, DEFAULT_U_MIN, DEFAULT_U_MAX,
                                                                       "error", "")
    assert p.implementation == Implementation()
    path.write_text(PID_FILE.replace("kp = 1.0", "kp = 0"))
    p = load_controller(str(path)).params
    assert (p.type, p.kp, p.ki, p.kd) == ("pid", 0.0, 0.0, 0.0)
    assert p.implementation == PID_IMPLEMENTATION
    path.write_text('type = "terms"\nterms = [[4.0, 0.0]]\n')
    assert load_controller(str(path)).params.terms == ((4.0, 0.0),)


@pytest.mark.parametrize("shipped", ["pid", "fopid", "pid-study", "fopid-study"])
def test_shipped_controller_files_still_load(shipped):
    assert load_controller(shipped).params.kp > 0


@pytest.mark.parametrize(
    "params",
    [
        ControllerParams(type="pid", kp=6.786),  # ki = kd = 0 as the tuner may leave them
        ControllerParams(type="fopid", kd=0.799, mu=1.134),
        ControllerParams(type="terms", terms=((3.0, 0.0), (2.0, -0.5))),
        ControllerParams(type="fopid", kp=2.0, implementation=Implementation(loop_plant="1/s", loop_t_end=0.5)),
    ],
)
def test_files_pservo_writes_load_back(tmp_path, params):
    path = tmp_path / "c.toml"
    save_controller_file(path, params)
    assert load_controller_file(path).params == params


def test_expressions_are_not_files_and_need_no_keys():
    p = load_controller("4").params
    assert (p.type, p.kp, p.ki, p.kd) == ("fopid", 4.0, 0.0, 0.0)
    p = load_controller("7.609+29.365*s^-0.011+0.799*s^1.134").params
    assert (p.kp, p.ki, p.lam, p.kd, p.mu) == pytest.approx((7.609, 29.365, 0.011, 0.799, 1.134))


@pytest.mark.parametrize("spec", ["1/(s+1)", "s^2", "3*s^-2.5", "", "x+1", "nofile.toml"])
def test_bad_specs(spec):
    with pytest.raises(BadInput):
        load_controller(spec)


def test_bad_ts_override():
    with pytest.raises(BadInput):
        load_controller("fopid", ts=-1e-3)
    with pytest.raises(BadInput):
        load_controller("fopid", ts=0.05)  # band top 300 rad/s above Nyquist 62.8 rad/s


def test_ideal_tf_is_an_fotf_of_the_terms():
    c = load_controller("4")
    assert isinstance(c.ideal_tf(), FOTF)
    assert c.ideal_tf().freqresp(np.array([1.0]))[0] == 4.0


def _sampled_unit_step(ctrl, plant_step):
    """y(kT) = sum_{j<k} (u_j - u_{j-1}) S((k-j)T): the plant driven by held commands."""
    n = len(plant_step)
    du, y, u_prev = np.zeros(n), np.zeros(n), 0.0
    ctrl.reset()
    for k in range(n):
        y[k] = float(np.dot(du[:k], plant_step[k:0:-1])) if k else 0.0
        u = ctrl.update(1.0, y[k])
        du[k], u_prev = u - u_prev, u
    return y


def test_sampled_loop_follows_the_ideal_loop():
    """FO plant H_FO, unit step, [0, 1.4] s: the sampled FOPID loop against the
    ideal continuous loop (both from the exact-grade time responses of
    pservo.fractional.timeresp), the plain fit without the loop trim
    (test_redesign.py has the trimmed one). Measured gap 0.0203 at 1 ms,
    0.0101 at 0.5 ms: first order in ts, the hold's half-sample lag, not the
    controller's discretisation (widening its band makes it larger)."""
    from pservo.fractional import timeresp
    from pservo.fractional import parse

    plant = parse("2.317/(s*(0.00208*s^1.717+0.02287*s^0.978+1))")
    gaps = {}
    for ts in (1e-3, 5e-4):
        t = np.arange(int(round(1.4 / ts)) + 1) * ts
        c = load_controller("fopid", ts=ts)
        plain = c.params.implementation.operators_only()
        c = SumOfPowersController(c.params.replace(implementation=plain, **WIDE))
        step = np.asarray(timeresp.step_response(plant, t), dtype=float)
        ideal = np.asarray(timeresp.step_response((c.ideal_tf() * plant).feedback(), t), dtype=float)
        gaps[ts] = np.max(np.abs(_sampled_unit_step(c, step) - ideal))
    assert gaps[1e-3] <= 0.0205
    assert gaps[5e-4] <= 0.55 * gaps[1e-3]


def test_non_finite_input_stops_instead_of_commanding_nan():
    from pservo.errors import RunFailed

    c = load_controller("fopid")
    c.reset()
    u0 = c.update(0.1, 0.0)
    for bad in (float("nan"), float("inf")):
        with pytest.raises(RunFailed):
            c.update(0.1, bad)
    again = load_controller("fopid")
    again.reset()
    again.update(0.1, 0.0)
    assert c.update(0.1, 0.0) == again.update(0.1, 0.0)  # states untouched by the refused samples
    assert math.isfinite(u0)


def test_describe_is_json():
    import json

    for spec in ("pid", "fopid", "4", "1+0.5*s^-0.5+0.2*s^-1.2"):
        data = json.loads(json.dumps(load_controller(spec).describe()))
        assert data["ts"] == 1e-3
        assert "implementation" in data and "expression" in data


def test_oustaloup_method_is_the_prewarped_tustin_map_of_the_continuous_design():
    from pservo.fractional.approx import oustaloup

    ts, impl = 1e-3, Implementation(method="oustaloup", order=9, w_low=0.1, w_high=300.0)
    c = SumOfPowersController(ControllerParams(type="fopid", kd=1.0, mu=0.5, implementation=impl))
    cont = oustaloup(0.5, 0.1, 300.0, 9)
    w = np.logspace(-1, 3, 50)
    k = 300.0 / math.tan(300.0 * ts / 2)
    expected = sig.freqs_zpk(cont.zeros, cont.poles, cont.gain, worN=k * np.tan(w * ts / 2))[1]
    assert np.max(np.abs(c.discrete_freqresp(w) / expected - 1)) < 1e-9


def test_derivative_filter_multiplies_by_a_tustin_first_order_roll_off():
    ts, wf = 1e-3, 1000.0
    base = ControllerParams(type="fopid", kd=0.799, mu=1.134)
    plain = SumOfPowersController(base)
    filt = SumOfPowersController(base.replace(implementation=Implementation(derivative_filter=wf)))
    fs = wf / (2 * math.tan(wf * ts / 2))  # prewarped at the corner
    bz, az = sig.bilinear([wf], [1.0, wf], fs)
    w = np.logspace(-1, 3, 40)
    roll = sig.freqz(bz, az, worN=w * ts)[1]
    assert np.max(np.abs(filt.discrete_freqresp(w) / (plain.discrete_freqresp(w) * roll) - 1)) < 1e-9


def test_pid_with_a_fitted_derivative_is_accurate_in_band():
    params = ControllerParams(type="pid", kp=6.786, ki=0.07022, kd=0.0216, implementation=Implementation(method="fit"))
    c = SumOfPowersController(params)
    w = np.logspace(-1, math.log10(300.0), 300)
    ideal = 6.786 + 0.07022 / (1j * w) + 0.0216 * 1j * w
    ratio = c.discrete_freqresp(w) / ideal
    assert np.max(np.abs(20 * np.log10(np.abs(ratio)))) < 0.05
    assert np.max(np.abs(np.degrees(np.angle(ratio)))) < 0.3
    with pytest.raises(BadInput):
        SumOfPowersController(params.replace(implementation=Implementation(method="oustaloup")))


def test_a_terms_file_with_pid_gains_too_is_bad_input(tmp_path):
    path = tmp_path / "t.toml"
    path.write_text('type = "terms"\nterms = [[1.0, 0.0], [0.5, -0.5]]\nkp = 3.0\n')
    with pytest.raises(BadInput, match="not kp"):
        load_controller_file(path)
    path.write_text('type = "terms"\nterms = [[1.0, 0.0], [0.5, -0.5]]\n')
    assert load_controller_file(path).ideal_tf().freqresp(np.array([1.0]))[0] == pytest.approx(1.0 + 0.5 * 1j ** -0.5)


def test_pid_derivative_has_the_ideal_gain_at_low_frequency():
    # Tustin of w_f s/(s + w_f) prewarped at w_f made the derivative K ts/2 =
    # 1000/tan(0.5) * 0.0005 = 0.915 low at every frequency in the band
    c = SumOfPowersController(ControllerParams(type="pid", kp=0.0, ki=0.0, kd=1.0))
    w = np.array([0.1, 1.0])
    h = c.discrete_freqresp(w)
    assert np.all(np.abs(np.abs(h) / w - 1) < 1e-4)
    assert np.all(np.abs(np.angle(h / (1j * w))) < 1.1 * w / 1000.0)  # the filter's lag w / w_f


def test_pid_derivative_is_scipy_bilinear_of_the_filtered_derivative_without_prewarp():
    ts, wf, kd = 1e-3, 1000.0, 0.0216
    c = SumOfPowersController(ControllerParams(type="pid", kp=0.0, ki=0.0, kd=kd, **WIDE))
    bz, az = sig.bilinear([kd * wf, 0.0], [1.0, wf], 1.0 / ts)
    w = np.logspace(-1, math.log10(0.99 * math.pi / ts), 60)
    expected = sig.freqz(bz, az, worN=w * ts)[1]
    assert np.max(np.abs(c.discrete_freqresp(w) / expected - 1)) < 1e-9
    # and the time domain: the same filter's response to a random sequence
    x = np.random.default_rng(3).normal(size=500)
    assert np.allclose(run(c, x), sig.lfilter(bz, az, x), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("method", ["oustaloup", "refined-oustaloup"])
def test_oustaloup_orders_above_one_have_the_ideal_gain_at_the_band_centre(method):
    # the integer part's differentiator was prewarped at pi/(2 ts): pi/4 (-2.1 dB)
    # low across the band. Left: the fractional part's prewarp at w_high, a
    # frequency scale K ts/2 = 0.9925 that costs (K ts/2)^0.134 = 0.999 (0.009 dB)
    impl = Implementation(method=method, order=9, w_low=0.1, w_high=300.0)
    c = SumOfPowersController(ControllerParams(type="fopid", kp=0.0, ki=0.0, lam=0.5, kd=1.0, mu=1.134, implementation=impl))
    wc = math.sqrt(0.1 * 300.0)
    ratio = c.discrete_freqresp(np.array([wc]))[0] / (1j * wc) ** 1.134
    k = 300.0 / math.tan(300.0 * 1e-3 / 2)
    assert abs(ratio) == pytest.approx((k * 1e-3 / 2) ** 0.134, rel=1e-4)
    assert abs(abs(ratio) - 1) < 2e-3

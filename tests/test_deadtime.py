"""Dead time exp(-T s): parsing, exact frequency response and exact time
responses, against analytic references (never a Pade approximation)."""

import math

import numpy as np
import pytest
from scipy.special import erfcx

from pservo.errors import BadInput
from pservo.fractional import FOTF, ExpressionError, parse
from pservo.fractional.timeresp import impulse_response, step_response, zoh_pulse_response


@pytest.mark.parametrize(
    "text, delay",
    [
        ("exp(-0.5*s)/(s+1)", 0.5),
        ("2*exp(-s/20)/(s^0.5+1)", 0.05),
        ("exp(-0.1*s)^2/(s+1)", 0.2),
        ("exp(-0.5*s)*exp(-0.25*s)*s^-1", 0.75),
        ("(s+1)*exp(-0.1*s)/(s^1.5+2)", 0.1),
        ("exp(0*s)/(s+1)", 0.0),
    ],
)
def test_parse_and_round_trip(text, delay):
    h = parse(text)
    assert h.delay == pytest.approx(delay, rel=1e-15)
    assert parse(str(h)) == h


@pytest.mark.parametrize("bad", ["exp(2)", "exp(s^2)", "exp(-s)^0.5", "exp(-s)+1", "exp s", "exp(-s*exp(-s))", "exp(1/s)"])
def test_bad_dead_times_are_bad_input(bad):
    with pytest.raises(ExpressionError):
        parse(bad)


def test_frequency_response_adds_minus_w_t_exactly():
    t_d = 0.37
    h = parse(f"exp(-{t_d}*s)/(s^0.5+1)")
    w = np.logspace(-2, 4, 300)
    # by hand: (jw)^0.5 = sqrt(w) e^(j pi/4)
    rational = 1.0 / (np.sqrt(w) * np.exp(1j * math.pi / 4) + 1.0)
    expected = rational * np.exp(-1j * w * t_d)
    assert np.max(np.abs(h.freqresp(w) - expected)) < 1e-14
    mag, phase = h.bode(w)
    assert np.max(np.abs(mag - 20 * np.log10(np.abs(rational)))) < 1e-12
    # unwrapped phase: the rational part's angle minus w T (deg), however coarse the grid
    assert np.max(np.abs(phase - np.degrees(np.angle(rational) - w * t_d))) < 1e-9
    assert phase[-1] < -2e5  # 1e4 rad/s * 0.37 s = 3700 rad: hundreds of turns, not wrapped


def test_algebra_of_delays():
    a, b = parse("exp(-0.1*s)/(s+1)"), parse("2*exp(-0.2*s)/(s+3)")
    w = np.array([0.3, 3.0, 30.0])
    assert np.allclose((a * b).freqresp(w), a.freqresp(w) * b.freqresp(w), rtol=1e-14)
    assert (a * b).delay == pytest.approx(0.3)
    assert (a / b).delay == pytest.approx(-0.1)
    assert (a + a).delay == 0.1
    with pytest.raises(ValueError):
        a + b
    with pytest.raises(ValueError):
        a.feedback()  # D + N exp(-T s): not an FOTF
    with pytest.raises(ValueError):
        a.to_control()


def test_step_response_is_the_exact_shift_first_order():
    t_d = 0.3
    h = parse(f"2*exp(-{t_d}*s)/(0.5*s+1)")
    t = np.linspace(0, 5, 5001)
    expected = np.where(t >= t_d, 2 * (1 - np.exp(-(t - t_d) / 0.5)), 0.0)
    assert np.max(np.abs(step_response(h, t) - expected)) < 1e-13


def test_step_response_is_the_exact_shift_half_order():
    # 1/(s^0.5+1): step response 1 - E_0.5(-t^0.5) = 1 - erfcx(t^0.5)
    t_d = 0.25
    h = parse(f"exp(-{t_d}*s)/(s^0.5+1)")
    t = np.linspace(0, 5, 2001)
    tau = np.clip(t - t_d, 0, None)
    expected = np.where(t >= t_d, 1 - erfcx(np.sqrt(tau)), 0.0)
    assert np.max(np.abs(step_response(h, t) - expected)) < 1e-13


def test_impulse_of_delay_shifted_and_negative_delay_refused():
    h = parse("exp(-1*s)/(s+2)")
    t = np.array([0.5, 1.0, 1.5, 3.0])
    assert np.allclose(impulse_response(h, t), [0.0, 1.0, math.exp(-1.0), math.exp(-4.0)], rtol=1e-13, atol=1e-15)
    with pytest.raises(BadInput):
        step_response(FOTF(((1.0, 0.0),), ((1.0, 1.0), (1.0, 0.0)), delay=-0.1), t)


def test_zoh_pulse_response_with_a_delay_of_a_fraction_of_a_sample():
    # 1/(s+1) with T = 2.5 dt: g[m] = S(m dt) - S((m-1) dt), S shifted by T
    dt, t_d = 0.1, 0.25
    g = zoh_pulse_response(parse(f"exp(-{t_d}*s)/(s+1)"), 20, dt)
    tt = dt * np.arange(20)
    s_exact = np.where(tt >= t_d, 1 - np.exp(-(tt - t_d)), 0.0)
    assert np.max(np.abs(g - np.diff(s_exact, prepend=0.0))) < 1e-14


def _device_run(tf, commands, ts=1e-3):
    from pservo.devices.model import ModelDevice

    dev = ModelDevice(tf, seed=1, initial_position_m=0.0)
    out = []
    for u in commands:
        dev.command(dev.valve.centre_v + u)
        dev.advance(ts)
        out.append(dev.position_m)
    return np.array(out)


@pytest.mark.parametrize("t_d", [0.0025, 0.003, 0.0001])
def test_model_device_rational_with_dead_time_is_the_shifted_zoh(t_d):
    # held unit command from t = 0 on 1/(s+1) delayed by T: y(t) = 1 - e^-(t - T) for t >= T
    y = _device_run(parse(f"exp(-{t_d}*s)/(s+1)"), np.ones(50))
    t = 1e-3 * np.arange(1, 51)
    exact = np.where(t >= t_d, 1 - np.exp(-(t - t_d)), 0.0)
    assert np.max(np.abs(y - exact)) < 1e-14
    # random held commands: superposition of shifted exact pulses
    rng = np.random.default_rng(4)
    u = rng.uniform(-1, 1, 200)
    y = _device_run(parse(f"exp(-{t_d}*s)/(s+1)"), u)
    grid = 1e-3 * np.arange(0, 202)
    s_exact = np.where(grid >= t_d, 1 - np.exp(-(grid - t_d)), 0.0)
    g = np.diff(s_exact)  # g[m-1] = S(m ts) - S((m-1) ts)
    ref = np.array([sum(u[k] * g[n - k] for k in range(n + 1)) for n in range(200)])
    assert np.max(np.abs(y - ref)) < 1e-13


def test_model_device_fractional_with_dead_time_is_the_shifted_step():
    t_d = 0.0105
    y = _device_run(parse(f"exp(-{t_d}*s)/(s^0.5+1)"), np.ones(300))
    t = 1e-3 * np.arange(1, 301)
    exact = np.where(t >= t_d, 1 - erfcx(np.sqrt(np.clip(t - t_d, 0, None))), 0.0)
    assert np.max(np.abs(y - exact)) < 1e-13


def test_sampled_loop_with_plant_dead_time_matches_the_recurrence():
    # integrator plant exp(-2 dt s)/s, P controller: y_{n+1} = y_n + dt u_{n-2} exactly
    from pservo.fractional.solver import simulate_loop

    dt, k, n = 1e-2, 3.0, 300
    y, u = simulate_loop(parse(f"exp(-{2 * dt}*s)/s"), parse(f"{k}"), np.ones(n), dt)
    ref_y, ref_u = np.zeros(n), np.zeros(n)
    for i in range(n):
        ref_u[i] = k * (1.0 - ref_y[i])
        if i + 1 < n:
            ref_y[i + 1] = ref_y[i] + dt * (ref_u[i - 2] if i >= 2 else 0.0)
    assert np.max(np.abs(y - ref_y)) < 1e-12
    assert np.max(np.abs(u - ref_u)) < 1e-11


def test_fostepper_integer_sample_delay_and_refusal():
    from pservo.fractional.solver import FOStepper

    h = 1e-3
    plain = FOStepper(parse("1/(s^0.5+1)"), h).run(np.sin(np.arange(100) * 0.05))
    late = FOStepper(parse(f"exp(-{3 * h}*s)/(s^0.5+1)"), h).run(np.sin(np.arange(100) * 0.05))
    np.testing.assert_allclose(late[3:], plain[:-3], rtol=0, atol=1e-15)
    assert np.all(late[:3] == 0.0)
    with pytest.raises(BadInput):
        FOStepper(parse(f"exp(-{2.5 * h}*s)/(s+1)"), h)

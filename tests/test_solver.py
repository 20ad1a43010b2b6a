"""Time-stepping solvers against closed forms, hand recurrences, python-control
and the exact (Laplace-inversion) responses."""

import math

import control
import numpy as np
import pytest
from scipy.special import binom

from pservo.errors import BadInput
from pservo.fractional import parse
from pservo.fractional.solver import FOStepper, ZOHStepper, binomial_series, cq_weights, simulate_loop
from pservo.fractional.timeresp import ramp_response, step_response, zoh_response


def test_gl_weights_are_signed_binomials():
    for alpha in (0.5, 1.134, -0.011, 2.0):
        j = np.arange(30)
        np.testing.assert_allclose(binomial_series(alpha, 30), (-1.0) ** j * binom(alpha, j), rtol=1e-12, atol=1e-15)


def test_bdf2_weights():
    np.testing.assert_allclose(cq_weights(1.0, 5, "bdf2"), [1.5, -2.0, 0.5, 0.0, 0.0], atol=1e-15)
    # 1/delta(z) = 2/((1-z)(3-z)) = 1/(1-z) - 1/(3-z): coefficients 1 - 3^-(j+1)
    j = np.arange(40)
    np.testing.assert_allclose(cq_weights(-1.0, 40, "bdf2"), 1 - 3.0 ** -(j + 1), rtol=1e-13)
    # delta^0.5 squared is delta
    half = cq_weights(0.5, 20, "bdf2")
    np.testing.assert_allclose(np.convolve(half, half)[:20], cq_weights(1.0, 20, "bdf2"), atol=1e-14)


def test_gl_on_first_order_lag_is_backward_euler():
    h, n = 0.01, 300
    u = np.sin(np.arange(n) * h * 7)
    y = FOStepper(parse("1/(s+1)"), h, "gl").run(u)
    ref, prev = np.zeros(n), 0.0
    for k in range(n):  # (y_k - y_{k-1})/h + y_k = u_k
        prev = ref[k] = (prev + h * u[k]) / (1 + h)
    np.testing.assert_allclose(y, ref, atol=1e-14)


def test_gl_pid_is_rectangle_integral_and_backward_difference():
    kp, ki, kd, h = 6.786, 0.07022, 0.0216, 1e-3
    rng = np.random.default_rng(3)
    e = rng.normal(size=200)
    u = FOStepper(parse(f"{kp} + {ki}/s + {kd}*s"), h, "gl").run(e)
    ref = kp * e + ki * h * np.cumsum(e) + kd * np.diff(e, prepend=0.0) / h
    np.testing.assert_allclose(u, ref, rtol=1e-10, atol=1e-10)


def test_half_order_integral_and_derivative_of_a_ramp():
    h = 1e-3
    t = np.arange(2001) * h
    # D^-0.5 t = t^1.5 / Gamma(2.5); D^0.5 t = t^0.5 / Gamma(1.5)
    # measured: GL 4.0e-4 / 4.5e-4, BDF2 2.0e-6 / 2.2e-6 (derivative for t >= 0.1;
    # its first samples, where t^0.5 is steepest, are off by 4e-3 and 3e-3)
    for method, tol in (("gl", 5e-4), ("bdf2", 2.5e-6)):
        y = FOStepper(parse("s^-0.5"), h, method).run(t)
        assert np.max(np.abs(y - t**1.5 / math.gamma(2.5))) < tol
        d = FOStepper(parse("s^0.5"), h, method).run(t)
        assert np.max(np.abs(d - t**0.5 / math.gamma(1.5))[t >= 0.1]) < tol
        assert np.max(np.abs(d - t**0.5 / math.gamma(1.5))) < 5e-3


@pytest.mark.parametrize("a", [0.5, 1.5])
def test_convergence_orders_on_ramp(a):
    tf = parse(f"1/(s^{a}+1)")
    errors = {}
    for method in ("gl", "bdf2"):
        errors[method] = []
        for h in (2e-3, 1e-3):
            t = np.arange(int(round(5 / h)) + 1) * h
            y = FOStepper(tf, h, method).run(t)
            errors[method].append(np.max(np.abs(y - ramp_response(tf, t))))
    gl_ratio = errors["gl"][0] / errors["gl"][1]
    bdf_ratio = errors["bdf2"][0] / errors["bdf2"][1]
    assert gl_ratio == pytest.approx(2.0, rel=0.05)  # first order
    assert bdf_ratio == pytest.approx(2 ** min(2.0, 1 + a), rel=0.15)
    assert errors["bdf2"][1] < (2e-6 if a == 0.5 else 3e-7)  # the docstring's table


def test_step_error_is_first_order_and_as_documented():
    tf = parse("1/(s^0.5+1)")
    h = 1e-3
    t = np.arange(5001) * h
    exact = step_response(tf, t)
    for method, late in (("gl", 7e-4), ("bdf2", 6e-4)):
        err = np.abs(FOStepper(tf, h, method).run(np.ones_like(t)) - exact)
        assert np.max(err[t >= 0.1]) < late
        assert np.max(err) < 3.5e-2


def test_memory_grows_past_capacity():
    tf = parse("1/(s^0.7+2)")
    u = np.cos(np.arange(100) * 0.1)
    small = FOStepper(tf, 1e-2, capacity=16).run(u)
    large = FOStepper(tf, 1e-2, capacity=200).run(u)
    np.testing.assert_allclose(small, large, rtol=0, atol=1e-14)  # the same sums, blocked differently
    zs, zl = ZOHStepper(tf, 1e-2, capacity=16), ZOHStepper(tf, 1e-2, capacity=200)
    np.testing.assert_allclose([zs.step(x) for x in u], [zl.step(x) for x in u], atol=1e-13)


def test_zoh_stepper_is_the_exact_zoh_response():
    tf = parse("2.317/(s*(0.00208*s^1.717+0.02287*s^0.978+1))")
    rng = np.random.default_rng(11)
    u = rng.uniform(-1, 1, 400)
    stepper = ZOHStepper(tf, 1e-3)
    y = [0.0] + [stepper.step(x) for x in u[:-1]]
    np.testing.assert_allclose(y, zoh_response(tf, u, 1e-3), atol=1e-12)
    assert stepper.output() == y[-1]


def test_loop_with_p_controller_against_control_discrete_loop():
    plant = parse("2.325/(s*(0.000725*s^2+0.02704*s+1))")
    k, dt, n = 4.0, 1e-3, 800
    r = np.ones(n)
    y, u = simulate_loop(plant, parse(f"{k}"), r, dt)
    loop = control.feedback(k * control.c2d(plant.to_control(), dt, "zoh"))
    _, ref = control.forced_response(loop, np.arange(n) * dt, r)
    np.testing.assert_allclose(y, ref, atol=1e-11)
    np.testing.assert_allclose(u, k * (r - y), atol=1e-12)


def test_saturated_integrator_loop_matches_recurrence():
    # 1/s with u held: y_{n+1} = y_n + dt * clip(K (r - y_n))
    dt, n, k = 1e-3, 1500, 100.0
    y, u = simulate_loop(parse("1/s"), parse(f"{k}"), np.ones(n), dt, u_min=-1.0, u_max=1.0)
    ref = np.zeros(n)
    for i in range(n - 1):
        ref[i + 1] = ref[i] + dt * min(max(k * (1 - ref[i]), -1.0), 1.0)
    np.testing.assert_allclose(y, ref, atol=1e-12)
    assert np.max(np.abs(u)) == 1.0 and y[500] == pytest.approx(0.5, abs=1e-9)


def test_fo_loop_converges_to_continuous_loop_at_first_order():
    h_fo = parse("2.317/(s*(0.00208*s^1.717+0.02287*s^0.978+1))")
    c_fo = parse("7.609+29.365*s^-0.011+0.799*s^1.134")
    closed = (h_fo * c_fo).feedback()
    errors = []
    for dt in (2e-3, 1e-3):
        n = int(round(1.4 / dt)) + 1
        y, _ = simulate_loop(h_fo, c_fo, np.ones(n), dt)
        errors.append(np.max(np.abs(y - step_response(closed, np.arange(n) * dt))))
    assert errors[1] < 2.5e-2
    assert errors[0] / errors[1] == pytest.approx(2.0, rel=0.25)


@pytest.mark.parametrize(
    "call",
    [
        lambda: FOStepper(parse("1/(s+1)"), 0.0),
        lambda: FOStepper(parse("1/(s+1)"), "fast"),
        lambda: FOStepper(parse("1/(s+1)"), 1e-3, method="rk4"),
        lambda: FOStepper("1/(s+1)", 1e-3),
        lambda: ZOHStepper(parse("s^0.5"), 1e-3),
        lambda: simulate_loop(parse("(s+1)/(s+2)"), parse("1"), np.ones(5), 1e-3),
        lambda: simulate_loop(parse("1/s"), parse("1"), np.ones(5), 1e-3, u_min=1.0, u_max=-1.0),
        lambda: simulate_loop(parse("1/s"), parse("1"), [1.0, math.nan], 1e-3),
        lambda: cq_weights(0.5, 4, "tustin"),
    ],
)
def test_bad_input(call):
    with pytest.raises(BadInput):
        call()

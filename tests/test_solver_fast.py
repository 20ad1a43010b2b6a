"""The solver's fast memory sums and exact start (issue 11): against direct
O(n^2) sums and exact responses."""

import math

import numpy as np
import pytest

from pservo.errors import BadInput
from pservo.fractional import parse
from pservo.fractional.solver import FOStepper, OnlineConvolution, _operator, simulate_loop
from pservo.fractional.stability import poles
from pservo.fractional.timeresp import ramp_response, step_response, zoh_pulse_response


@pytest.mark.parametrize("capacity", [16, 777, 5000])
def test_online_convolution_equals_the_direct_sum(capacity):
    rng = np.random.default_rng(7)
    a, x = rng.normal(size=6001), rng.normal(size=5000)
    conv = OnlineConvolution(lambda i, j: a[i:j], capacity)
    got = []
    for v in x:
        got.append(conv.history())
        conv.push(v)
    direct = np.array([np.dot(a[n:0:-1], x[:n]) if n else 0.0 for n in range(len(x))])
    assert np.max(np.abs(np.array(got) - direct)) < 1e-12


def test_fast_loop_equals_the_direct_quadrature_with_saturation():
    h = parse("2.317/(s*(0.00208*s^1.717+0.02287*s^0.978+1))")
    c = parse("7.609+29.365*s^-0.011+0.799*s^1.134")
    n, dt = 1500, 1e-3
    y_fast, u_fast = simulate_loop(h, c, np.ones(n), dt, -5.0, 5.0)
    a, b, g = _operator(c.den, n, dt, "bdf2"), _operator(c.num, n, dt, "bdf2"), zoh_pulse_response(h, n + 1, dt)
    y, u, e, v = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
    for m in range(n):  # the O(n^2) sums written out
        y[m] = float(np.sum(g[m:0:-1] * u[:m])) if m else 0.0
        e[m] = 1.0 - y[m]
        v[m] = (float(np.sum(b[m::-1] * e[: m + 1])) - float(np.sum(a[m:0:-1] * v[:m]))) / a[0]
        u[m] = min(max(v[m], -5.0), 5.0)
    assert np.any(u == 5.0)  # the valve saturates
    assert np.max(np.abs(y_fast - y)) < 1e-12
    assert np.max(np.abs(u_fast - u)) < 1e-9 * np.max(np.abs(v))


def test_exact_start():
    tf = parse("1/(s^0.5+1)")
    h = 1e-3
    t = np.arange(3001) * h
    y = FOStepper(tf, h).run(np.ones_like(t))
    assert y[0] == 0.0  # was 1/(1 + h^-0.5) = 0.0307
    assert np.max(np.abs(y - step_response(tf, t))) < 1e-13
    plain = FOStepper(tf, h, "gl", start="none").run(np.ones(3))  # GL: omega_0 = 1
    assert plain[0] == pytest.approx(1 / (1 + h**-0.5), rel=1e-12)
    # a ramp (continuous start): BDF2 keeps its documented error
    assert np.max(np.abs(FOStepper(tf, h).run(t) - ramp_response(tf, t))) < 2e-6
    # biproper: y_0 = H(inf) u_0
    assert FOStepper(parse("(2*s^0.5+1)/(s^0.5+1)"), h).step(1.0) == pytest.approx(2.0, rel=1e-13)
    with pytest.raises(BadInput):
        FOStepper(parse("s^0.5"), h, start="exact")


def test_long_run_matches_exact_zoh():
    # 50 000 steps of a sine into 1/(s^1.5+1), against the exact held-input response
    from pservo.fractional.solver import ZOHStepper
    from pservo.fractional.timeresp import zoh_response

    tf = parse("1/(s^1.5+1)")
    u = np.sin(np.arange(50_000) * 1e-3 * 2.0)
    z = ZOHStepper(tf, 1e-3, capacity=64)  # grows 10 times
    out = np.array([z.step(x) for x in u])
    ref = zoh_response(tf, u, 1e-3)
    assert np.max(np.abs(out[:-1] - ref[1:])) < 1e-12


def test_multiple_fractional_poles_are_located():
    # (s^1.8 + 1)^2: double poles at exp(+-j pi/1.8)
    p = np.sort_complex(poles(parse("1/(s^1.8+1)^2")))
    expected = np.sort_complex(np.array([np.exp(1j * math.pi / 1.8)] * 2 + [np.exp(-1j * math.pi / 1.8)] * 2))
    assert len(p) == 4 and np.max(np.abs(p - expected)) < 1e-10
    assert len(poles(parse("1/(s^1.9+1)^3"))) == 6


@pytest.mark.parametrize("text", ["(1e200*s)^2", "1/(s^0.5+1e300)", "s^1e308"])
def test_overflow_is_bad_input(text):
    from pservo.fractional.timeresp import step_response as sr

    with pytest.raises(BadInput):
        sr(parse(text), np.linspace(0, 1, 5))

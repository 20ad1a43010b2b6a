"""model:SPEC against python-control's exact zero-order-hold discretisation
(control.sample_system(..., "zoh")) and, for fractional orders, against a
numerical inverse Laplace transform (mpmath, Talbot's method)."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest

from pservo.devices.model import ModelDevice
from pservo.errors import BadInput
from pservo.fractional import parse

TS = 1e-3
H_TEXT = "2.325/(s*(0.000725*s^2+0.02704*s+1))"  # the paper's H(s), valve V -> position m


def _device_run(dev: ModelDevice, commands_rel_v) -> np.ndarray:
    """Positions y_1..y_N after holding each command (V relative to centre) for TS."""
    out = []
    for u in commands_rel_v:
        dev.command(dev.valve.centre_v + u)
        dev.advance(TS)
        out.append(dev.position_m)
    return np.array(out)


def _zoh_reference(text: str, commands_rel_v) -> np.ndarray:
    """y at t = TS, 2 TS, ... from python-control (discrete ZOH model)."""
    sysd = control.sample_system(parse(text).to_control(), TS, method="zoh")
    u = np.append(np.asarray(commands_rel_v, dtype=float), 0.0)
    y = control.forced_response(sysd, np.arange(u.size) * TS, u).outputs
    return y[1:]


def test_random_commands_on_h_match_the_zoh_discretisation_past_several_chunks():
    rng = np.random.default_rng(0)
    u = np.repeat(rng.uniform(-0.5, 0.5, 150), 20)  # 3000 samples: the step response grows twice
    dev = ModelDevice(parse(H_TEXT), seed=1, initial_position_m=0.3)
    got = _device_run(dev, u) - 0.3
    want = _zoh_reference(H_TEXT, u)
    assert np.max(np.abs(got - want)) < 1e-9 * max(1.0, np.max(np.abs(want)))
    assert dev.t == pytest.approx(3.0)


def test_proportional_loop_matches_the_discrete_closed_loop():
    # u_n = kp (r - y_n): the sampled loop feedback(kp Hd, 1), r a 10 cm step
    kp, r = 4.0, 0.1
    dev = ModelDevice(parse(H_TEXT), seed=1, initial_position_m=0.0)
    ys = []
    for _ in range(800):
        y = dev.read().position
        dev.command(dev.valve.centre_v + kp * (r - y))
        dev.advance(TS)
        ys.append(dev.read().position)
    sysd = control.sample_system(parse(H_TEXT).to_control(), TS, method="zoh")
    loop = control.feedback(kp * sysd, 1)
    want = r * control.step_response(loop, np.arange(801) * TS).outputs[1:]
    assert np.max(np.abs(np.array(ys) - want)) < 1e-10  # rounding of an 800-term sum
    assert ys[-1] == pytest.approx(r, abs=1e-4)  # the integrating plant settles on the target


def test_valve_saturation_clamps_the_command_to_the_valve_range():
    dev = ModelDevice(parse(H_TEXT), seed=0, initial_position_m=0.3)
    got = _device_run(dev, [20.0] * 200)  # 25 V absolute: clamped to 10 V, +5 V from centre
    want = _zoh_reference(H_TEXT, [5.0] * 200)
    assert np.allclose(got - 0.3, want, rtol=1e-9, atol=1e-12)
    assert dev.last_command_v == 10.0


def test_first_order_lag_has_the_textbook_sampled_step():
    # 1/(1 + 0.05 s), held unit step: y_n = 1 - exp(-n ts / 0.05)
    dev = ModelDevice(parse("1/(1+0.05*s)"), seed=0, initial_position_m=0.0)
    got = _device_run(dev, [1.0] * 300)
    n = np.arange(1, 301)
    assert np.allclose(got, 1 - np.exp(-n * TS / 0.05), rtol=0, atol=1e-13)


def test_quantisation_and_noise_of_the_readings():
    dev = ModelDevice(parse(H_TEXT), seed=3, initial_position_m=0.3, quantisation_m=10e-6)
    for _ in range(100):
        dev.command(5.2)
        dev.advance(TS)
        y, true = dev.read().position, dev.position_m
        assert abs(y - true) <= 5e-6 + 1e-15
        assert abs(y / 10e-6 - round(y / 10e-6)) < 1e-6

    def noisy(seed):
        d = ModelDevice(parse(H_TEXT), seed=seed, noise_m=3e-6)
        return [(d.advance(TS), d.read().position)[1] for _ in range(2000)]

    a, b = np.array(noisy(5)), np.array(noisy(5))
    assert np.array_equal(a, b)
    assert np.std(a - 0.3) == pytest.approx(3e-6, rel=0.1)


def test_sample_time_is_fixed_by_the_first_advance():
    dev = ModelDevice(parse(H_TEXT), seed=0)
    dev.advance(TS)
    with pytest.raises(BadInput, match="sample time"):
        dev.advance(2 * TS)
    with pytest.raises(BadInput, match="positive"):
        ModelDevice(parse(H_TEXT), seed=0).advance(0.0)


@pytest.mark.parametrize("text", ["s", "s^2/(s+1)"])
def test_improper_models_are_bad_input(text):
    with pytest.raises(BadInput, match="improper"):
        ModelDevice(parse(text), seed=0)


def test_describe_is_json():
    import json

    dev = ModelDevice(parse(H_TEXT), seed=4, model_spec="H")
    dev.advance(TS)
    d = json.loads(json.dumps(dev.describe()))
    assert d["kind"] == "model" and d["seed"] == 4 and d["ts"] == TS and d["model"] == "H"


def test_fractional_model_step_matches_talbot_inversion():
    import mpmath  # a test dependency (pyproject [test])
    text = "2.317/(s*(0.00208*s^1.717+0.02287*s^0.978+1))"  # the paper's H_FO(s)
    dev = ModelDevice(parse(text), seed=0, initial_position_m=0.0)
    got = _device_run(dev, [1.0] * 2100)  # a held 1 V step from t = 0: y_n = g(n ts); past two doublings
    mpmath.mp.dps = 30

    def g(t):
        return float(mpmath.invertlaplace(lambda s: 2.317 / (s * s * (0.00208 * s**1.717 + 0.02287 * s**0.978 + 1)), t, method="talbot"))

    for n in (5, 20, 50, 100, 200, 1500, 2100):
        assert got[n - 1] == pytest.approx(g(n * TS), rel=1e-6, abs=1e-9)
    assert math.isfinite(got[-1])


@pytest.mark.parametrize(
    "text, exact",
    [
        ("2", lambda t: 2.0 + 0 * t),  # a pure gain: the held step is there at the next instant
        ("1/s^2", lambda t: t**2 / 2),  # double integrator
        ("(s+2)/(s+1)", lambda t: 2 - np.exp(-t)),  # biproper: direct feedthrough 1
    ],
)
def test_textbook_step_responses(text, exact):
    dev = ModelDevice(parse(text), seed=0, initial_position_m=0.0)
    got = _device_run(dev, [1.0] * 50)
    t = np.arange(1, 51) * TS
    assert np.allclose(got, exact(t), rtol=1e-12, atol=1e-14)


def test_fractional_model_under_random_commands_matches_an_fft_superposition():
    # the device's running sum against timeresp.zoh_response (FFT convolution of
    # the same held steps): checks the superposition and its doubling chunks
    from pservo.fractional import timeresp
    text = "2.317/(s*(0.00208*s^1.717+0.02287*s^0.978+1))"
    rng = np.random.default_rng(4)
    u = np.repeat(rng.uniform(-0.5, 0.5, 125), 20)  # 2500 samples
    dev = ModelDevice(parse(text), seed=0, initial_position_m=0.0)
    got = _device_run(dev, u)  # got[n-1] = y(n ts)
    want = timeresp.zoh_response(parse(text), u, TS)  # want[k] = y(k ts)
    assert np.max(np.abs(got[:-1] - want[1:])) < 1e-9 * np.max(np.abs(want))


def test_expm_matches_a_40_digit_reference_on_the_models_zoh_matrices_and_random_ones():
    import mpmath

    from pservo.devices.expm import expm

    mpmath.mp.dps = 40
    rng = np.random.default_rng(12)
    cases = [(np.zeros((1, 1)), 0.0), (np.array([[0.0, 1.0], [0.0, 0.0]]), 2.3e-16)]  # nilpotent: the integrator
    for den in ([0.000725, 0.02704, 1.0, 0.0], [0.045**2, 2 * 0.61 * 0.045, 1.0]):  # H and G, augmented (ZOH)
        den = np.array(den) / den[0]
        n = len(den) - 1
        aug = np.zeros((n + 1, n + 1))
        aug[: n - 1, 1:n] = np.eye(n - 1)
        aug[n - 1, :n] = -den[1:][::-1]
        aug[n - 1, n] = 1.0
        cases += [(aug * ts, 1e-14) for ts in (1e-4, 1e-3, 0.1, 1.0)]  # measured <= 1.8e-15
    cases += [(rng.normal(size=(k, k)) * scale, 1e-12) for k in (2, 4, 7) for scale in (1e-3, 1.0, 30.0)]  # <= 1.6e-13
    for a, tol in cases:
        ref = np.array(mpmath.expm(mpmath.matrix(a.tolist())).tolist(), dtype=float)
        assert np.max(np.abs(expm(a) - ref)) <= tol * max(1.0, np.max(np.abs(ref))), a

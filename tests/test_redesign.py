"""Loop redesign (pservo.controllers.redesign): the gain trim against analytic
sampled-loop solutions, and the shipped FOPID's sampled loop against the ideal
continuous loop of pservo.fractional.timeresp."""

import math
from dataclasses import replace

import numpy as np
import pytest
from click.testing import CliRunner

from pservo.controllers import ControllerParams, SumOfPowersController, load_controller, load_controller_file
from pservo.controllers.redesign import loop_match, sampled_loop
from pservo.errors import BadInput
from pservo.fractional import parse
from pservo.fractional.solver import ZOHStepper

H_FO = "2.317/(s*(0.00208*s^1.717+0.02287*s^0.978+1))"


def p_on_integrator(tolerance_db, ts=1e-3, k=4.0):
    impl = replace(ControllerParams().implementation, loop_plant="10/s", loop_tolerance_db=tolerance_db, loop_t_end=0.5)
    return ControllerParams(type="fopid", kp=k, ts=ts, implementation=impl)


def direct_loop(ctrl, plant_text, n):
    """The sampled loop run sample by sample: the controller's update, the plant's exact ZOH stepper."""
    plant = ZOHStepper(parse(plant_text), ctrl.ts, capacity=n + 1)
    y = np.zeros(n)
    ctrl.reset()
    for k in range(n):
        nxt = plant.step(ctrl.update(1.0, y[k]))
        if k + 1 < n:
            y[k + 1] = nxt
    return y


def test_trim_of_a_p_loop_is_the_analytic_one():
    # P gain k on a/s: ideal y = 1 - exp(-k a t); sampled with ZOH y_n = 1 - (1 - g k a T)^n,
    # equal at every sample for g = (1 - exp(-k a T)) / (k a T) (here 0.980263, -0.173 dB)
    k, a, ts = 4.0, 10.0, 1e-3
    exact = (1.0 - math.exp(-k * a * ts)) / (k * a * ts)
    m = loop_match(p_on_integrator(1.0))
    assert m.gain == pytest.approx(exact, rel=1e-6)
    assert m.gap_max_after < 1e-6 < 0.005 < m.gap_max_before
    n = 501
    t = ts * np.arange(n)
    y = direct_loop(SumOfPowersController(p_on_integrator(1.0)), "10/s", n)
    assert np.max(np.abs(y - (1.0 - np.exp(-k * a * t)))) < 1e-6


def test_trim_stops_at_the_tolerance():
    # the analytic optimum is -0.173 dB; 0.05 dB allowed: the trim is the edge of it
    m = loop_match(p_on_integrator(0.05))
    assert m.gain_db == pytest.approx(-0.05, abs=1e-9)
    assert m.gap_max_after < m.gap_max_before
    c = SumOfPowersController(p_on_integrator(0.05))
    assert c.discrete_freqresp(np.array([1.0]))[0].real == pytest.approx(4.0 * 10 ** (-0.05 / 20), rel=1e-12)


def test_recursion_is_the_loop_run_sample_by_sample():
    c = load_controller("fopid")
    n = int(round(1.4 / c.ts)) + 1
    wide = SumOfPowersController(c.params.replace(u_min=-1e12, u_max=1e12))
    y = direct_loop(wide, H_FO, n)
    from pservo.controllers.redesign import impulse_response
    from pservo.fractional.timeresp import zoh_pulse_response

    plain = SumOfPowersController(wide.params.replace(implementation=wide.params.implementation.operators_only()))
    m = np.convolve(zoh_pulse_response(parse(H_FO), n, c.ts), impulse_response(plain, n))[:n]
    assert np.max(np.abs(sampled_loop(wide.loop_match.gain, m, np.ones(n)) - y)) < 1e-10


def test_shipped_fopid_sampled_loop_is_within_002_of_the_ideal_loop():
    """Issue 3's loop goal, measured against timeresp's ideal loop: 0.0182 with the
    trim (0.0203 without), and the implementation still within 0.05 dB / 0.2 deg."""
    from pservo.fractional.timeresp import step_response

    c = load_controller("fopid")
    wide = SumOfPowersController(c.params.replace(u_min=-1e12, u_max=1e12))
    n = int(round(1.4 / c.ts)) + 1
    t = c.ts * np.arange(n)
    ideal = np.asarray(step_response((c.ideal_tf() * parse(H_FO)).feedback(), t), dtype=float)
    gap = np.max(np.abs(direct_loop(wide, H_FO, n) - ideal))
    assert gap <= 0.0185
    assert wide.loop_match.gap_max_after == pytest.approx(gap, abs=1e-9)
    assert wide.loop_match.gap_max_before > 0.02
    w = np.logspace(-1, math.log10(300.0), 1000)
    ratio = c.discrete_freqresp(w) / (7.609 + 29.365 * (1j * w) ** -0.011 + 0.799 * (1j * w) ** 1.134)
    assert np.max(np.abs(20 * np.log10(np.abs(ratio)))) <= 0.05 + 1e-9
    assert np.max(np.abs(np.degrees(np.angle(ratio)))) <= 0.2


def test_no_room_means_no_trim():
    m = loop_match(load_controller("fopid", ts=2e-3).params)  # the fit alone is more than 0.05 dB off at 2 ms
    lo, hi = m.trim_range_db
    assert lo >= hi and m.gain == 1.0 and m.gap_max_after == m.gap_max_before


@pytest.mark.parametrize(
    "extra, message",
    [
        ({"loop_plant": "2/(s*(0.1*s+"}, "loop_plant"),
        ({"loop_plant": "s+1"}, "strictly proper"),
        ({"loop_plant": 3}, "loop_plant"),
        ({"loop_plant": "1/s", "loop_t_end": -1.0}, "loop_t_end"),
        ({"loop_plant": "1/s", "loop_t_end": 100.0}, "samples"),
        ({"loop_plant": "1/s", "loop_tolerance_db": -0.1}, "loop_tolerance_db"),
        ({"loop_plant": "1/(s^2*(s+1))"}, "unstable"),  # C H / (1 + C H) has poles in Re s > 0
        ({"loop_plant": "1/s^50"}, "unstable"),
        ({"loop_plant": "0/s"}, "is zero"),
        ({"loop_plant": "1e300/(s*(1e-300*s+1))"}, "beyond the floating-point range"),
        ({"loop_plant": "1/(s^1.999*(s^0.001+1e-9))"}, "beyond the floating-point range"),
    ],
)
def test_bad_loop_settings_are_one_line_errors(tmp_path, extra, message):
    import tomli_w

    from pservo.cli.main import cli

    data = load_controller("fopid").params.to_dict()
    data["implementation"].update(extra)
    path = tmp_path / "c.toml"
    path.write_bytes(tomli_w.dumps(data).encode())
    with pytest.raises(BadInput, match=message):
        load_controller_file(path)
    result = CliRunner().invoke(cli, ["bode", str(path), "--ts", "1e-3"])
    assert result.exit_code == 2
    assert result.output.count("\n") == 1 and result.output.startswith("pservo: error:") and message in result.output


def test_derivative_on_measurement_cannot_be_redesigned():
    p = load_controller("fopid").params.replace(derivative_on="measurement")
    with pytest.raises(BadInput, match="derivative_on"):
        SumOfPowersController(p)


def test_unstable_sampled_loop_is_refused():
    # P gain 4 on 1000/s at 1 ms: k a T = 4 > 2, the sampled loop diverges
    p = p_on_integrator(0.05).replace(
        implementation=replace(p_on_integrator(0.05).implementation, loop_plant="1000/s")
    )
    with pytest.raises(BadInput, match="diverges"):
        SumOfPowersController(p).update(1.0, 0.0)

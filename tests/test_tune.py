"""The tuner's loop simulator against the real-time controller driving the
model device by hand (two independent implementations of the same sampled
loop), and the tuner's results and failures."""

import numpy as np
import pytest

from pservo.analysis.loopsim import Gains, Loop, discretise_plant, plant_error
from pservo.analysis.tune import check_loop_stable, track_references, tune
from pservo.controllers import load_controller
from pservo.devices.model import ModelDevice
from pservo.errors import BadInput, RunFailed
from pservo.fractional import parse

TS = 1e-3
H = parse("2.325/(s*(0.000725*s^2+0.02704*s+1))")
H_FO = parse("2.317/(s*(0.00208*s^1.717+0.02287*s^0.978+1))")


def _by_hand(plant, controller, reference, y0=0.3):
    """The loop as the runner runs it: read, update, command, advance; model device."""
    dev = ModelDevice(plant, seed=0, initial_position_m=y0)
    controller.reset()
    y = np.empty(len(reference))
    for n, r in enumerate(reference):
        y[n] = dev.read().position - y0
        u = controller.update(r + y0, y[n] + y0)
        dev.command(dev.valve.centre_v + u)
        dev.advance(TS)
    return y


@pytest.mark.parametrize("plant,tol", [(H, 1e-10), (H_FO, 2e-5)])
@pytest.mark.parametrize("spec,ref", [("pid", "sine"), ("fopid", "step")])
def test_loop_simulator_matches_the_real_time_controller_on_the_model_device(plant, tol, spec, ref):
    r = track_references(TS, refs=(ref,))[ref][:1400]
    ctl = load_controller(spec, TS)
    fast = Loop(plant, TS).simulate(ctl, r)
    slow = _by_hand(plant, load_controller(spec, TS), r)
    assert np.max(np.abs(fast.y - slow)) < tol
    if ref == "step":  # the FOPID's derivative kick saturates the valve: anti-windup exercised
        assert np.max(np.abs(fast.u)) == pytest.approx(5.0)


def test_anti_windup_matches_the_real_time_controller_under_tight_saturation():
    # +-0.3 V: the FOPID's fractional integral is clamped (held) for long stretches
    from pservo.controllers import controller_from_params, resolve_controller_params

    params = resolve_controller_params("fopid", TS).replace(u_min=-0.3, u_max=0.3)
    r = track_references(TS, refs=("step",))["step"]
    fast = Loop(H, TS).simulate(params, r)
    slow = _by_hand(H, controller_from_params(params), r)
    assert np.mean(np.abs(fast.u) == 0.3) > 0.2  # saturated a good part of the time
    assert np.max(np.abs(fast.y - slow)) < 1e-10


def test_fractional_plant_tail_fit_is_accurate():
    p = discretise_plant(H_FO, TS)
    assert plant_error(H_FO, TS, p, 20000) < 1e-5  # m per V of held step, over 20 s


def test_pid_tuning_lowers_the_cost_and_the_file_reproduces_it(tmp_path):
    from pservo.controllers import save_controller_file

    refs = track_references(TS)
    res = tune(H, "pid", refs, TS)
    assert res.cost_after < 0.9 * res.cost_before
    path = tmp_path / "pid.toml"
    save_controller_file(path, res.params(TS, -5.0, 5.0))
    ctl = load_controller(str(path), TS)
    r = refs["ramp"]
    y = _by_hand(H, ctl, r)
    ise = TS * np.sum((r - y) ** 2)  # the tuner's rectangle sum, by an independent loop
    assert ise == pytest.approx(res.ise_after["ramp"], rel=1e-6)


def test_fopid_tuning_starts_from_the_pid_and_keeps_bounded_orders():
    refs = {k: v[:3000] for k, v in track_references(TS).items()}
    pid = Gains(6.786, 0.07022, 0.0216)
    res = tune(H, "fopid", refs, TS, start=pid, max_evals=60)
    assert [s for s, _ in res.stages][:2] == ["lambda mu", "all five"]
    assert res.start == pid
    assert 0 < res.gains.lam <= 1.0 and 0 < res.gains.mu < 2.0
    assert res.cost_after < res.cost_before


def test_unstable_loop_is_refused():
    # The issue: the paper's G(s) under the paper's PID is an unstable loop.
    g = parse("1.0034/((1+2*0.6082*0.045*s+(0.045*s)^2)*(1+0.0542*s))")
    with pytest.raises(RunFailed, match="unstable"):
        check_loop_stable(g, Gains(6.786, 0.07022, 0.0216))
    check_loop_stable(H, Gains(6.786, 0.07022, 0.0216))  # and H under it is stable


def test_bad_inputs():
    with pytest.raises(BadInput):
        tune(H, "pd", track_references(TS), TS)
    with pytest.raises(BadInput):
        tune(H, "pid", {}, TS)
    with pytest.raises(BadInput, match="strictly proper"):
        Loop(parse("(s+1)/(s+2)"), TS)
    with pytest.raises(BadInput):
        Loop(H, TS, u_min=1.0, u_max=5.0)


def test_cli_tune_writes_controller_and_map(tmp_path):
    from click.testing import CliRunner

    from pservo.cli.main import cli

    out, png = tmp_path / "pid.toml", tmp_path / "map.png"
    res = CliRunner().invoke(cli, ["tune", "H", "--controller", "pid", "-o", str(out), "--map", str(png)])
    assert res.exit_code == 0, res.output
    assert "ISE before" in res.output and "ISE after" in res.output
    assert load_controller(str(out)).params.type == "pid"
    assert png.stat().st_size > 1000 and png.read_bytes()[:4] == b"\x89PNG"
    bad = tmp_path / "g.toml"
    res = CliRunner().invoke(cli, ["tune", "G", "--controller", "pid", "-o", str(bad)])
    assert res.exit_code == 2 and "closed-loop model" in res.output and not bad.exists()


def test_controller_frequency_response_is_the_real_time_controllers():
    # Independent: feed the real-time FOPID an impulse of error, take the DFT of
    # its command (linear: no saturation at this size) and compare at DFT bins.
    from pservo.analysis.tune import controller_freqresp
    from pservo.controllers import controller_from_params, resolve_controller_params

    params = resolve_controller_params("fopid", TS).replace(u_min=-1e9, u_max=1e9)
    ctl = controller_from_params(params)
    ctl.reset()
    n = 1 << 16
    u = np.array([ctl.update(1e-3 if k == 0 else 0.0, 0.0) for k in range(n)]) / 1e-3
    bins = np.array([20, 200, 2000, 10000])
    w = 2 * np.pi * bins / (n * TS)
    measured = np.fft.fft(u)[bins]
    assert np.max(np.abs(measured / controller_freqresp(params, w) - 1)) < 1e-3


def test_tuned_loop_respects_the_sensitivity_bound():
    refs = {k: v[:2000] for k, v in track_references(TS).items()}
    res = tune(H, "pid", refs, TS, ms_max=1.6)
    assert res.ms_after <= 1.6 * 1.01
    free = tune(H, "pid", refs, TS, ms_max=float("inf"))
    assert free.ms_after > res.ms_after  # ISE alone goes for more aggressive gains

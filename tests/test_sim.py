"""The sim device against the calibration targets of docs/physics.md
and the paper's identified models, and against independent solutions.

References: G(s) and H(s) of the paper (python-control step responses), the
steady state of the model equations solved by scipy.optimize.fsolve, the
closed-form step response of a damped second-order system.
"""

from __future__ import annotations

import math

import control
import numpy as np
import pytest
from scipy.optimize import brentq, fsolve

from pservo.devices.sim import SimDevice, sim_params
from pservo.devices.sim import reference as ref

TS = 1e-3  # s, the loop's sample time
LASKI = sim_params()


def run_p_loop(device: SimDevice, target_m: float, duration_s: float, kp_v_m: float = 4.0) -> np.ndarray:
    """The paper's identification loop: u = centre + kp (r - y) every sample.
    Returns the true positions at the sample instants (first: before the step)."""
    xs = [device.state.x]
    for _ in range(int(round(duration_s / TS))):
        y = device.read().position
        device.command(device.valve.centre_v + kp_v_m * (target_m - y))
        device.advance(TS)
        xs.append(device.state.x)
    return np.array(xs)


def g_step(t: np.ndarray) -> np.ndarray:
    """The paper's G(s) (step identification, fit 93.05 %): its unit step response."""
    G = control.tf([1.0034], [1]) / (control.tf([0.045**2, 2 * 0.6082 * 0.045, 1], [1]) * control.tf([0.0542, 1], [1]))
    return control.step_response(G, t).outputs


# --- the physics against independent solutions ------------------------------------


def test_rest_pressure_is_where_the_centred_edges_balance():
    # brentq on the flow balance, written here from ISO 6358 (independent of the bisection)
    p = LASKI
    c, b = p.leak_m3_s_pa, p.critical_ratio

    def mass_flow(p_up, p_down):
        r = p_down / p_up
        phi = 1.0 if r <= b else math.sqrt(1 - ((r - b) / (1 - b)) ** 2)
        return c * p.rho0_kg_m3 * p_up * math.sqrt(p.t0_k / p.temperature_k) * phi

    expected = brentq(lambda x: mass_flow(p.supply_pa, x) - mass_flow(x, p.p_atm_pa), p.p_atm_pa * 1.01, p.supply_pa * 0.99)
    dev = SimDevice(p, seed=1)
    assert dev.state.p1 == pytest.approx(expected, rel=1e-9)
    assert dev.state.p2 == pytest.approx(expected, rel=1e-9)
    # and nothing moves with the valve centred: 2 s at rest
    for _ in range(2000):
        dev.advance(TS)
    st = dev.state
    assert st.stuck and st.x == 0.3
    assert st.p1 == pytest.approx(expected, rel=1e-6)


def test_spool_follows_the_closed_form_second_order_step():
    # s(t) = 1 - exp(-z w t) (cos(wd t) + z w / wd sin(wd t)), u = 0.5 held
    p = LASKI
    dev = SimDevice(p, seed=0)
    dev.command(p.valve_centre_v + 0.5 * p.valve_span_v)
    w, z = 2 * math.pi * p.spool_frequency_hz, p.spool_damping
    wd = w * math.sqrt(1 - z * z)
    worst = 0.0
    for k in range(1, 31):
        dev.advance(TS)
        t = k * TS
        exact = 0.5 * (1 - math.exp(-z * w * t) * (math.cos(wd * t) + z * w / wd * math.sin(wd * t)))
        worst = max(worst, abs(dev.state.spool - exact))
    assert worst < 0.025 * 0.5  # first-order method at h w = 0.063: phase error under 2.5 % of the step


def test_steady_velocity_matches_the_solved_steady_state():
    # fsolve on the model's algebraic steady state (dp1 = dp2 = 0, force balance)
    # against a long open-loop run of the simulator at 0.3 V
    p = LASKI
    du = 0.3
    u = du / p.valve_span_v

    def equations(z):
        p1, p2, v = z[0] * 1e5, z[1] * 1e5, z[2]
        st = ref.SimState(0.3, v, p1, p2, u, 0.0, 0.0, False, 0.0)
        dp1, dp2 = ref.pressure_rates(st, p)
        return [dp1 / 1e6, dp2 / 1e6, (p.area_m2 * (p1 - p2) - p.coulomb_friction_n - p.viscous_n_s_m * v) / 10]

    v_ss = fsolve(equations, [6.0, 4.0, 0.5], xtol=1e-12)[2]
    assert v_ss / du == pytest.approx(2.325, rel=0.02)  # H(s): 2.325 m/s/V
    dev = SimDevice(p, seed=0, initial_position_m=0.0, cold_state=0.0)
    dev.command(p.valve_centre_v + du)
    speeds = []
    for _ in range(550):
        dev.advance(TS)
        speeds.append(dev.state.v)
    # the last approach is slow (time constant ~ chamber volume): from below, within 2.5 % at 0.55 s
    late = np.array(speeds[300:])
    assert np.all(np.diff(late) > 0) and np.all(late < v_ss)
    assert late[-1] == pytest.approx(v_ss, rel=0.025)


@pytest.mark.parametrize("start, target", [(0.2, 0.3), (0.08, 0.02)])
def test_substeps_of_0_1_ms_are_within_a_tenth_of_a_millimetre_rms(start, target):
    # against a ten times finer run (0.01 ms); the second move ends near the
    # stiff end (small chamber). Measured: 0.08 and 0.12 mm rms.
    def run(h):
        p = sim_params(overrides={"substep_s": h})
        return run_p_loop(SimDevice(p, seed=3, initial_position_m=start, cold_state=0.0), target, 0.6)

    fine = run(1e-5)
    err = {h: np.sqrt(np.mean((run(h) - fine) ** 2)) for h in (1e-4, 5e-5)}
    assert 0 < err[1e-4] < 0.2e-3  # model note: "0.1 ms sub-steps keep the error near 0.1 mm rms"
    assert err[5e-5] < err[1e-4]  # and it shrinks with the sub-step (first-order method)


def test_end_stops_hold_the_piston_inside_the_stroke():
    dev = SimDevice(LASKI, seed=0, initial_position_m=0.5, cold_state=0.0)
    dev.command(10.0)  # full opening towards +x
    xs = []
    for _ in range(1500):
        dev.advance(TS)
        xs.append(dev.state.x)
    assert max(xs) <= LASKI.stroke_m
    assert xs[-1] == LASKI.stroke_m and dev.state.stuck and dev.state.v == 0.0
    dev.command(0.0)
    for _ in range(1500):
        dev.advance(TS)
    assert dev.state.x == 0.0


# --- calibration targets (docs/physics.md) -------------------------------------


def test_open_loop_velocity_gain_at_a_0_3_v_step_is_near_h():
    # H(s) = 2.325 / (s (...)): 2.325 m/s per V of valve command
    dev = SimDevice(LASKI, seed=0, initial_position_m=0.05, cold_state=0.0)
    dev.command(5.3)
    xs = []
    for _ in range(450):
        dev.advance(TS)
        xs.append(dev.state.x)
    speed = (xs[-1] - xs[-151]) / 0.15  # mean speed over the last 150 ms
    assert speed / 0.3 == pytest.approx(2.325, rel=0.05)


def test_gain_falls_with_the_opening_as_the_model_note_says():
    gains = []
    for du in (0.1, 1.0):
        dev = SimDevice(LASKI, seed=0, initial_position_m=0.05, cold_state=0.0)
        dev.command(5.0 + du)
        for _ in range(250):
            dev.advance(TS)
        gains.append(dev.state.v / du)
    assert gains[0] == pytest.approx(2.50, rel=0.06)
    assert gains[1] == pytest.approx(1.80, rel=0.06)


@pytest.mark.parametrize("start, target", [(0.2, 0.3), (0.4, 0.3)])
def test_proportional_loop_step_follows_g(start, target):
    dev = SimDevice(LASKI, seed=11, initial_position_m=start, cold_state=0.0)
    x = run_p_loop(dev, target, 1.0)
    t = np.arange(x.size) * TS
    e = (x - start) / (target - start)  # normalised step
    g = g_step(t)
    rms = np.sqrt(np.mean((e - g) ** 2))
    assert rms < 0.05  # target: within 5 % rms of G(s)'s normalised step (measured 2.1 %)
    t63 = t[np.argmax(e >= 0.632)]
    assert t63 == pytest.approx(0.126, rel=0.1)  # G: 0.126 s
    outside = np.nonzero(np.abs(e - 1) > 0.02)[0]
    settling = t[outside[-1] + 1]
    # G: 0.28 s; the model sticks ~2.6 mm short and slips past the target at ~0.4 s
    assert 0.25 < settling < 0.5


def test_point_to_point_moves_end_about_a_millimetre_off_from_stick_slip():
    dev = SimDevice(LASKI, seed=5, initial_position_m=0.3, cold_state=0.0)
    errors = []
    for target in (0.4, 0.2, 0.35, 0.15, 0.45, 0.25):
        x = run_p_loop(dev, target, 1.5)
        errors.append(abs(target - x[-1]))
        assert dev.state.stuck  # at rest, held by static friction
    errors_mm = np.array(errors) * 1e3
    # a P loop of 4 V/m has no integral action: the piston sticks where the
    # valve force no longer beats static friction (model note: 0.4 to 1.6 mm)
    assert np.all(errors_mm > 0.2) and np.all(errors_mm < 3.0)
    assert 0.5 < np.median(errors_mm) < 2.0


def test_cold_state_decays_over_about_twenty_random_moves():
    rng = np.random.default_rng(2024)
    dev = SimDevice(LASKI, seed=2024, initial_position_m=0.3, cold_state=1.0)
    position, w = 0.3, []
    for _ in range(20):
        target = position
        while abs(target - position) < 0.05:
            target = rng.uniform(0.1, 0.5)
        run_p_loop(dev, target, abs(target - position) / 0.5 + rng.uniform(0.6, 1.2))
        position = target
        w.append(dev.state.w)
    # model note: 0.46 / 0.26 / 0.02 after 5 / 10 / 20 moves
    assert 0.2 < w[4] < 0.6
    assert 0.05 < w[9] < 0.35
    assert w[19] < 0.05


def test_cold_friction_slows_the_first_moves():
    cold = run_p_loop(SimDevice(LASKI, seed=0, initial_position_m=0.2, cold_state=1.0), 0.3, 0.3)
    warm = run_p_loop(SimDevice(LASKI, seed=0, initial_position_m=0.2, cold_state=0.0), 0.3, 0.3)
    t = np.arange(cold.size) * TS
    assert t[np.argmax(cold >= 0.263)] > t[np.argmax(warm >= 0.263)]


def test_datasheet_set_is_the_slow_nominal_rig():
    p = sim_params("datasheet")
    assert p.mass_kg == 0.8 and p.opening_gain == 0.0
    dev = SimDevice(p, seed=0, initial_position_m=0.05, cold_state=0.0)
    dev.command(5.3)
    for _ in range(300):
        dev.advance(TS)
    assert dev.state.v / 0.3 == pytest.approx(0.6, rel=0.1)  # model note: 0.6 m/s/V


# --- sensor and seeding ------------------------------------------------------------


def test_readings_are_quantised_noisy_and_seeded():
    def readings(seed):
        dev = SimDevice(LASKI, seed=seed, initial_position_m=0.3)
        out = []
        for _ in range(5000):
            dev.advance(TS)
            out.append(dev.read().position)
        return np.array(out)

    a, b, c = readings(7), readings(7), readings(8)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    q = LASKI.sensor_quantum_m
    assert np.allclose(np.round(a / q) * q, a, rtol=0, atol=1e-12)
    # at rest at 0.3 m: readings are 0.3 + q k; with n ~ N(0, 3 um), P(|n| > 5 um) = 0.0956
    off = np.mean(np.abs(a - 0.3) > 1e-9)
    assert off == pytest.approx(2 * (1 - 0.5 * (1 + math.erf(5e-6 / 3e-6 / math.sqrt(2)))), abs=0.015)
    assert abs(a.mean() - 0.3) < 1e-6


def test_read_is_the_same_until_the_next_advance():
    dev = SimDevice(LASKI, seed=1)
    first = dev.read()
    assert dev.read() is first or dev.read() == first
    dev.advance(TS)
    assert dev.read().t == pytest.approx(TS)
    assert dev.read().p1 == dev.state.p1


def test_closing_centres_the_valve():
    dev = SimDevice(LASKI, seed=1)
    dev.command(7.0)
    dev.close()
    assert dev.last_command_v == 5.0
    dev.close()  # idempotent


@pytest.mark.parametrize("set_name", ["laski", "datasheet"])
def test_violent_commands_keep_the_state_physical(set_name):
    # full-opening bangs into both end stops and random levels for 5 s
    p = sim_params(set_name)
    rng = np.random.default_rng(17)
    dev = SimDevice(p, seed=17, initial_position_m=0.3, cold_state=1.0)
    volts = 5.0
    for k in range(5000):
        if k % 150 == 0:
            volts = float(rng.choice([0.0, 10.0, rng.uniform(0.0, 10.0)]))
        dev.command(volts)
        dev.advance(TS)
        st = dev.state
        assert 0.0 <= st.x <= p.stroke_m
        assert 0.5 * p.p_atm_pa < min(st.p1, st.p2) and max(st.p1, st.p2) < 1.5 * p.supply_pa
        assert abs(st.v) < 4.0 and 0.0 <= st.w <= 1.0

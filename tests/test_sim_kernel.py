"""The compiled kernel against the readable pure-Python reference: the same
physics, so the trajectories must agree to rounding (1e-9 m on positions over a
simulated second), through stick, slip, reversals and an end stop."""

from __future__ import annotations

import numpy as np
import pytest

from pservo.devices.sim import SimDevice, sim_params

TS = 1e-3


def _drive(implementation: str, params, seed: int, commands) -> np.ndarray:
    dev = SimDevice(params, seed=seed, initial_position_m=0.25, cold_state=0.7, implementation=implementation)
    rows = []
    for volts in commands:
        dev.command(volts)
        dev.advance(TS)
        st = dev.state
        rows.append((st.x, st.v, st.p1, st.p2, st.spool, st.w, float(st.stuck), dev.read().position))
    return np.array(rows)


def _commands(seed: int, n: int = 1000) -> np.ndarray:
    # steps of random size held 20..120 ms: breakaways, stick, reversals, and a
    # push into the far end stop at full opening
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        out += [5.0 + rng.uniform(-1.5, 1.5)] * int(rng.integers(20, 120))
    out = np.array(out[:n])
    out[700:850] = 10.0
    return out


@pytest.mark.parametrize("set_name", ["laski", "datasheet"])
def test_kernel_matches_reference_over_a_second(set_name):
    params = sim_params(set_name)
    commands = _commands(42)
    fast = _drive("fast", params, 9, commands)
    slow = _drive("reference", params, 9, commands)
    assert np.max(np.abs(fast[:, 0] - slow[:, 0])) < 1e-9  # position (m)
    assert np.max(np.abs(fast[:, 1] - slow[:, 1])) < 1e-6  # velocity (m/s)
    assert np.max(np.abs(fast[:, 2:4] - slow[:, 2:4])) < 1e-3  # pressures (Pa)
    assert np.array_equal(fast[:, 6], slow[:, 6])  # same stick/slip decisions
    assert np.array_equal(fast[:, 7], slow[:, 7])  # same readings
    # the run did exercise the logic it claims to
    stuck = fast[:, 6]
    assert stuck.min() == 0.0 and stuck.max() == 1.0
    assert np.any(np.diff(np.sign(fast[:, 1])) != 0)
    assert np.max(fast[:, 0]) == params.stroke_m


def test_uneven_advances_split_into_equal_substeps():
    # 2.5 ms as one advance = 25 sub-steps of 0.1 ms = 2.5 advances of 1 ms (here 5 of 0.5 ms)
    params = sim_params()
    a = SimDevice(params, seed=1, initial_position_m=0.2, cold_state=0.0)
    b = SimDevice(params, seed=1, initial_position_m=0.2, cold_state=0.0)
    a.command(6.0)
    b.command(6.0)
    for _ in range(40):
        a.advance(2.5e-3)
        for _ in range(5):
            b.advance(0.5e-3)
    assert a.state.t == pytest.approx(0.1)
    assert a.state.x == pytest.approx(b.state.x, abs=1e-12)


def test_the_ahead_of_time_kernel_gives_the_numbers_of_numba_s():
    """When the kernel is built ahead of time (make install), it is the same
    functions through the same compiler: the same numbers, bit for bit."""
    from pservo.devices.sim import aot, kernel, kernel_jit

    compiled = aot.load()
    if compiled is None:
        pytest.skip("the sim kernel is not built ahead of time here (python -m pservo.devices.sim.aot)")
    params = sim_params()
    par = kernel.pack_params(params)
    from pservo.devices.sim import reference as ref

    start = kernel.pack_state(ref.initial_state(params, 0.25, 0.7))
    a, b = start.copy(), start.copy()
    for k, volts in enumerate(_commands(5, 600)):
        u = (volts - 5.0) / 5.0
        assert compiled(a, par, u, 10, 1e-4) == kernel_jit.advance(b, par, u, 10, 1e-4), k
        assert np.array_equal(a, b)


def test_an_edited_kernel_is_not_run_from_a_stale_build(monkeypatch, tmp_path):
    from pservo.devices.sim import aot

    if aot.load() is None:
        pytest.skip("the sim kernel is not built ahead of time here")
    monkeypatch.setattr(aot, "stamp", lambda numba_version=None: "another kernel")
    assert aot.load() is None

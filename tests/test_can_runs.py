"""End to end: the runner (pservo.runner) drives a rig over CAN (in-process
virtual bus, lockstep) served by the emulator. A clean run completes; each
injected fault ends the run ``failed`` with its reason recorded in the run
file, the last recorded command at centre, and the node's valve at centre."""

from __future__ import annotations

import pytest

from pservo.devices.can import Faults
from pservo.runner import run_track
from pservo.store.runfile import open_run
from test_can_support import RampPlant, can_rig, no_emulator_threads_left, served, wait_until  # noqa: F401 (fixture)

CENTRE = 5.0

PROTOCOL = """
kind = "track"
ts = 0.001
controller = "4"

[approach]
speed_m_s = 0.2
settle_s = 0.01

[step]
offset_m = {offset}
amplitude_m = 0.05
duration_s = {duration}
"""


def track(tmp_path, device, duration: float, controller: str = "4", progress=None, offset: float = 0.3):
    tmp_path.mkdir(parents=True, exist_ok=True)
    protocol = tmp_path / "track.toml"
    protocol.write_text(PROTOCOL.format(duration=duration, offset=offset))
    return run_track("step", controller=controller, device=device, runs_dir=tmp_path / "runs", seed=3,
                     protocol=protocol, progress=progress)


def finished_safely(result, emulator) -> None:
    record = open_run(result.path)
    assert record.attrs["status"] == result.status
    assert record.attrs["reason"] == result.reason
    assert record.signals["valve"][-1] == CENTRE  # the last sample records the centring command
    assert wait_until(lambda: emulator.valve_v == pytest.approx(CENTRE, abs=1e-3), 1.0)


def test_clean_run_over_can_completes(tmp_path):
    rig = can_rig("canopen", "lockstep", reply_timeout_s=1.0)
    with served(rig, plant=RampPlant(gain=0.2)) as (emulator, device):
        result = track(tmp_path, device, duration=0.2)
        assert result.status == "complete", result.reason
        record = open_run(result.path)
        # a P loop of 4 V/m on an integrator 0.2 m/s/V: first order with tau = 1/(4*0.2) = 1.25 s;
        # after 0.2 s of a 5 cm step the position rose 5 cm (1 - exp(-0.16)) = 7.4 mm
        rise = record.signals["position"][-2] - 0.3
        assert rise == pytest.approx(0.05 * (1 - 2.718281828459045 ** (-0.8 * 0.2)), abs=0.4e-3)
        finished_safely(result, emulator)


@pytest.mark.parametrize("layout, lsb", [("dbc", 12e-6), ("canopen", 18.75e-6)])
def test_runner_over_can_equals_the_runner_on_sim(tmp_path, layout, lsb):
    """The same run (P 4 V/m, 5 cm step, 0.3 s, seed 7) through the runner on the
    sim device and over CAN to the emulator serving the same sim."""
    from pservo.devices.sim import SimDevice, params_from_section

    rig = can_rig(layout, "lockstep", reply_timeout_s=2.0)

    def sim():
        params, options = params_from_section(rig.section("sim"), "test")
        return SimDevice(params, 7, rig=rig, **options)

    sim().advance(0.001)  # compile the kernel before the paced run
    # Start 20.5 mm below the step (an approach of 102.5 samples at 0.2 m/s): the
    # approach's length then cannot flip with the last bit of the start reading
    # (0.3 m over CAN decodes as 0.30000000000000004).
    on_sim = track(tmp_path / "sim", sim(), duration=0.3, offset=0.3205)
    with served(rig, plant=sim()) as (emulator, device):
        over_can = track(tmp_path / "can", device, duration=0.3, offset=0.3205)
    assert on_sim.status == over_can.status == "complete"
    y_sim = open_run(on_sim.path).signals["position"]
    y_can = open_run(over_can.path).signals["position"]
    assert len(y_sim) == len(y_can) and y_sim[-1] - y_sim[0] > 0.02
    assert abs(y_can - y_sim).max() <= 2 * lsb
    assert over_can.metrics["ise"] == pytest.approx(on_sim.metrics["ise"], rel=1e-3)  # measured 2e-6, 4e-5
    assert over_can.metrics["max_abs_error"] == pytest.approx(on_sim.metrics["max_abs_error"], abs=lsb)


@pytest.mark.parametrize(
    "layout, fault, words",
    [
        ("dbc", dict(silence_after_s=0.0), "watchdog"),
        ("canopen", dict(drop_fraction=1.0), "watchdog"),
        ("dbc", dict(delay_s=0.2), ("watchdog", "command-to-sensor delay")),  # whichever sees it first
        ("canopen", dict(bus_off_after_s=0.0), "EMCY 0x8120 (CAN in error passive mode)"),  # its last words
        ("dbc", dict(bus_off_after_s=0.0), "bus-off"),
    ],
)
def test_fault_during_a_run_fails_it_safely(tmp_path, layout, fault, words):
    # watchdog 10 ms = 10 lockstep ticks; a missing answer costs the 5 ms reply timeout
    rig = can_rig(layout, "lockstep", reply_timeout_s=0.005, command_timeout_s=0.2, limits={"watchdog_s": 0.01})
    with served(rig, plant=RampPlant(gain=0.2)) as (emulator, device):
        injected = []

        def inject(progress):  # the first progress report (after 0.2 s of run) brings the fault
            if not injected:
                injected.append(emulator.inject(**fault))

        result = track(tmp_path, device, duration=1.0, progress=inject)
        assert injected
        assert result.status == "failed"
        assert any(w in result.reason for w in ((words,) if isinstance(words, str) else words))
        finished_safely(result, emulator)


def test_stuck_sensor_during_a_run_fails_it_safely(tmp_path):
    rig = can_rig("dbc", "lockstep", reply_timeout_s=1.0, command_timeout_s=0.5)
    # a stiff P loop (40 V/m): with the reading frozen at 0.30 m the command stays 2 V off centre
    with served(rig, plant=RampPlant(gain=0.02), faults=Faults(stuck_after_s=0.0)) as (emulator, device):
        result = track(tmp_path, device, duration=2.0, controller="40")
        assert result.status == "failed"
        assert "stuck sensor" in result.reason
        finished_safely(result, emulator)

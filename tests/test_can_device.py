"""The CAN device against the emulator on an in-process virtual bus: a closed
loop over CAN equals the same loop on ``sim`` directly, within the sensor
quantisation of the frame layout, for both layouts."""

from __future__ import annotations

import math
import time

import can
import numpy as np
import pytest

from pservo.devices.can import parse_can_section
from pservo.devices.can.layout import make_layout
from pservo.devices.check import check_device
from pservo.devices.sim import SimDevice, params_from_section
from test_can_support import RampPlant, can_rig, no_emulator_threads_left, served, wait_until  # noqa: F401 (fixture)

KP = 4.0  # V/m: the paper's identification loop
CENTRE = 5.0
#: node quantisation of the position (m per count) in the shipped rigs
POSITION_LSB = {"dbc": 0.06 * 0.0002, "canopen": 1.875e-5}


def p_loop(device, reference_m: float, n: int, advance: bool) -> tuple[np.ndarray, np.ndarray]:
    """The runner's tick order: read, command centre + Kp e, (advance). Returns positions, commands."""
    positions, commands = np.empty(n), np.empty(n)
    for k in range(n):
        s = device.read()
        positions[k] = s.position
        commands[k] = device.command(CENTRE + KP * (reference_m - s.position))
        if advance:
            device.advance(0.001)
    return positions, commands


def sim_for(rig, seed: int) -> SimDevice:
    params, options = params_from_section(rig.section("sim"), "test")
    return SimDevice(params, seed, rig=rig, **options)


@pytest.fixture(scope="module", autouse=True)
def compiled_kernel():
    """Compile the sim kernel once, so that no first-call pause lands inside a loop."""
    SimDevice(seed=0).advance(0.001)


@pytest.mark.parametrize("layout", ["dbc", "canopen"])
def test_p_loop_over_can_equals_the_loop_on_sim(layout):
    rig = can_rig(layout, "lockstep", reply_timeout_s=2.0)  # generous: no frame may count as missing
    n, seed, reference = 300, 11, 0.35  # a 5 cm step from 0.30 m, 0.3 s
    direct = sim_for(rig, seed)
    y_direct, u_direct = p_loop(direct, reference, n, advance=True)
    with served(rig, plant=sim_for(rig, seed)) as (emulator, device):
        y_can, u_can = p_loop(device, reference, n, advance=False)
        assert device.stats["stale"] == 0
        assert wait_until(lambda: emulator.stats["syncs"] == n)  # one SYNC per command
    lsb = POSITION_LSB[layout]
    assert y_direct[-1] - y_direct[0] > 0.04  # it really moved most of the step
    # The CAN reading is the sim's reading re-quantised by the node: within half a count
    # at the start (the same state), and the two loops stay within a few counts.
    assert abs(y_can[0] - y_direct[0]) <= lsb / 2 + 1e-12
    # (measured, seeds 11..13: max 1.0..1.33 counts, rms 0.26..0.34 counts)
    assert np.max(np.abs(y_can - y_direct)) <= 2 * lsb
    assert np.max(np.abs(u_can - u_direct)) <= KP * 2 * lsb
    assert np.sqrt(np.mean((y_can - y_direct) ** 2)) <= 0.6 * lsb


@pytest.mark.parametrize("layout", ["dbc", "canopen"])
def test_free_running_reads_latest_without_blocking(layout):
    rig = can_rig(layout, "free")
    with served(rig, plant=RampPlant(x0=0.3, gain=0.2)) as (emulator, device):
        device.command(6.0)  # 1 V: 0.2 m/s
        first = device.read()
        time.sleep(0.05)
        later = device.read()
        assert later.position > first.position + 0.005  # ~10 mm in 50 ms
        assert 0.0 <= later.age < 0.03
        assert later.p1 == pytest.approx(4e5, abs=100)  # 3e5 + 1e5 * 1 V
        assert emulator.stats["sensor_frames"] >= 30
        device.command(CENTRE)


def test_only_configured_ids_are_accepted():
    rig = can_rig("dbc", "lockstep")
    with served(rig, plant=RampPlant()) as (emulator, device):
        other = can.Bus(interface="virtual", channel=rig.raw["can"]["channel"])
        try:
            # a frame that would decode as position 0 if its id were ours, and a remote frame
            other.send(can.Message(arbitration_id=0x191, data=bytes(7), is_extended_id=False))
            other.send(can.Message(arbitration_id=0x190, is_remote_frame=True, dlc=7, is_extended_id=False))
            device.command(CENTRE)
            s = device.read()
        finally:
            other.shutdown()
        assert s.position == pytest.approx(0.3, abs=POSITION_LSB["dbc"])
        assert device.stats["ignored"] >= 2


def test_lockstep_ages_count_ticks_since_the_last_fresh_frame():
    rig = can_rig("canopen", "lockstep", reply_timeout_s=0.02)
    with served(rig, plant=RampPlant()) as (emulator, device):
        assert device.read().age == 0.0
        emulator.inject(silence_after_s=0.0)
        ages = []
        for _ in range(5):
            device.command(CENTRE)
            ages.append(device.read().age)
        assert ages == pytest.approx([0.001, 0.002, 0.003, 0.004, 0.005])


def test_sample_quantisation_matches_the_layout():
    """The reading is the plant's position rounded to the node's count (independent
    arithmetic: counts = round(x / lsb))."""
    for layout in ("dbc", "canopen"):
        rig = can_rig(layout, "lockstep")
        x0 = 0.3 + 0.37 * POSITION_LSB[layout]
        with served(rig, plant=RampPlant(x0=x0)) as (_, device):
            expected = round(x0 / POSITION_LSB[layout]) * POSITION_LSB[layout]
            assert device.read().position == pytest.approx(expected, abs=1e-12)
            assert math.isclose(device.read().p2, 3e5, abs_tol=16.0)  # half a count: 10 Pa (dbc), 15.6 Pa (canopen)


@pytest.mark.parametrize("mode", ["lockstep", "free"])
def test_check_commands_nothing_but_centre(mode):
    rig = can_rig("canopen", mode)
    listener = can.Bus(interface="virtual", channel=rig.raw["can"]["channel"])
    try:
        plant = RampPlant(x0=0.3)
        with served(rig, plant=plant) as (emulator, device):
            report = check_device(device, duration_s=0.1, period_s=0.01)
        layout = make_layout(parse_can_section(rig.raw, rig.path))
        commands = []
        while (msg := listener.recv(0.01)) is not None:
            got = layout.classify(msg)
            if got is not None and got.kind == "command":
                commands.append(got.valve_v)
    finally:
        listener.shutdown()
    assert len(commands) >= 10 and commands == [pytest.approx(CENTRE)] * len(commands)
    assert plant.read().position == 0.3  # nothing moved
    assert report.position_m[1] == pytest.approx(0.3, abs=1e-5)
    assert report.valve_v == CENTRE and report.age_max_s < 0.05


def test_malformed_frames_with_our_ids_are_counted_and_skipped():
    rig = can_rig("dbc", "free")
    with served(rig, plant=RampPlant()) as (emulator, device):
        other = can.Bus(interface="virtual", channel=rig.raw["can"]["channel"])
        try:
            for _ in range(3):  # an AI_FRAME id with 2 bytes instead of 7
                other.send(can.Message(arbitration_id=0x190, data=[0xFF, 0xFF], is_extended_id=False))
            assert wait_until(lambda: device.read() is not None and device.stats["malformed"] == 3, 1.0)
        finally:
            other.shutdown()
        assert device.read().position == pytest.approx(0.3, abs=POSITION_LSB["dbc"])


def test_lockstep_step_is_exposed_for_the_loop_to_match():
    for mode, expected in (("lockstep", 0.001), ("free", None)):
        with served(can_rig("dbc", mode), plant=RampPlant()) as (_, device):
            assert device.lockstep_step_s == expected


@pytest.mark.parametrize("layout", ["dbc", "canopen"])
def test_a_second_master_on_the_rig_fails_the_device(layout):
    # two clients driving one rig (QA: both runs completed on contaminated data)
    from pservo.devices.can.device import CanDevice
    from pservo.errors import DeviceError

    rig = can_rig(layout, "free")
    with served(rig, plant=RampPlant()) as (emulator, device):
        device.command(CENTRE)
        device.read()
        assert device.stats["other_master"] == 0  # our own frames (echoed or not) are ours
        second = CanDevice(parse_can_section(rig.raw, rig.path), rig.valve, rig=rig)
        try:
            # CANopen: the second master's NMT reset communication reboots the node under the first
            expected = "another client is commanding this rig" if layout == "dbc" else "boot-up frame during the run"
            with pytest.raises(DeviceError, match=expected):
                for k in range(50):
                    second.command(CENTRE + 0.01 * (k + 1))
                    device.command(CENTRE - 0.01 * (k + 1))
                    time.sleep(0.002)
                    device.read()
        finally:
            second.close()
        assert device.stats["other_master"] >= 3 or layout == "canopen"


def test_a_client_that_finds_another_master_sends_nothing_more():
    from pservo.devices.can.device import CanDevice
    from pservo.errors import DeviceError

    rig = can_rig("dbc", "free")
    with served(rig, plant=RampPlant()) as (emulator, device):
        listener = can.Bus(interface="virtual", channel=rig.raw["can"]["channel"])
        second = CanDevice(parse_can_section(rig.raw, rig.path), rig.valve, rig=rig)
        try:
            with pytest.raises(DeviceError, match="another client"):
                for k in range(50):
                    device.command(CENTRE + 0.01)
                    time.sleep(0.002)
                    second.read()
            while listener.recv(0.0) is not None:  # what was on the bus until now
                pass
            second.close()  # would centre the valve: it must not, the first client drives
            command_id = make_layout(parse_can_section(rig.raw, rig.path)).frame_ids()["command"]
            frames = []
            while (msg := listener.recv(0.05)) is not None:
                frames.append(msg)
        finally:
            listener.shutdown()
        assert not [m for m in frames if m.arbitration_id == command_id]

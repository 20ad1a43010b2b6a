"""Each fault the emulator injects is seen by the device as the runner's safety
layer needs it (age grows -> watchdog; bus-off -> DeviceError; stuck sensor ->
the value frozen), and the node's valve ends at centre: after close, or by its
own command timeout when the master is gone."""

from __future__ import annotations

import time

import pytest

from pservo.devices.can import Faults
from pservo.errors import BadInput, DeviceError
from test_can_support import RampPlant, can_rig, no_emulator_threads_left, served, wait_until  # noqa: F401 (fixture)

CENTRE = 5.0
TS = 0.001


def ticks(device, n: int, valve_v: float = 6.0):
    """n loop ticks at a fixed valve command: the samples read."""
    out = []
    for _ in range(n):
        out.append(device.read())
        device.command(valve_v)
    return out


@pytest.mark.parametrize("layout", ["dbc", "canopen"])
def test_dropped_frames_show_as_stale_samples(layout):
    # each lost answer costs the 0.1 s reply timeout: the node's command timeout (its EMCY) must be longer
    rig = can_rig(layout, "lockstep", reply_timeout_s=0.1, command_timeout_s=1.0)
    with served(rig, plant=RampPlant(), seed=5) as (emulator, device):
        emulator.inject(drop_fraction=0.3)
        samples = ticks(device, 40) + [device.read()]  # the answers to SYNC 1..40
        dropped = emulator.stats["dropped"]
        stale = [s for s in samples if s.age > 0]
        assert 3 <= dropped <= 25  # 30 % of 40, seeded
        assert len(stale) == dropped  # one stale reading per frame not sent, no other
        for s in stale:  # ages are whole ticks since the last fresh frame
            assert s.age / TS == pytest.approx(round(s.age / TS))
    assert emulator.valve_v == CENTRE  # close sent centre


def test_all_frames_dropped_trips_the_watchdog_age():
    rig = can_rig("dbc", "lockstep", reply_timeout_s=0.01, limits={"watchdog_s": 0.005})
    with served(rig, plant=RampPlant()) as (emulator, device):
        ticks(device, 3)
        device.read()  # SYNC 3 answered before the fault
        emulator.inject(drop_fraction=1.0)
        ages = [s.age for s in ticks(device, 8)]
        # tick of the inject is answered normally; then one tick older per tick
        assert ages[1:] == pytest.approx([TS * k for k in range(1, 8)])
        assert max(ages) > rig.limits.watchdog_s
    assert emulator.valve_v == CENTRE


def test_delayed_frames_later_than_the_reply_timeout_age_the_samples():
    rig = can_rig("canopen", "lockstep", reply_timeout_s=0.01)
    with served(rig, plant=RampPlant()) as (emulator, device):
        ticks(device, 2)
        device.read()
        emulator.inject(delay_s=0.1)
        ages = [s.age for s in ticks(device, 6)]
        assert ages[1:] == pytest.approx([TS * k for k in range(1, 6)])
    assert emulator.valve_v == CENTRE


def test_small_delay_within_the_reply_timeout_is_harmless():
    rig = can_rig("dbc", "lockstep", reply_timeout_s=1.0)
    with served(rig, plant=RampPlant(), faults=Faults(delay_s=0.003)) as (emulator, device):
        samples = ticks(device, 10)
        assert all(s.age == 0.0 for s in samples)
        assert emulator.stats["delayed"] >= 10
        # the plant moves 0.2 m/s/V * 1 V * 1 ms per tick: readings follow it
        assert samples[-1].position - samples[1].position == pytest.approx(8 * 0.2 * TS, abs=2.5e-5)


@pytest.mark.parametrize("layout", ["dbc", "canopen"])
def test_stuck_sensor_freezes_the_value_but_frames_keep_coming(layout):
    rig = can_rig(layout, "lockstep")
    plant = RampPlant(gain=0.5)
    with served(rig, plant=plant, faults=Faults(stuck_after_s=0.005)) as (emulator, device):
        samples = ticks(device, 30, valve_v=7.0)
        after = [s for s in samples if s.t > 0.006]
        assert len({s.position for s in after}) == 1  # frozen
        assert all(s.age == 0.0 for s in after)  # fresh frames, stale value
        assert plant.read().position - after[0].position > 0.02  # the piston went on (1 m/s, 25 ms)
    assert emulator.valve_v == CENTRE


def test_silence_in_free_mode_ages_with_the_wall_clock():
    rig = can_rig("dbc", "free")
    with served(rig, plant=RampPlant()) as (emulator, device):
        device.command(CENTRE)
        assert device.read().age < 0.03
        emulator.inject(silence_after_s=0.0)
        assert wait_until(lambda: device.read().age > rig.limits.watchdog_s, 2.0)
        assert emulator.stats["heartbeats"] >= 1  # the node itself is alive
    assert emulator.valve_v == CENTRE


@pytest.mark.parametrize("layout", ["dbc", "canopen"])
def test_bus_off_raises_device_error_and_the_node_centres_by_timeout(layout):
    rig = can_rig(layout, "lockstep", reply_timeout_s=0.02, command_timeout_s=0.2)
    with served(rig, plant=RampPlant(), faults=Faults(bus_off_after_s=0.01)) as (emulator, device):
        with pytest.raises(DeviceError, match="bus-off|EMCY 0x8120"):  # CANopen: the node's EMCY comes first
            ticks(device, 50, valve_v=6.5)
        assert emulator.bus_off
        assert emulator.valve_v == 6.5  # the node holds its output for now ...
        device.close()  # no second error: the failure is already reported
        assert wait_until(lambda: emulator.valve_v == CENTRE, 1.0)  # ... until its command timeout
        assert emulator.stats["command_timeouts"] == 1


def test_lost_master_command_timeout_centres_the_valve_free_mode():
    rig = can_rig("canopen", "free", command_timeout_s=0.05)
    with served(rig, plant=RampPlant()) as (emulator, device):
        device.command(8.0)
        # (not "the valve is at 8 V now": a test thread starved for 50 ms on a busy host would miss it)
        assert wait_until(lambda: emulator.stats["commands"] >= 1, 1.0)
        # the master stops commanding (a hung loop): the node centres by itself, once
        assert wait_until(lambda: emulator.stats["command_timeouts"] == 1, 1.0)
        assert emulator.valve_v == CENTRE


def test_close_centres_the_valve_at_once():
    for mode in ("lockstep", "free"):
        rig = can_rig("dbc", mode, command_timeout_s=10.0)  # not the timeout: the close
        with served(rig, plant=RampPlant()) as (emulator, device):
            device.command(9.0)
            device.read()
            assert wait_until(lambda: emulator.valve_v == pytest.approx(9.0, abs=1e-3), 1.0)
            device.close()
            assert wait_until(lambda: emulator.valve_v == CENTRE, 1.0)
            assert emulator.stats["command_timeouts"] == 0


@pytest.mark.parametrize(
    "faults",
    [dict(drop_fraction=1.5), dict(drop_fraction=-0.1), dict(delay_s=-1.0), dict(stuck_after_s=float("nan")), dict(bus_off_after_s=-2)],
)
def test_bad_faults_are_bad_input(faults):
    with pytest.raises(BadInput):
        Faults(**faults)


def test_bus_off_in_free_mode_raises_at_the_next_read():
    rig = can_rig("canopen", "free")
    with served(rig, plant=RampPlant()) as (emulator, device):
        device.command(CENTRE)
        device.read()
        emulator.inject(bus_off_after_s=0.0)
        assert wait_until(lambda: emulator.bus_off, 1.0)
        with pytest.raises(DeviceError, match="bus-off|EMCY 0x8120"):
            for _ in range(100):
                device.read()
                time.sleep(0.002)
        with pytest.raises(DeviceError, match="bus-off|EMCY 0x8120"):
            device.command(6.0)  # refused: the bus failed, only centre is still tried
    assert emulator.valve_v == CENTRE


def test_open_retries_the_start_request_past_dropped_answers():
    rig = can_rig("dbc", "lockstep", open_timeout_s=2.0)
    # seed 3: numpy's first draws are 0.086, 0.237, 0.801: two answers dropped, the third sent
    with served(rig, plant=RampPlant(), faults=Faults(drop_fraction=0.5), seed=3) as (emulator, device):
        assert emulator.stats["starts"] >= 3 and emulator.stats["dropped"] >= 2
        assert device.read().position == pytest.approx(0.3, abs=2e-5)


def test_open_fails_with_one_line_when_every_answer_is_dropped():
    rig = can_rig("canopen", "lockstep", open_timeout_s=0.15)
    with pytest.raises(DeviceError, match="no sensor frame"):
        with served(rig, plant=RampPlant(), faults=Faults(drop_fraction=1.0)):
            pass

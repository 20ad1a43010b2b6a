"""Helpers for the CAN tests (rigs on private virtual buses, a test-double plant),
and the checks of the test double itself against its analytic solution."""

from __future__ import annotations

import copy
import math
import threading
import time
import uuid
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import pytest

from pservo.devices.base import Device, Sample
from pservo.devices.can import CanDevice, Emulator, Faults, parse_can_section
from pservo.paths import calibration
from pservo.store.rigfile import load_rig


def can_rig(layout: str = "dbc", mode: str = "lockstep", *, limits: dict | None = None, sim: dict | None = None, **can):
    """The shipped CAN rig of ``layout`` on a private in-process ``virtual`` bus."""
    rig = load_rig(calibration(f"laski/rig-can-{'dbc' if layout == 'dbc' else 'canopen'}.toml"))
    raw = copy.deepcopy(rig.raw)
    raw["can"].update({"interface": "virtual", "channel": f"test-{uuid.uuid4().hex}", "mode": mode, **can})
    if sim is not None:
        raw["sim"] = {**raw.get("sim", {}), **sim}
    new_limits = replace(rig.limits, **(limits or {}))
    return replace(rig, raw=raw, limits=new_limits)


class RampPlant(Device):
    """Test double: an integrating plant x' = gain (u - centre) (m/s), exact for a
    held command, with pressures p1 = 3e5 + 1e5 (u - centre), p2 = 3e5 (Pa)."""

    kind = "ramp"
    virtual_clock = True

    def __init__(self, x0: float = 0.3, gain: float = 0.2):
        super().__init__()
        self.x, self.time, self.gain = x0, 0.0, gain

    def _read(self) -> Sample:
        du = self.last_command_v - self.valve.centre_v
        return Sample(t=self.time, position=self.x, p1=3e5 + 1e5 * du, p2=3e5)

    def _write(self, valve_v: float) -> None:
        pass

    def _advance(self, dt_s: float) -> None:
        self.x += self.gain * (self.last_command_v - self.valve.centre_v) * dt_s
        self.time += dt_s


@contextmanager
def served(rig, plant: Device | None = None, faults: Faults | None = None, seed: int = 1):
    """An emulator thread serving ``plant`` on the rig's bus and a device talking
    to it; both closed and joined afterwards, whatever happens."""
    emulator = Emulator(rig, plant=plant, faults=faults, seed=seed).start()
    device = None
    try:
        device = CanDevice(parse_can_section(rig.raw, rig.path), rig.valve, rig=rig)
        yield emulator, device
    finally:
        if device is not None:
            device.close()
        emulator.stop()
        if emulator.error is not None:
            raise emulator.error


@pytest.fixture(autouse=True)
def no_emulator_threads_left():
    """Every test that starts an emulator thread must have joined it by its end.
    (Autouse here; the CAN test modules import it to apply it to theirs.)"""
    yield
    alive = [t.name for t in threading.enumerate() if t.name == "pservo-emulator"]
    assert not alive, f"emulator threads still running: {alive}"


def wait_until(predicate, timeout_s: float = 2.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.002)
    return predicate()


def test_ramp_plant_is_exact_for_a_held_command():
    plant = RampPlant(x0=0.3, gain=0.2)
    plant.command(6.0)
    for _ in range(100):
        plant.advance(0.001)
    assert plant.read().position == pytest.approx(0.3 + 0.2 * 1.0 * 0.1, abs=1e-12)
    assert plant.read().p1 == pytest.approx(4e5)


def test_can_rig_is_private_and_virtual():
    a, b = can_rig(), can_rig("canopen", "free")
    assert a.raw["can"]["interface"] == "virtual" and a.raw["can"]["channel"] != b.raw["can"]["channel"]
    assert parse_can_section(b.raw, b.path).mode == "free"
    assert Path(parse_can_section(b.raw, b.path).canopen["eds"]).is_file()
    assert math.isclose(a.limits.watchdog_s, 0.05)

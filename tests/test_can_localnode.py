"""pservo's CAN client against a node nobody here wrote: the ``canopen`` library's
``LocalNode`` (its SDO server, NMT slave, heartbeat producer and EMCY producer)
built from the shipped EDS, with a small bridge standing in for the node's
firmware: it moves 0x6401 (inputs) and 0x6411 (output) to and from the
simulated rig, sends the TPDO per the node's own 0x1A00 mapping and event timer,
and does what canopen's NmtSlave leaves to the application (the boot-up frame
after an NMT reset)."""

from __future__ import annotations

import copy
import math
import threading
import time
from dataclasses import replace

import pytest

canopen = pytest.importorskip("canopen")

from pservo.devices.can import open_can_device, parse_can_section  # noqa: E402
from pservo.devices.can.emulator import default_plant  # noqa: E402
from pservo.devices.check import check_device  # noqa: E402
from pservo.errors import DeviceError  # noqa: E402
from pservo.store.runfile import open_run  # noqa: E402
from test_can_runs import track  # noqa: E402
from test_can_support import can_rig, wait_until  # noqa: E402

NODE = 5


class LocalNodeBridge:
    """canopen.LocalNode on the rig's virtual bus, bridged to a plant (the sim)."""

    def __init__(self, rig, plant):
        self.rig, self.plant = rig, plant
        self.config = parse_can_section(rig.raw, rig.path)
        self.ts = self.config.sample_time_s
        self.network = canopen.Network()
        self.network.connect(interface="virtual", channel=rig.raw["can"]["channel"])
        self.node = canopen.LocalNode(NODE, str(self.config.canopen["eds"]))
        self.network.add_node(self.node)  # subscribes its SDO server and NMT slave first
        self.network.subscribe(0x000, self._on_nmt)
        self.network.subscribe(0x080, self._on_sync)
        self.network.subscribe(0x200 + NODE, self._on_rpdo)
        self.silent = threading.Event()
        self._stop = threading.Event()
        self._sync_echo = 0
        self.tpdos = 0
        self.valve_v = rig.valve.centre_v
        plant.command(self.valve_v)
        self._thread = threading.Thread(target=self._run, name="localnode-bridge", daemon=True)
        # power-on: boot-up, PRE-OPERATIONAL (this also starts canopen's heartbeat from 0x1017)
        self.node.nmt.send_command(0x82)
        self.node.nmt.send_command(0x80)
        self._thread.start()

    # the node's application ---------------------------------------------------
    def _od(self, index, sub):
        return self.node.object_dictionary[index][sub] if sub or not isinstance(
            self.node.object_dictionary[index], canopen.objectdictionary.ODVariable) else self.node.object_dictionary[index]

    def _value(self, index, sub):
        return self._od(index, sub).decode_raw(self.node.get_data(index, sub))

    def _on_nmt(self, can_id, data, timestamp):
        if len(data) >= 2 and data[1] in (0, NODE) and data[0] in (0x81, 0x82) and not self.silent.is_set():
            self.node.nmt.send_command(data[0])  # the boot-up frame canopen's NmtSlave does not send itself
            self.node.nmt.send_command(0x80)
        if self.node.nmt.state != "OPERATIONAL":
            self._set_valve(self.rig.valve.centre_v)

    def _on_sync(self, can_id, data, timestamp):
        self._sync_echo = data[0] if data else 0

    def _on_rpdo(self, can_id, data, timestamp):
        if self.node.nmt.state != "OPERATIONAL" or self.silent.is_set():
            return
        offset = 0
        for sub in range(1, self._value(0x1600, 0) + 1):
            entry = self._value(0x1600, sub)
            index, subindex, size = entry >> 16, (entry >> 8) & 0xFF, (entry & 0xFF) // 8
            self.node.set_data(index, subindex, bytes(data[offset : offset + size]))
            offset += size
        spec = self.config.signals["valve"]
        self._set_valve(spec.scaling.to_physical(self._value(spec.index, spec.subindex)))

    def _set_valve(self, volts):
        self.valve_v = volts
        self.plant.command(volts)

    def _tpdo(self) -> bytes:
        sample = self.plant.read()
        for quantity in ("position", "p1", "p2"):
            spec = self.config.signals[quantity]
            count = round(spec.scaling.to_node(getattr(sample, quantity)))
            self.node.set_data(spec.index, spec.subindex, self._od(spec.index, spec.subindex).encode_raw(count))
        self.node.set_data(0x2001, 0, bytes([self._sync_echo]))
        out = b""
        for sub in range(1, self._value(0x1A00, 0) + 1):
            entry = self._value(0x1A00, sub)
            out += self.node.get_data(entry >> 16, (entry >> 8) & 0xFF)
        return out

    def _run(self):
        next_t = time.monotonic()
        while not self._stop.is_set():
            next_t += self.ts
            self.plant.advance(self.ts)
            operational = self.node.nmt.state == "OPERATIONAL"
            if operational and not self.silent.is_set() and self._value(0x1800, 2) >= 0xFE and self._value(0x6423, 0):
                self.network.send_message(0x180 + NODE, self._tpdo())
                self.tpdos += 1
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.1:
                next_t = time.monotonic()

    def go_silent(self):
        """The node dies: no TPDO, no heartbeat, no answers."""
        self.silent.set()
        self.node.nmt.stop_heartbeat()

    def close(self):
        self._stop.set()
        self._thread.join(10)
        self.node.nmt.stop_heartbeat()
        self.network.disconnect()


def localnode_rig(**limits):
    rig = can_rig("canopen", "free", limits={"watchdog_s": 0.5, **limits})  # a Python thread as firmware, on a loaded host
    raw = copy.deepcopy(rig.raw)
    raw["can"]["max_delay_s"] = 0.5
    return replace(rig, raw=raw)


@pytest.fixture
def bridge():
    rig = localnode_rig()
    plant = default_plant(rig, seed=2)
    plant.advance(0.001)  # the sim's compiled kernel loaded before the node serves
    b = LocalNodeBridge(rig, plant)
    try:
        yield rig, b
    finally:
        b.close()


def test_pservo_connects_to_canopen_localnode_and_checks(bridge):
    rig, b = bridge
    device = open_can_device(rig)
    try:
        info = device.describe()["node"]
        assert info["profile"] == 401 and info["device_type"] == "0x000c0191"
        assert info["device_name"] == "Analog I/O node" and info["software_version"] == "pservo emulated node 2"
        # configured by SDO in LocalNode's own data store
        assert b._value(0x1800, 2) == 0xFF and b._value(0x1800, 5) == 1 and b._value(0x6423, 0) is True
        assert b._value(0x6443, 1) == 1 and b._value(0x6444, 1) == 16000 and b._value(0x1017, 0) == 100
        assert b.node.nmt.state == "OPERATIONAL"
        report = check_device(device, duration_s=0.3)
        assert report.position_m[1] == pytest.approx(0.3, abs=1e-3)  # the sim's start
        assert report.p1_pa == pytest.approx(b.plant.read().p1, rel=0.05)
        assert report.link["node_state"] == "operational"
    finally:
        device.close()
    assert wait_until(lambda: b.node.nmt.state == "PRE-OPERATIONAL", 2.0)  # released by the master


def test_short_track_against_localnode(bridge, tmp_path):
    rig, b = bridge
    device = open_can_device(rig)
    try:
        result = track(tmp_path, device, duration=0.4, offset=0.3)
    finally:
        device.close()
    assert result.status == "complete", result.reason
    record = open_run(result.path)
    pos = record.signals["position"]
    assert pos[-1] == pytest.approx(0.35, abs=0.02)  # the 5 cm step, P loop: mostly there after 0.4 s
    assert b.tpdos > 300
    assert record.attrs["device"] if "device" in record.attrs else True


def test_pservo_fails_cleanly_when_the_localnode_goes_silent(bridge, tmp_path):
    rig, b = bridge
    device = open_can_device(rig)
    try:
        stopper = threading.Timer(0.3, b.go_silent)
        stopper.start()
        result = track(tmp_path, device, duration=3.0, offset=0.3)
        stopper.join()
    finally:
        device.close()
    assert result.status == "failed"
    # frozen values under a moving command (the stuck-sensor check), no fresh frame (the watchdog)
    # or no heartbeat: whichever trips first; within a second of the silence either way
    assert any(w in result.reason for w in ("watchdog", "heartbeat lost", "stuck sensor")), result.reason
    assert result.summary["duration_s"] < 0.3 + 1.0
    record = open_run(result.path)
    assert record.attrs["status"] == "failed"
    assert record.signals["valve"][-1] == rig.valve.centre_v


def test_localnode_emcy_fails_the_device_with_its_decoded_reason(bridge):
    rig, b = bridge
    device = open_can_device(rig)
    try:
        b.node.emcy.send(0x8130, 0x11)  # canopen's EMCY producer: heartbeat error
        with pytest.raises(DeviceError, match=r"EMCY 0x8130 \(life guard or heartbeat error\), error register 0x11"):
            end = time.monotonic() + 3.0
            while time.monotonic() < end:
                device.command(rig.valve.centre_v)
                device.read()
                time.sleep(0.005)
    finally:
        device.close()
    assert math.isfinite(b.valve_v)

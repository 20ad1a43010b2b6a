"""Bad CAN rig files, layouts and interfaces: one-line BadInput (exit 2) or
DeviceError (exit 1), and the valve never commanded off centre. Frame bytes of
both layouts checked against hand-packed references (struct), not the code."""

from __future__ import annotations

import copy
import os
import struct
from dataclasses import replace

import can
import pytest

from pservo.devices.can import open_can_device, parse_can_section
from pservo.devices.can.layout import make_layout
from pservo.errors import BadInput, DeviceError
from pservo.paths import calibration, calibrations_dir
from pservo.store.rigfile import load_rig
from test_can_support import can_rig, no_emulator_threads_left  # noqa: F401 (fixture)


def with_can(rig, **changes):
    raw = copy.deepcopy(rig.raw)
    for key, value in changes.items():
        if value is None:
            raw["can"].pop(key, None)
        else:
            raw["can"][key] = value
    return replace(rig, raw=raw)


def layout_of(rig):
    return make_layout(parse_can_section(rig.raw, rig.path))


def one_line(exc) -> str:
    text = str(exc.value)
    assert "\n" not in text and text
    return text


# the [can] section ---------------------------------------------------------
@pytest.mark.parametrize(
    "changes, words",
    [
        (dict(layout="j1939"), "layout"),
        (dict(mode="sometimes"), "mode"),
        (dict(bitrate="fast"), "bitrate"),
        (dict(sample_time_s=0), "sample_time_s"),
        (dict(heartbeat_period_s=-1.0), "heartbeat_period_s"),
        (dict(colour="red"), "unknown key"),
        (dict(interface=""), "interface"),
        (dict(bus_options={"channel": "x"}), "bus_options"),
        (dict(signals={"valve": {"signal": "AO1_Voltage"}}), "position"),
        (dict(signals={"valve": {"signal": "AO1_Voltage", "gain": 0}, "position": {"signal": "AI1_Voltage"}}), "gain"),
        (dict(signals={"valve": {"index": 0x6411}, "position": {"signal": "AI1_Voltage"}}), "unknown key"),
        (dict(signals={"valve": {"signal": "A"}, "position": {"signal": "B"}, "force": {"signal": "C"}}), "force"),
        (dict(dbc={"command_message": "VALVE_CMD"}), "file"),
    ],
)
def test_bad_can_sections_name_the_problem(changes, words):
    rig = with_can(can_rig("dbc"), **changes)
    with pytest.raises(BadInput) as exc:
        make_layout(parse_can_section(rig.raw, rig.path))
    assert words in one_line(exc)


def test_missing_can_section_and_wrong_kind():
    rig = can_rig("dbc")
    raw = {k: v for k, v in rig.raw.items() if k != "can"}
    with pytest.raises(BadInput, match=r"\[can\]"):
        parse_can_section(raw, rig.path)
    sim_rig = load_rig(calibration("laski/rig-sim.toml"))
    with pytest.raises(BadInput, match="not a CAN one"):
        open_can_device(sim_rig)


def test_canopen_node_id_and_unmapped_object():
    rig = can_rig("canopen")
    for node_id in (0, 128, "5"):
        bad = with_can(rig, canopen={**rig.raw["can"]["canopen"], "node_id": node_id})
        with pytest.raises(BadInput, match="node_id"):
            parse_can_section(bad.raw, bad.path)
    signals = copy.deepcopy(rig.raw["can"]["signals"])
    signals["p2"] = {"index": 0x6401, "subindex": 4, "gain": 1.0}
    bad = with_can(rig, signals=signals)
    with pytest.raises(BadInput, match="not mapped in the TPDO") as exc:
        make_layout(parse_can_section(bad.raw, bad.path))
    one_line(exc)


# DBC and EDS files -------------------------------------------------------------
def test_dbc_missing_malformed_or_without_the_signals(tmp_path):
    rig = can_rig("dbc")
    dbc = dict(rig.raw["can"]["dbc"])
    for path, words in ((tmp_path / "none.dbc", "not found"), (tmp_path / "bad.dbc", "could not be read")):
        if words != "not found":
            path.write_text('VERSION ""\nBO_ 528 VALVE_CMD: 3 MASTER\n SG_ AO1 : 0|16@1+ (oops) [0|10] "V" AIO\n')
        bad = with_can(rig, dbc={**dbc, "file": str(path)})
        with pytest.raises(BadInput, match=words) as exc:
            make_layout(parse_can_section(bad.raw, bad.path))
        one_line(exc)
    signals = copy.deepcopy(rig.raw["can"]["signals"])
    signals["position"]["signal"] = "AI9_Voltage"
    with pytest.raises(BadInput, match="AI_FRAME has no signal 'AI9_Voltage'"):
        make_layout(parse_can_section(with_can(rig, signals=signals).raw, rig.path))
    with pytest.raises(BadInput, match="no message 'SPEED'"):
        make_layout(parse_can_section(with_can(rig, dbc={**dbc, "sensor_message": "SPEED"}).raw, rig.path))


def test_lockstep_needs_sync_and_counter_but_free_does_not(tmp_path):
    text = calibration("can/analog-io-node.dbc").read_text()
    no_sync = text.replace('BO_ 128 SYNC: 1 MASTER\n SG_ Counter : 0|8@1+ (1,0) [0|255] "" AIO\n', "")
    no_sync = "\n".join(line for line in no_sync.splitlines() if "BO_ 128" not in line)
    path = tmp_path / "no-sync.dbc"
    path.write_text(no_sync)
    for mode, fails in (("lockstep", True), ("free", False)):
        rig = can_rig("dbc", mode)
        rig = with_can(rig, dbc={**rig.raw["can"]["dbc"], "file": str(path)})
        config = parse_can_section(rig.raw, rig.path)
        if fails:
            with pytest.raises(BadInput, match="no message 'SYNC'"):
                make_layout(config)
        else:
            assert not make_layout(config).has_sync


def test_missing_eds():
    rig = can_rig("canopen")
    bad = with_can(rig, canopen={**rig.raw["can"]["canopen"], "eds": "/nonexistent/node.eds"})
    with pytest.raises(BadInput, match="EDS file .* not found"):
        make_layout(parse_can_section(bad.raw, bad.path))


# interfaces ------------------------------------------------------------------------
def test_unknown_interface_is_bad_input_and_unopenable_is_device_error():
    with pytest.raises(BadInput, match="no interface 'nosuchbus'") as exc:
        open_can_device(with_can(can_rig("dbc"), interface="nosuchbus"))
    one_line(exc)
    with pytest.raises(DeviceError, match="cannot be opened") as exc:
        open_can_device(with_can(can_rig("dbc"), interface="socketcan", channel="nonexistent-can9"))
    one_line(exc)


@pytest.mark.parametrize("layout", ["dbc", "canopen"])
def test_silent_node_is_device_error_and_only_centre_was_sent(layout):
    rig = with_can(can_rig(layout, "lockstep"), open_timeout_s=0.2)
    listener = can.Bus(interface="virtual", channel=rig.raw["can"]["channel"])
    try:
        with pytest.raises(DeviceError, match="no sensor frame .*within 0.2 s") as exc:
            open_can_device(rig)
        one_line(exc)
        layout_ = make_layout(parse_can_section(rig.raw, rig.path))
        sent = []
        while (msg := listener.recv(0.05)) is not None:
            sent.append(layout_.classify(msg))
    finally:
        listener.shutdown()
    kinds = [r.kind for r in sent]
    if layout == "dbc":
        assert kinds.count("start") >= 2  # asked again while waiting
    else:  # a CANopen master first resets the node's communication (NMT 0x82) and waits for its boot-up
        assert [r.counter for r in sent if r.kind == "start"][0] == 0x82
    commands = [r.valve_v for r in sent if r.kind == "command"]
    assert commands == [pytest.approx(5.0)]  # the valve was never left off centre


# frame bytes -------------------------------------------------------------------------
def test_dbc_frames_match_hand_packed_bytes():
    layout = layout_of(can_rig("dbc"))
    # AI1 = 0.3 m / 0.06 m/V = 5 V = 25000 counts of 0.2 mV; AI2 = (4e5 - 101300) Pa / 1e5 Pa/V = 2.987 V
    msg = layout.sensor_frame({"position": 0.3, "p1": 4e5, "p2": 101300.0}, counter=9)
    assert msg.arbitration_id == 0x190
    assert bytes(msg.data) == struct.pack("<HHHB", 25000, 14935, 0, 9)
    cmd = layout.command_frame(7.5, counter=3)  # 7.5 V = 37500 counts
    assert cmd.arbitration_id == 0x210 and bytes(cmd.data) == struct.pack("<HB", 37500, 3)
    assert layout.classify(cmd).valve_v == pytest.approx(7.5)
    # out of range is clamped to the DBC range (0..10 V), never wrapped
    assert bytes(layout.command_frame(12.0).data)[:2] == struct.pack("<H", 50000)
    assert bytes(layout.sync_frame(200).data) == bytes([200])


def test_canopen_frames_match_hand_packed_bytes():
    layout = layout_of(can_rig("canopen"))
    # CiA 401 counts: 0.3 m / 18.75 um = 16000; (4e5 - 101300) / 31.25 = 9558.4 -> 9558
    msg = layout.sensor_frame({"position": 0.3, "p1": 4e5, "p2": 101300.0}, counter=7)
    assert msg.arbitration_id == 0x180 + 5
    assert bytes(msg.data) == struct.pack("<hhhB", 16000, 9558, 0, 7)
    cmd = layout.command_frame(2.5)  # 2.5 V / 0.3125 mV = 8000
    assert cmd.arbitration_id == 0x200 + 5 and bytes(cmd.data) == struct.pack("<h", 8000)
    start = layout.start_frame()  # NMT start node 5 (CiA 301)
    assert start.arbitration_id == 0 and bytes(start.data) == bytes([0x01, 5])
    assert layout.sync_frame(1).arbitration_id == 0x80
    hb = can.Message(arbitration_id=0x705, data=[0x05], is_extended_id=False)
    assert layout.classify(hb).state == 5
    # an INTEGER16 never wraps: far out of range saturates at 32767
    assert struct.unpack("<h", bytes(layout.sensor_frame({"position": 5.0}).data)[:2])[0] == 32767


def test_malformed_frame_with_our_id_is_counted_not_fatal():
    layout = layout_of(can_rig("canopen"))
    short = can.Message(arbitration_id=0x185, data=[1, 2], is_extended_id=False)
    assert layout.classify(short).kind == "malformed"
    assert layout.classify(can.Message(arbitration_id=0x123, data=[1], is_extended_id=False)) is None


def test_dbc_range_wider_than_its_bits_never_wraps(tmp_path):
    text = calibration("can/analog-io-node.dbc").read_text()
    # claim 0..20 V on the 16-bit, 0.2 mV signal: only 0..13.107 V fit in its bits
    path = tmp_path / "wide.dbc"
    path.write_text(text.replace('AO1_Voltage : 0|16@1+ (0.0002,0) [0|10]', 'AO1_Voltage : 0|16@1+ (0.0002,0) [0|20]'))
    rig = can_rig("dbc")
    rig = with_can(rig, dbc={**rig.raw["can"]["dbc"], "file": str(path)})
    layout = layout_of(rig)
    assert bytes(layout.command_frame(15.0).data)[:2] == struct.pack("<H", 65535)


def test_shipped_eds_is_a_cia401_node_consistent_with_its_rig():
    import canopen

    rig = can_rig("canopen")
    od = canopen.objectdictionary.import_od(str(calibrations_dir() / "can" / "analog-io-node.eds"), 5)
    assert od[0x1000].default & 0xFFFF == 401  # device profile number (CiA 301 object 0x1000)
    assert od[0x1000].default >> 16 & 0b1100 == 0b1100  # analogue inputs and outputs (CiA 401)
    valve_gain = rig.raw["can"]["signals"]["valve"]["gain"]
    # the output's error value (what the node puts out when the master is lost) is the valve centre
    assert od[0x6444][1].default * valve_gain == pytest.approx(rig.valve.centre_v)
    assert od[0x6443][1].default == 1  # error mode: go to the error value
    assert od[0x1800][1].default == 0x185 and od[0x1400][1].default == 0x205  # $NODEID + 0x180 / 0x200
    assert od[0x1017].default == round(rig.raw["can"]["heartbeat_period_s"] * 1000)  # ms


def test_dbc_extended_frame_ids_are_sent_as_extended(tmp_path):
    text = calibration("can/analog-io-node.dbc").read_text()
    # DBC marks a 29-bit id by setting bit 31 of the id: 0x80000210 = extended 0x210
    path = tmp_path / "ext.dbc"
    path.write_text(text.replace("BO_ 528 VALVE_CMD", f"BO_ {0x80000210} VALVE_CMD"))
    rig = can_rig("dbc")
    layout = layout_of(with_can(rig, dbc={**rig.raw["can"]["dbc"], "file": str(path)}))
    cmd = layout.command_frame(5.0)
    assert cmd.arbitration_id == 0x210 and cmd.is_extended_id
    assert not layout.sensor_frame({"position": 0.3}).is_extended_id


def test_same_number_in_the_other_id_format_is_not_ours():
    layout = layout_of(can_rig("dbc"))
    standard = layout.command_frame(6.0)
    extended = can.Message(arbitration_id=standard.arbitration_id, data=standard.data, is_extended_id=True)
    assert layout.classify(standard).kind == "command"
    assert layout.classify(extended) is None


def test_udp_multicast_buses_on_one_port_hear_only_their_own_group():
    """Linux delivers every group joined on a port to each socket bound to it unless
    IP_MULTICAST_ALL is off; open_bus turns it off, so channels separate rigs."""
    from pservo.devices.can import open_bus

    port = 40000 + os.getpid() % 10000
    configs = [parse_can_section(with_can(can_rig("dbc"), interface="udp_multicast", channel=f"239.77.{os.getpid() % 250}.{k}",
                                          bus_options={"port": port}).raw, None) for k in (1, 2)]
    a, b = (open_bus(c) for c in configs)
    try:
        b.send(can.Message(arbitration_id=0x123, data=[1], is_extended_id=False))
        assert a.recv(0.3) is None  # another group on the same port
        other = open_bus(configs[0])
        try:
            other.send(can.Message(arbitration_id=0x124, data=[2], is_extended_id=False))
            got = a.recv(1.0)
            assert got is not None and got.arbitration_id == 0x124  # its own group still works
        finally:
            other.shutdown()
    finally:
        a.shutdown()
        b.shutdown()


def test_a_node_in_another_layout_is_named_as_such():
    # the emulator serves the DBC rig; the device is given the CANopen rig on the same bus
    from pservo.devices.can.emulator import Emulator

    served = can_rig("dbc", "free")
    # a node not started sends only its heartbeat (NODE_STATUS, every 0.1 s): 0.5 s hears a few
    other = with_can(can_rig("canopen", "free"), channel=served.raw["can"]["channel"], open_timeout_s=0.5)
    from tests.test_can_support import RampPlant

    emulator = Emulator(served, plant=RampPlant(), seed=1).start()
    try:
        with pytest.raises(DeviceError, match="frames arrive .* (none is a sensor frame of this rig's layout|no boot-up)") as exc:
            open_can_device(other)
        one_line(exc)
    finally:
        emulator.stop()

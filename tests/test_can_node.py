"""The emulated node is as strict as a CiA 301/401 node: NMT states, boot-up,
SDO (expedited, segmented, aborts), EMCY with 0x1001/0x1003; and the client's
start-up sequence. Frames are checked byte by byte against CiA 301 (hand-packed
here), and the SDO server against the third-party ``canopen`` library as master."""

from __future__ import annotations

import copy
import struct
import time
from dataclasses import replace

import can
import pytest

from pservo.devices.can import CanDevice, Emulator, Faults, parse_can_section
from pservo.errors import DeviceError
from test_can_support import RampPlant, can_rig, no_emulator_threads_left, served, wait_until  # noqa: F401 (fixture)

NODE = 5
TPDO, RPDO, HB, EMCY, SDO_TX, SDO_RX = 0x185, 0x205, 0x705, 0x85, 0x585, 0x605


class Master:
    """A bare master on the rig's virtual bus: frames in, frames out."""

    def __init__(self, rig):
        self.bus = can.Bus(interface="virtual", channel=rig.raw["can"]["channel"])
        self.frames: list[can.Message] = []

    def send(self, arbitration_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))

    def collect(self, seconds: float) -> list[can.Message]:
        end = time.monotonic() + seconds
        out = []
        while (left := end - time.monotonic()) > 0:
            msg = self.bus.recv(left)
            if msg is not None:
                out.append(msg)
        self.frames += out
        return out

    def wait_for(self, arbitration_id: int, timeout: float = 2.0, first_byte: int | None = None) -> can.Message | None:
        end = time.monotonic() + timeout
        while (left := end - time.monotonic()) > 0:
            msg = self.bus.recv(left)
            if msg is None:
                continue
            self.frames.append(msg)
            if msg.arbitration_id == arbitration_id and (first_byte is None or (msg.data and msg.data[0] == first_byte)):
                return msg
        return None

    def sdo(self, request: bytes, timeout: float = 2.0) -> bytes:
        self.send(SDO_RX, request)
        msg = self.wait_for(SDO_TX, timeout)
        assert msg is not None, f"no SDO answer to {request.hex()}"
        return bytes(msg.data)

    def close(self):
        self.bus.shutdown()


def upload(index: int, sub: int) -> bytes:
    return struct.pack("<BHB", 0x40, index, sub) + bytes(4)


def abort_code(reply: bytes) -> int:
    assert reply[0] == 0x80, reply.hex()
    return struct.unpack_from("<I", reply, 4)[0]


@pytest.fixture
def node():
    rig = can_rig("canopen", "free")
    master = Master(rig)
    emulator = Emulator(rig, plant=RampPlant(), seed=1)
    emulator.start()
    try:
        yield rig, emulator, master
    finally:
        master.close()
        emulator.stop()
        if emulator.error is not None:
            raise emulator.error


# NMT -------------------------------------------------------------------------------------
def test_boot_up_then_pre_operational_without_pdos_until_started(node):
    rig, emulator, master = node
    boot = master.wait_for(HB)
    assert boot is not None and bytes(boot.data) == b"\x00"  # CiA 301: boot-up = 0x700 + id, one byte 0
    frames = master.collect(0.3)
    assert not [m for m in frames if m.arbitration_id == TPDO]  # no PDO in PRE-OPERATIONAL
    assert {bytes(m.data) for m in frames if m.arbitration_id == HB} == {b"\x7f"}  # heartbeat says 127
    master.send(RPDO, struct.pack("<h", 25600))  # 8 V: an RPDO in PRE-OPERATIONAL is not processed
    master.collect(0.05)
    assert emulator.valve_v == 5.0
    master.send(0x000, bytes([0x01, NODE]))  # NMT start node 5
    frames = master.collect(0.3)
    # the answer to the start only: 0x6423 (analogue input interrupts) is FALSE by default
    assert len([m for m in frames if m.arbitration_id == TPDO]) == 1
    assert bytes([5]) in {bytes(m.data) for m in frames if m.arbitration_id == HB}
    assert master.sdo(struct.pack("<BHBB", 0x2F, 0x6423, 0, 1) + bytes(3))[0] == 0x60  # enable them
    frames = master.collect(0.3)
    assert len([m for m in frames if m.arbitration_id == TPDO]) > 30  # now every event-timer period (1 ms)


def test_stop_pre_operational_and_resets_are_honoured(node):
    rig, emulator, master = node
    master.wait_for(HB)
    master.send(0x000, bytes([0x01, 0]))  # start, to all nodes
    assert master.wait_for(TPDO) is not None
    master.send(RPDO, struct.pack("<h", 22400))  # 7 V
    assert wait_until(lambda: emulator.valve_v == pytest.approx(7.0, abs=1e-3))
    master.send(0x000, bytes([0x02, NODE]))  # stop
    assert wait_until(lambda: emulator.state == 4)
    assert emulator.valve_v == pytest.approx(5.0, abs=1e-3)  # output error mode 1: the error value, centre
    frames = master.collect(0.25)
    assert not [m for m in frames if m.arbitration_id == TPDO]
    assert {bytes(m.data) for m in frames if m.arbitration_id == HB} == {b"\x04"}
    master.send(SDO_RX, upload(0x1000, 0))  # no SDO in STOPPED
    assert master.wait_for(SDO_TX, 0.2) is None
    master.send(0x000, bytes([0x80, NODE]))  # enter pre-operational: SDO again, still no PDO
    assert master.sdo(upload(0x1000, 0))[0] == 0x43
    # an SDO write, then reset communication: 0x1017 (communication area) goes back to its default
    assert master.sdo(struct.pack("<BHBH", 0x2B, 0x1017, 0, 250) + bytes(2))[0] == 0x60
    master.send(0x000, bytes([0x82, NODE]))
    boot = master.wait_for(HB, first_byte=0)
    assert boot is not None and bytes(boot.data) == b"\x00"
    assert master.sdo(upload(0x1017, 0))[4:6] == struct.pack("<H", 100)
    master.send(0x000, bytes([0x81, NODE]))  # reset node: boot-up again
    assert master.wait_for(HB, first_byte=0) is not None
    assert emulator.state == 127
    master.send(0x000, bytes([0x01, 7]))  # start for another node id: not ours
    master.collect(0.05)
    assert emulator.state == 127


# SDO -------------------------------------------------------------------------------------
def test_sdo_expedited_segmented_and_aborts(node):
    rig, emulator, master = node
    master.wait_for(HB)
    reply = master.sdo(upload(0x1000, 0))
    assert reply[:4] == bytes([0x43, 0x00, 0x10, 0x00])  # expedited, 4 bytes, index 0x1000 sub 0
    assert struct.unpack_from("<I", reply, 4)[0] & 0xFFFF == 401  # CiA 401 in the low word
    # segmented upload of 0x1008 (15 characters): initiate with size, then 7-byte segments, toggling
    reply = master.sdo(upload(0x1008, 0))
    assert reply[0] == 0x41 and struct.unpack_from("<I", reply, 4)[0] == len("Analog I/O node")
    first = master.sdo(bytes([0x60]) + bytes(7))
    second = master.sdo(bytes([0x70]) + bytes(7))
    third = master.sdo(bytes([0x60]) + bytes(7))
    assert first[0] == 0x00 and second[0] == 0x10 and third[0] & 0x01  # toggle 0, 1, then last (c = 1)
    n = (third[0] >> 1) & 7
    assert (first[1:] + second[1:] + third[1 : 8 - n]).decode() == "Analog I/O node"
    # a segment with the wrong toggle: abort 0x05030000
    master.sdo(upload(0x1008, 0))
    assert abort_code(master.sdo(bytes([0x70]) + bytes(7))) == 0x05030000
    # aborts: unknown object, unknown sub-index, write to read-only/const, wrong size
    assert abort_code(master.sdo(upload(0x1234, 0))) == 0x06020000
    assert abort_code(master.sdo(upload(0x1018, 9))) == 0x06090011
    assert abort_code(master.sdo(struct.pack("<BHBI", 0x23, 0x1000, 0, 1))) == 0x06010002
    assert abort_code(master.sdo(struct.pack("<BHBI", 0x2F, 0x1008, 0, 0x41))) == 0x06010002
    assert abort_code(master.sdo(struct.pack("<BHBI", 0x23, 0x1017, 0, 1))) == 0x06070012  # 4 bytes to a UNSIGNED16
    assert abort_code(master.sdo(struct.pack("<BHBI", 0x2F, 0x1017, 0, 1))) == 0x06070013  # 1 byte to it
    # segmented download: 0x1017 written as a 2-byte segmented transfer
    assert master.sdo(struct.pack("<BHBI", 0x21, 0x1017, 0, 2))[0] == 0x60
    assert master.sdo(bytes([0x0B]) + struct.pack("<H", 200) + bytes(5))[0] == 0x20  # t=0, n=5, c=1
    assert emulator.node.get(0x1017, 0) == 200
    # PDO mapping only in PRE-OPERATIONAL and only with the PDO disabled
    assert abort_code(master.sdo(struct.pack("<BHBB", 0x2F, 0x1A00, 0, 0) + bytes(3))) == 0x08000022
    master.send(0x000, bytes([0x01, NODE]))
    master.wait_for(TPDO, 0.5)
    assert abort_code(master.sdo(struct.pack("<BHBI", 0x23, 0x1800, 1, 0x80000185))) == 0x08000022


def test_remote_node_reads_every_eds_object(node):
    """canopen's RemoteNode (another implementation of the SDO client) reads every
    object of the shipped EDS from the emulated node."""
    import canopen

    rig, emulator, master = node
    cfg = parse_can_section(rig.raw, rig.path)
    network = canopen.Network()
    network.connect(interface="virtual", channel=rig.raw["can"]["channel"])
    try:
        remote = canopen.RemoteNode(NODE, str(cfg.canopen["eds"]))
        network.add_node(remote)
        remote.sdo.RESPONSE_TIMEOUT = 2.0
        read = {}
        for index in remote.object_dictionary:
            obj = remote.object_dictionary[index]
            subs = [obj] if isinstance(obj, canopen.objectdictionary.ODVariable) else [obj[s] for s in obj.subindices]
            for var in subs:
                read[(var.index, var.subindex)] = remote.sdo.upload(var.index, var.subindex)
        assert len(read) == len(emulator.node.vars) > 40
        od = remote.object_dictionary
        assert od[0x1000].decode_raw(read[(0x1000, 0)]) == 0x000C0191
        assert read[(0x1008, 0)].decode() == "Analog I/O node"
        assert read[(0x100A, 0)].decode() == "pservo emulated node 2"
        assert od[0x1018][2].decode_raw(read[(0x1018, 2)]) == 1
        assert od[0x1A00][4].decode_raw(read[(0x1A00, 4)]) == 0x20010008
        assert od[0x6401][1].decode_raw(read[(0x6401, 1)]) == round(0.3 / 1.875e-5)  # the live input: 0.3 m
        assert od[0x6411][1].decode_raw(read[(0x6411, 1)]) == 16000  # centre, 5 V
        # and a write through the library: heartbeat producer time
        remote.sdo[0x1017].raw = 50
        assert emulator.node.get(0x1017, 0) == 50
        with pytest.raises(canopen.SdoAbortedError) as exc:
            remote.sdo[0x1018][1].raw = 7
        assert exc.value.code == 0x06010002
    finally:
        network.disconnect()


# EMCY ------------------------------------------------------------------------------------
def test_command_timeout_sends_emcy_and_keeps_0x1001_and_0x1003():
    rig = can_rig("canopen", "free", command_timeout_s=0.05)
    with served(rig, plant=RampPlant()) as (emulator, device):
        listener = Master(rig)
        try:
            device.command(7.0)
            device.read()
            emcy = listener.wait_for(EMCY, 2.0)  # the master stops commanding: RPDO timeout
            assert emcy is not None
            code, register = struct.unpack_from("<HB", bytes(emcy.data))
            assert (code, register, len(emcy.data)) == (0x8250, 0x11, 8)  # generic + communication
            assert emulator.valve_v == 5.0
            assert emulator.node.get(0x1001, 0) == 0x11
            assert emulator.node.get(0x1003, 0) == 1 and emulator.node.get(0x1003, 1) & 0xFFFF == 0x8250
            with pytest.raises(DeviceError, match=r"EMCY 0x8250 \(RPDO timeout\), error register 0x11"):
                device.read()
            # a command again clears the error: EMCY 0x0000, 0x1001 = 0, the history stays
            emulator._accept_command(5.0)
            reset = listener.wait_for(EMCY, 1.0)
            assert reset is not None and bytes(reset.data[:3]) == b"\x00\x00\x00"
            assert emulator.node.get(0x1001, 0) == 0 and emulator.node.get(0x1003, 0) == 1
        finally:
            listener.close()


def test_sensor_failure_fails_the_run_with_the_decoded_emcy(tmp_path):
    from test_can_runs import finished_safely, track

    rig = can_rig("canopen", "lockstep", reply_timeout_s=0.005, command_timeout_s=0.5)
    with served(rig, plant=RampPlant(), faults=Faults(sensor_fail_after_s=0.3)) as (emulator, device):
        result = track(tmp_path, device, duration=1.0)
        assert result.status == "failed"
        assert "EMCY 0x7300 (sensor)" in result.reason
        finished_safely(result, emulator)


# the client -----------------------------------------------------------------------------
def test_client_start_up_sequence_is_what_a_master_must_do():
    rig = can_rig("canopen", "free")
    emulator = Emulator(rig, plant=RampPlant(), seed=1).start()
    listener = Master(rig)
    device = None
    try:
        device = CanDevice(parse_can_section(rig.raw, rig.path), rig.valve, rig=rig)
        listener.collect(0.05)
        device.close()
        listener.collect(0.05)
    finally:
        if device is not None:
            device.close()
        emulator.stop()
        listener.close()
    seq = []
    for m in listener.frames:
        d = bytes(m.data)
        if m.arbitration_id == 0:
            seq.append(("nmt", d[0]))
        elif m.arbitration_id == HB and d == b"\x00":
            seq.append(("boot-up",))
        elif m.arbitration_id == SDO_RX and d[0] >> 5 in (1, 2):
            seq.append(("read" if d[0] >> 5 == 2 else "write", struct.unpack_from("<H", d, 1)[0], d[3]))
        elif m.arbitration_id == TPDO and ("tpdo",) not in seq:
            seq.append(("tpdo",))
    assert seq[0] == ("nmt", 0x82) and ("boot-up",) in seq
    boot = seq.index(("boot-up",))
    reads = [s[1:] for s in seq if s[0] == "read"]
    writes = [s[1:] for s in seq if s[0] == "write"]
    assert reads[:2] == [(0x1000, 0), (0x1018, 0)]
    assert {(0x1800, 2), (0x1400, 2), (0x1800, 5), (0x1017, 0), (0x6423, 0), (0x6443, 1), (0x6444, 1)} <= set(writes)
    start = seq.index(("nmt", 0x01))
    assert boot < seq.index(("read", 0x1000, 0)) < start < seq.index(("tpdo",))
    assert max(i for i, s in enumerate(seq) if s[0] == "write") < start  # configured before the start
    assert seq[-1] == ("nmt", 0x80)  # close: pre-operational (outputs to their error value)
    info = device.describe()["node"]
    assert info["profile"] == 401 and info["device_name"] == "Analog I/O node"
    assert info["identity"]["product_code"] == "0x00000001"


@pytest.mark.parametrize(
    "canopen_keys, words",
    [({"profile": 402}, "is a CiA 401 device .* names a CiA 402 node: refusing"),
     ({"vendor_id": 0x1234}, "identity vendor_id is 0x00000000, the rig file names 0x00001234: refusing")],
)
def test_client_refuses_another_profile_or_identity(canopen_keys, words):
    rig = can_rig("canopen", "free")
    raw = copy.deepcopy(rig.raw)
    raw["can"]["canopen"].update(canopen_keys)
    rig = replace(rig, raw=raw)
    with Emulator(rig, plant=RampPlant(), seed=1) as emulator:
        with pytest.raises(DeviceError, match=words):
            CanDevice(parse_can_section(rig.raw, rig.path), rig.valve, rig=rig)
        assert emulator.state == 127  # never started


def test_mapping_from_the_rig_file_is_written_and_used_by_both_ends():
    rig = can_rig("canopen", "lockstep")
    raw = copy.deepcopy(rig.raw)
    # p2 first, position last, no sample counter... lockstep needs it: keep it, reordered
    raw["can"]["canopen"]["tpdo_mapping"] = [0x20010008, 0x64010310, 0x64010210, 0x64010110]
    rig = replace(rig, raw=raw)
    with served(rig, plant=RampPlant(x0=0.25)) as (emulator, device):
        assert emulator.node.pdo_entries(0x1A00) == [0x20010008, 0x64010310, 0x64010210, 0x64010110]
        device.command(6.0)
        sample = device.read()
        assert sample.position == pytest.approx(0.25 + 0.2 * 1.0 * 0.001, abs=2e-5)
        assert sample.p1 == pytest.approx(4e5, abs=40)


def test_heartbeat_loss_fails_the_device():
    rig = can_rig("canopen", "free", heartbeat_period_s=0.05)
    with served(rig, plant=RampPlant()) as (emulator, device):
        device.command(5.0)
        device.read()
        device.sdo_download(0x1017, 0, struct.pack("<H", 0))  # heartbeat producer off: as a dead node
        with pytest.raises(DeviceError, match="heartbeat lost"):
            end = time.monotonic() + 5.0
            while time.monotonic() < end:
                device.command(5.0)
                device.read()
                time.sleep(0.005)


def test_dead_time_above_the_rig_limit_fails_the_device():
    rig = can_rig("dbc", "free", max_delay_s=0.02)
    with served(rig, plant=RampPlant(), faults=Faults(delay_s=0.1)) as (emulator, device):
        with pytest.raises(DeviceError, match=r"command-to-sensor delay 1\d\d\.\d ms .* exceeds the rig file's max_delay_s 20 ms"):
            end = time.monotonic() + 5.0
            while time.monotonic() < end:
                device.command(5.0)
                device.read()
                time.sleep(0.005)
        assert 0.1 <= device.delay_max_s < 0.5


def test_fault_times_count_from_the_run_start_not_the_emulator_start():
    rig = can_rig("dbc", "free")
    emulator = Emulator(rig, plant=RampPlant(), faults=Faults(silence_after_s=0.3), seed=1).start()
    try:
        time.sleep(0.5)  # the emulator has served 0.5 s before a master starts it
        device = CanDevice(parse_can_section(rig.raw, rig.path), rig.valve, rig=rig)
        try:
            assert device.read().age < 0.1  # sensor frames: the 0.3 s count from the start
            assert wait_until(lambda: device.read().age > 0.1, 3.0)  # ... then silence
        finally:
            device.close()
    finally:
        emulator.stop()


# the DBC layout ---------------------------------------------------------------------------
def test_dbc_node_ctrl_stop_and_a_zero_byte_sync():
    rig = can_rig("dbc", "lockstep")
    with served(rig, plant=RampPlant()) as (emulator, device):
        master = Master(rig)
        try:
            master.send(0x210, bytes(3))  # nothing: just drain
            master.send(0x080, b"")  # a SYNC without counter byte: the node steps and answers
            answer = master.wait_for(0x190, 1.0)
            assert answer is not None and answer.data[6] != 0
            master.send(0x100, bytes([2]))  # NODE_CTRL stop
            assert wait_until(lambda: emulator.state == 4)
            master.collect(0.02)
            master.send(0x080, bytes([9]))
            later = [m for m in master.collect(0.2) if m.arbitration_id == 0x190]
            assert not later  # STOPPED: no AI_FRAME
            status = master.wait_for(0x710, 1.0)
            assert status is not None and status.data[0] == 4
        finally:
            master.close()

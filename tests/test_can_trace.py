"""Every run over CAN records the raw bus beside its run file (BLF, python-can),
named in the run file; python-can's LogReader and `python -m can.logconvert` read
it back, and `pservo export` carries it along."""

from __future__ import annotations

import subprocess
import sys

import can

from pservo.analysis.export import export_files
from pservo.store.runfile import open_run
from test_can_runs import track
from test_can_support import RampPlant, can_rig, no_emulator_threads_left, served  # noqa: F401 (fixture)


def test_a_can_run_leaves_a_readable_trace_beside_its_file(tmp_path):
    rig = can_rig("canopen", "lockstep")
    with served(rig, plant=RampPlant()) as (emulator, device):
        result = track(tmp_path, device, duration=0.2)
    assert result.status == "complete", result.reason
    record = open_run(result.path)
    name = record.attrs["can_trace"]
    trace = result.path.parent / name
    assert trace == result.path.with_suffix(".blf") and trace.is_file()
    frames = list(can.LogReader(str(trace)))
    ids = [m.arbitration_id for m in frames]
    n = len(record.signals["position"])
    # one RPDO, one SYNC and one TPDO per tick (the device's own frames included)
    assert ids.count(0x205) >= n and ids.count(0x080) >= n and ids.count(0x185) >= n - 1
    # its head: the connection (NMT reset communication, the boot-up, SDO, NMT start)
    assert (frames[0].arbitration_id, bytes(frames[0].data)) == (0x000, bytes([0x82, 5]))
    assert (0x705, b"\x00") in [(m.arbitration_id, bytes(m.data)) for m in frames[:5]]
    assert 0x605 in ids[: ids.index(0x205)] and 0x585 in ids[: ids.index(0x205)]
    assert bytes([0x01, 5]) in [bytes(m.data) for m in frames if m.arbitration_id == 0]
    rpdo = next(m for m in frames if m.arbitration_id == 0x205)
    assert len(rpdo.data) == 2 and rpdo.timestamp > 1e9  # wall-clock time stamps
    asc = tmp_path / "trace.asc"
    done = subprocess.run([sys.executable, "-m", "can.logconvert", str(trace), str(asc)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert len(list(can.LogReader(str(asc)))) == len(frames)
    paths, _ = export_files(result.path, "csv", tmp_path / "out" / "run.csv") if (tmp_path / "out").mkdir() is None else None
    assert tmp_path / "out" / "run.blf" in paths and (tmp_path / "out" / "run.blf").read_bytes() == trace.read_bytes()

"""Cost of the CAN link: what one loop tick (read + command) costs over CAN.

- lockstep, in-process ``virtual`` bus, emulator thread serving the sim: wall
  time per tick (SYNC round trip: command + SYNC out, physics step, sensor
  frame back), for both layouts;
- free-running, ``udp_multicast``, emulator in a second process
  (:class:`~pservo.devices.can.EmulatorProcess`): the device's own cost per
  tick (read drains the bus without blocking), and Sample.age at 1 ms ticks.

Each lockstep row is the best of three repeats (the machine is shared). Prints a table.
"""

from __future__ import annotations

import copy
import random
import tempfile
import time
import uuid
from dataclasses import replace
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from pservo.devices.can import CanDevice, Emulator, EmulatorProcess, parse_can_section
from pservo.devices.sim import SimDevice
from pservo.paths import calibrations_dir
from pservo.store.rigfile import load_rig

TICKS = 1000
REPEATS = 3


def rig_file(layout: str) -> Path:
    return calibrations_dir() / "laski" / f"rig-can-{layout}.toml"


def lockstep_us_per_tick(layout: str) -> float:
    rig = load_rig(rig_file(layout))
    raw = copy.deepcopy(rig.raw)
    raw["can"].update(interface="virtual", channel=f"bench-{uuid.uuid4().hex}", mode="lockstep", reply_timeout_s=1.0)
    rig = replace(rig, raw=raw)
    best = float("inf")
    with Emulator(rig, seed=1) as emulator:
        device = CanDevice(parse_can_section(rig.raw, rig.path), rig.valve, rig=rig)
        try:
            for _ in range(REPEATS):
                t0 = time.perf_counter()
                for _ in range(TICKS):
                    s = device.read()
                    device.command(5.0 + 4.0 * (0.32 - s.position))
                best = min(best, (time.perf_counter() - t0) / TICKS)
        finally:
            device.close()
        assert emulator.error is None
    return best * 1e6


def free_udp(layout: str) -> tuple[float, float, float, float]:
    """(device CPU us per tick, age p50 ms, age p99 ms, sensor frames per s) at 1 ms ticks."""
    text = rig_file(layout).read_text().replace('"../can/', f'"{(calibrations_dir() / "can").as_posix()}/')
    rng = random.Random()
    group = f"239.{rng.randrange(1, 255)}.{rng.randrange(1, 255)}.{rng.randrange(1, 255)}"
    text = text.replace('channel = "239.74.163.2"', f'channel = "{group}"\nbus_options = {{ port = {rng.randrange(40000, 50000)} }}')
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "rig.toml"
        path.write_text(text)
        rig = load_rig(path)
        with EmulatorProcess(path, seed=1):
            device = CanDevice(parse_can_section(rig.raw, rig.path), rig.valve, rig=rig)
            try:
                ages, cpu = [], 0.0
                frames0 = device.stats["sensor_frames"]
                t_start = time.perf_counter()
                deadline = t_start
                for _ in range(TICKS):
                    deadline += 1e-3
                    while time.perf_counter() < deadline:
                        pass
                    c0 = time.process_time()
                    s = device.read()
                    device.command(5.0 + 4.0 * (0.32 - s.position))
                    cpu += time.process_time() - c0
                    ages.append(s.age)
                rate = (device.stats["sensor_frames"] - frames0) / (time.perf_counter() - t_start)
            finally:
                device.close()
    a = np.array(ages) * 1e3
    return cpu / TICKS * 1e6, float(np.percentile(a, 50)), float(np.percentile(a, 99)), rate


def main() -> None:
    SimDevice(seed=0).advance(0.001)  # compile the kernel outside the timing
    table = Table(title=f"CAN link, {TICKS} ticks per row")
    for col in ("layout", "mode", "bus", "wall/tick us", "device CPU/tick us", "age p50 ms", "age p99 ms", "frames/s"):
        table.add_column(col, justify="right")
    for layout in ("dbc", "canopen"):
        table.add_row(layout, "lockstep", "virtual", f"{lockstep_us_per_tick(layout):.0f}", "-", "0", "0", "1/tick")
    for layout in ("dbc", "canopen"):
        cpu, p50, p99, rate = free_udp(layout)
        table.add_row(layout, "free", "udp_multicast", "1000 paced", f"{cpu:.0f}", f"{p50:.2f}", f"{p99:.2f}", f"{rate:.0f}")
    Console(width=120).print(table)


if __name__ == "__main__":
    main()

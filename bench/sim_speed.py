"""Speed of the simulated devices: simulated seconds per wall second.

Goal (issue 4): >= 200 for the sim device at the accuracy of 0.1 ms sub-steps,
counting the runner's per-sample calls (read, command, advance(1 ms)).
Each row is the best of three repeats (the machine is shared). Prints a table.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np
from rich.console import Console
from rich.table import Table

from pservo.devices import open_device
from pservo.devices.sim import SimDevice, kernel, sim_params
from pservo.devices.sim import reference as ref

TS = 1e-3  # s, the loop's sample time
REPEATS = 3


def best_rate(run, simulated_s: float) -> tuple[float, float]:
    """(simulated s per wall s, per CPU s of this process), best of REPEATS.
    CPU time leaves out what other processes on the shared machine take."""
    wall = cpu = 0.0
    for _ in range(REPEATS):
        w0, c0 = time.perf_counter(), time.process_time()
        run()
        w1, c1 = time.perf_counter(), time.process_time()
        wall = max(wall, simulated_s / (w1 - w0))
        cpu = max(cpu, simulated_s / max(c1 - c0, 1e-9))
    return wall, cpu


def p_loop(dev, seconds: float):
    def run():
        target = 0.35
        for k in range(int(seconds / TS)):
            if k % 1000 == 0:
                target = 0.65 - target  # a 10 cm move every second
            y = dev.read().position
            dev.command(5.0 + 4.0 * (target - y))
            dev.advance(TS)

    return run


def main() -> None:
    params = sim_params()
    rows = []

    def reference_run():
        st = ref.initial_state(params, 0.3, 0.0)
        for k in range(200):
            ref.integrate(st, params, 5.3 if k < 100 else 4.7, TS)

    rows.append(("sim, pure-Python reference: integrate(1 ms)", "0.1 ms", best_rate(reference_run, 0.2)))

    par = kernel.pack_params(params)
    state = kernel.pack_state(ref.initial_state(params, 0.3, 0.0))
    kernel.advance(state, par, 0.0, 1, 1e-4)  # load the compiled code first

    def kernel_run():
        for k in range(5000):
            kernel.advance(state, par, 0.06 if (k // 500) % 2 else -0.06, 10, 1e-4)

    rows.append(("sim, numba kernel alone: advance(10 sub-steps)", "0.1 ms", best_rate(kernel_run, 5.0)))

    dev = SimDevice(params, seed=0, cold_state=0.0)
    dev.advance(TS)

    def device_advance():
        for _ in range(5000):
            dev.advance(TS)

    rows.append(("sim device: advance(1 ms) only", "0.1 ms", best_rate(device_advance, 5.0)))
    dev = open_device("sim", seed=0)
    rows.append(("sim device, runner loop: read, command, advance(1 ms)", "0.1 ms", best_rate(p_loop(dev, 5.0), 5.0)))

    for spec, how in (("model:H", "ZOH state recursion"), ("model:H_fo", "superposition, history grows")):
        try:
            rate = best_rate(lambda: p_loop(open_device(spec, seed=0), 14.0)(), 14.0)
            rows.append((f"{spec} device, runner loop over 14 s ({how})", "exact", rate))
        except Exception as exc:  # noqa: BLE001 - the FO step response may not be installed
            rows.append((f"{spec} device: not available ({type(exc).__name__})", "-", (float("nan"), float("nan"))))

    # start-up: a fresh interpreter imports the sim device and makes its first
    # advance (numba loads the cached machine code; compiles only the first time)
    code = (
        "import time; t0 = time.perf_counter(); from pservo.devices import open_device; "
        "d = open_device('sim', seed=0); d.advance(1e-3); print(time.perf_counter() - t0)"
    )
    startup = float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)

    table = Table(title="sim_speed: simulated seconds per second (best of 3)")
    table.add_column("implementation")
    table.add_column("sub-step")
    table.add_column("sim s / wall s", justify="right")
    table.add_column("sim s / CPU s", justify="right")
    table.add_column("us (CPU) per 1 ms sample", justify="right")
    for name, step, (wall, cpu) in rows:
        ok = np.isfinite(wall)
        table.add_row(name, step, f"{wall:,.0f}" if ok else "-", f"{cpu:,.0f}" if ok else "-", f"{1e6 * TS / cpu:.1f}" if ok else "-")
    console = Console(width=130)
    console.print(table)
    console.print(f"start-up (fresh process: import, open_device('sim'), first advance): {startup:.2f} s wall")
    console.print(f"load average now: {', '.join(f'{x:.2f}' for x in os.getloadavg())} (2 cores shared)")


if __name__ == "__main__":
    main()

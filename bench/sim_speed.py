"""Speed of the simulated devices: simulated seconds per wall second.

Goal (issue 4): >= 200 for the sim device at the accuracy of 0.1 ms sub-steps,
counting the runner's per-sample calls (read, command, advance(1 ms)).
Each row is the best of three repeats (the machine is shared). Prints a table.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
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

    # The runner's own tick (issue 12): `track --ref sine` with the shipped fopid on sim, the whole loop
    # (safety checks, controller, valve, recording, the run file), against the kernel and the controller
    # alone in this same run. Per tick: the CPU time of a 14 s run minus a 2 s one (the set-up cancels).
    from pservo.controllers import load_controller
    from pservo.runner import run_track

    controller = load_controller("fopid", TS)
    tmp = tempfile.mkdtemp()
    run_track("sine", controller, duration=1.0, device="sim", runs_dir=tmp, seed=1)  # first-time costs

    def track_cpu(duration):
        best = (float("inf"), 0.0, 0)
        for _ in range(REPEATS):
            w0, c0 = time.perf_counter(), time.process_time()
            res = run_track("sine", controller, duration=duration, device="sim", runs_dir=tmp, seed=1)
            cpu, wall = time.process_time() - c0, time.perf_counter() - w0
            if cpu < best[0]:
                best = (cpu, wall, res.summary["samples"])
        return best

    c14, w14, n14 = track_cpu(14.0)
    c2, w2, n2 = track_cpu(2.0)
    tick = (c14 - c2) / (n14 - n2)
    state = kernel.pack_state(ref.initial_state(params, 0.3, 0.0))
    controller.reset(measurement=0.3, output=0.0)

    def kernel_and_controller():
        for k in range(5000):
            u = controller.update(0.3 + 0.01 * ((k // 500) % 2), 0.3)
            kernel.advance(state, par, u / 5.0, 10, 1e-4)

    kc_wall, kc_cpu = best_rate(kernel_and_controller, 5.0)
    rows.append(("kernel + fopid update alone (1 ms)", "0.1 ms", (kc_wall, kc_cpu)))
    rows.append(("runner: track --ref sine, fopid, whole loop (14 s - 2 s runs)", "0.1 ms", (TS / (w14 - w2) * (n14 - n2) if w14 > w2 else float("nan"), TS / tick)))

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
    kc_tick = 1e6 * TS / kc_cpu
    console.print(f"runner tick {tick * 1e6:.2f} us (CPU) = {tick * 1e6 / kc_tick:.2f} x kernel + fopid ({kc_tick:.2f} us); "
                  f"goal <= 2 x. Whole 14 s run: {n14 * TS / w14:.0f} x real time wall "
                  f"({n14 * TS / c14:.0f} x per CPU s, set-up included); goal >= 150 x")
    console.print(f"start-up (fresh process: import, open_device('sim'), first advance): {startup:.2f} s wall")
    console.print(f"load average now: {', '.join(f'{x:.2f}' for x in os.getloadavg())} (2 cores shared)")


if __name__ == "__main__":
    main()

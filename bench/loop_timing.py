"""Loop timing against the wall clock: a 1 kHz tracking run (default 60 s)
with the CAN rig emulator (`pservo emulate`, python-can udp_multicast) in a
second process, the loop paced by the runner's deadline clock.

Prints the lateness (tick start minus its deadline) median, p99 and max, and
the overruns (ticks that started after the next deadline). Goal (issue 5):
p99 <= 100 us and no overrun on this 2-core machine. Issue 14: the CAN run's
overruns within 2x of an empty deadline loop's run in its own process in the
same window (started with the run, as long), printed as their ratio.

    .venv/bin/python bench/loop_timing.py                 # 60 s over CAN
    .venv/bin/python bench/loop_timing.py --duration 5    # a quick look
    .venv/bin/python bench/loop_timing.py --device sim    # sim paced (--realtime), no CAN
    .venv/bin/python bench/loop_timing.py --fifo          # both processes SCHED_FIFO (needs root/CAP_SYS_NICE)
    .venv/bin/python bench/loop_timing.py --pin --mlock   # also: loop and emulator on two cores, mlockall
    .venv/bin/python bench/loop_timing.py --view          # without / with the live view's page open (issue 16)

--pin and --mlock are there to repeat the measurement; on this 2-core VM
neither helped (pinned, 2 x 20 s FIFO: p99 63 / 57 us, 97 / 61 overruns
against 29 / 44 us, 27 / 48 unpinned; mlockall within the run-to-run spread).

On a machine shared with other work, the kernel's fair scheduler preempts the
loop for a few ms at a time; SCHED_FIFO (what a real rig's PC would use)
removes that. The table says which policy ran.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pservo.devices.can.emulator import EmulatorProcess  # noqa: E402
from pservo.runner import run_track  # noqa: E402
from pservo.runner.clock import DeadlineClock, low_timer_slack  # noqa: E402
from pservo.store.runfile import open_run  # noqa: E402

CAN_RIG = ROOT / "calibrations" / "laski" / "rig-can-dbc.toml"


def _fifo(pid: int, priority: int) -> bool:
    try:
        os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(priority))
        return True
    except (PermissionError, OSError, AttributeError):
        return False


def _pin(pid: int, cpu: int) -> bool:
    try:
        os.sched_setaffinity(pid, {cpu})
        return True
    except (OSError, AttributeError):
        return False


def _mlockall() -> bool:
    import ctypes

    try:
        return ctypes.CDLL(None, use_errno=True).mlockall(1 | 2) == 0  # MCL_CURRENT | MCL_FUTURE
    except (OSError, AttributeError):
        return False


def _empty_loop_lateness(seconds: float, ts: float) -> np.ndarray:
    """The machine's floor: the same deadline clock (and timer slack) with no work in the ticks."""
    clock = DeadlineClock(ts)
    n = int(seconds / ts)
    with low_timer_slack():
        clock.start()
        return np.array([clock.wait(k) for k in range(1, n + 1)])


def _empty_loop_alongside(seconds: float, ts: float):
    """An empty deadline loop in its own process for ``seconds``, started now: the
    machine's floor in the same window as the run (the --empty-only mode of this script)."""
    import subprocess

    proc = subprocess.Popen([sys.executable, __file__, "--empty-only", f"{seconds:g}", "--ts", f"{ts:g}"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"  # imports done: its start-up does not load the run's start
    return proc


def _go(proc) -> None:
    proc.stdin.write("go\n")
    proc.stdin.flush()


def _empty_only(seconds: float, ts: float) -> None:
    import json

    print("ready", flush=True)
    sys.stdin.readline()
    late = _empty_loop_lateness(seconds, ts)
    print(json.dumps({"ticks": int(late.size), "overruns": int(np.count_nonzero(late >= ts)),
                      "p99_us": float(np.percentile(late, 99) * 1e6), "max_us": float(late.max() * 1e6)}))


def main() -> None:
    if len(sys.argv) > 2 and sys.argv[1] == "--empty-only":
        ts = float(sys.argv[sys.argv.index("--ts") + 1]) if "--ts" in sys.argv else 1e-3
        _empty_only(float(sys.argv[2]), ts)
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="test duration (s), default 60")
    ap.add_argument("--ts", type=float, default=1e-3, help="sample time (s), default 1 ms")
    ap.add_argument("--device", choices=["can", "sim"], default="can")
    ap.add_argument("--fifo", action="store_true", help="SCHED_FIFO for the loop (and the emulator)")
    ap.add_argument("--pin", action="store_true",
                    help="pin the loop and the emulator to two different cores (2+ cores); measured here it did not help")
    ap.add_argument("--mlock", action="store_true", help="mlockall(MCL_CURRENT | MCL_FUTURE) the loop's process")
    ap.add_argument("--view", action="store_true",
                    help="columns without / with the live view (pservo view + a headless Chromium page open)")
    ap.add_argument("--repeat", type=int, default=2, help="with --view: runs of each kind, interleaved (default 2)")
    ap.add_argument("--watchdog-s", type=float, default=0.5,
                    help="the CAN rig's watchdog and max_delay_s for this measurement (s), default 0.5: a busy host "
                         "starves the sensor for 50 ms now and then, and a run stopped by them measures nothing")
    args = ap.parse_args()
    if args.view:
        from view_timing import view_columns  # bench/view_timing.py

        return view_columns(args)

    emulator, emu_fifo = None, False
    loop_fifo = args.fifo and _fifo(0, 60)
    locked = args.mlock and _mlockall()
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    # the loop on the last core, the emulator on the first (which takes most device interrupts here)
    pinned = args.pin and len(cpus) >= 2 and _pin(0, cpus[-1])
    floor = _empty_loop_lateness(3.0, args.ts)
    try:
        if args.device == "can":
            emulator = EmulatorProcess(CAN_RIG, seed=1, args=("--duration", f"{args.duration + 120:g}")).start()
            emu_fifo = args.fifo and _fifo(emulator.process.pid, 50)
            if pinned:
                _pin(emulator.process.pid, cpus[0])
            time.sleep(0.5)
        alongside = _empty_loop_alongside(args.duration, args.ts)
        with tempfile.TemporaryDirectory() as runs:
            rig_path = None
            if args.device == "can":
                rig_path = Path(runs) / "rig.toml"
                text = CAN_RIG.read_text().replace('"../can/', f'"{(CAN_RIG.parent.parent / "can").as_posix()}/')
                text, n = re.subn(r"^watchdog_s = .*$", f"watchdog_s = {args.watchdog_s:g}", text, count=1, flags=re.M)
                text, n = re.subn(r"^max_delay_s = .*$", f"max_delay_s = {args.watchdog_s:g}", text, count=1, flags=re.M)
                text = re.sub(r"^open_timeout_s = .*$", "open_timeout_s = 10.0", text, count=1, flags=re.M)
                rig_path.write_text(text)
            _go(alongside)
            t0 = time.perf_counter()
            result = run_track("sine", "4", amplitude=0.1, offset=0.3, frequency=0.5, duration=args.duration,
                               ts=args.ts, device=args.device, rig_path=rig_path,
                               runs_dir=runs, seed=1, realtime=True)
            wall = time.perf_counter() - t0
            rec = open_run(result.path)
        import json

        out, _ = alongside.communicate(timeout=args.duration + 60)
        same = json.loads(out)
    finally:
        if emulator is not None:
            emulator.stop()

    late = rec.signals["lateness"]
    late = late[np.isfinite(late)]
    m = result.metrics
    us = 1e6
    rows = [
        ("device", f"{args.device}" + (" (emulator in a 2nd process, udp_multicast)" if args.device == "can" else " --realtime")),
        ("scheduling", f"loop {'SCHED_FIFO' if loop_fifo else 'SCHED_OTHER'}"
                       + (f", emulator {'SCHED_FIFO' if emu_fifo else 'SCHED_OTHER'}" if args.device == "can" else "")
                       + (f"; loop pinned to cpu {cpus[-1]}" + (f", emulator to cpu {cpus[0]}" if args.device == "can" else "")
                          if pinned else "; not pinned") + ("; mlockall" if locked else "")),
        ("run status", f"{result.status} {result.reason}".strip()),
        ("sample time", f"{args.ts * 1e3:g} ms"),
        ("paced ticks", f"{late.size}  (run {result.summary['duration_s']:.1f} s, wall {wall:.1f} s)"),
        ("lateness median", f"{m['lateness_p50'] * us:8.1f} us"),
        ("lateness p99", f"{m['lateness_p99'] * us:8.1f} us   (goal <= 100 us)"),
        ("lateness p99.9", f"{np.percentile(late, 99.9) * us:8.1f} us"),
        ("lateness max", f"{m['lateness_max'] * us:8.1f} us"),
        ("ticks later than 100 us", f"{int(np.count_nonzero(late > 100e-6))}"),
        ("overruns (>= 1 sample late)", f"{m['overruns']}   (goal 0)"),
        ("tracking ISE (P loop 4 V/m)", f"{m['ise']:.3g} m^2 s"),
        ("empty loop, 3 s before: p99/max", f"{np.percentile(floor, 99) * us:.1f} / {floor.max() * us:.1f} us, "
                                            f"{int(np.count_nonzero(floor >= args.ts))} overruns (the machine's floor)"),
        ("empty loop, same window (own process)", f"{same['overruns']} overruns in {same['ticks']} ticks, p99 {same['p99_us']:.1f} us, "
                                                   f"max {same['max_us']:.0f} us"),
        ("overruns: run / empty loop, same window", f"{m['overruns']} / {same['overruns']} = "
                                                    + (f"{m['overruns'] / same['overruns']:.2f}" if same["overruns"] else
                                                       ("0 / 0" if not m["overruns"] else "inf")) + "   (goal <= 2)"),
        ("load average (1 min) at the end", f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} cores"),
    ]
    width = max(len(k) for k, _ in rows)
    print(f"{'quantity':<{width}}  value")
    print(f"{'-' * width}  {'-' * 40}")
    for key, value in rows:
        print(f"{key:<{width}}  {value}")


if __name__ == "__main__":
    main()

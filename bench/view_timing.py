"""The live view's cost to the loop (issue 16): without / with a page open.

Runs of a 1 kHz sine, interleaved, each kind ``--repeat`` times:

- paced (the runner's deadline clock, sim ``--realtime`` or the CAN emulator):
  the lateness median, p99 and max and the overruns, pooled over the runs;
- unpaced (sim on its virtual clock, as fast as it goes): the cost of a
  sample, wall time / samples.

"page open": ``pservo view`` serves the runs folder in another process, a
headless Chromium (Debian's, through playwright) shows the live page, and
the runner publishes to it (pservo.view.publish.Publisher). "publishing
only": the runner publishes, the browser's page is blank (the loop's own
cost). "without": no observer, the page blank. The idle server stays up (it
waits on its sockets), and so does the browser (its start-up costs seconds).
Goal: p99 and cost per sample with the view within 5 % of those without.

    .venv/bin/python bench/view_timing.py                      # sim, 10 s runs, 2 of each
    .venv/bin/python bench/loop_timing.py --view --duration 20 --device can
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pservo.runner import run_track  # noqa: E402
from pservo.store.runfile import open_run  # noqa: E402
from pservo.view import publish  # noqa: E402
from pservo.view.browser import browser_context  # noqa: E402

CAN_RIG = ROOT / "calibrations" / "laski" / "rig-can-dbc.toml"
STATUSES: list[str] = []  #: how each paced run ended, in order


def _server(runs: Path) -> tuple[subprocess.Popen, publish.ServerInfo]:
    proc = subprocess.Popen([sys.executable, "-m", "pservo", "--runs", str(runs), "-q", "view", "--port", "0"],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        info = publish.find_server(runs)
        if info is not None and info.pid == proc.pid:
            return proc, info
        if proc.poll() is not None:
            raise SystemExit("pservo view did not start")
        time.sleep(0.05)
    proc.kill()
    raise SystemExit("pservo view did not start listening within 120 s")


def _paced(args, runs: Path, observer) -> tuple[np.ndarray, float]:
    emulator = None
    if args.device == "can":
        from pservo.devices.can.emulator import EmulatorProcess

        emulator = EmulatorProcess(CAN_RIG, seed=1, args=("--duration", f"{args.duration + 60:g}")).start()
        if getattr(args, "fifo", False):  # as loop_timing.py --fifo: the emulator FIFO too, below the loop
            try:
                os.sched_setscheduler(emulator.process.pid, os.SCHED_FIFO, os.sched_param(50))
            except (PermissionError, OSError, AttributeError):
                pass
        time.sleep(2.0)  # its first frames, on a loaded machine
    try:
        t0 = time.perf_counter()
        result = run_track("sine", "4", amplitude=0.1, offset=0.3, frequency=0.5, duration=args.duration, ts=args.ts,
                           device=args.device, rig_path=CAN_RIG if args.device == "can" else None, runs_dir=runs,
                           seed=1, realtime=True, observer=observer)
        wall = time.perf_counter() - t0
    finally:
        if emulator is not None:
            emulator.stop()
    late = open_run(result.path).signals["lateness"]
    STATUSES.append(f"{result.status}" + (f" ({result.reason})" if result.reason else ""))
    return late[np.isfinite(late)], wall


def _cost(args, runs: Path, observer) -> float:
    """CPU time of this process per sample (s) of an unpaced sim run: the loop's own work, the
    publishing included, but not the time other processes (the server, the browser) take the core."""
    t0 = time.process_time()
    result = run_track("sine", "4", amplitude=0.1, offset=0.3, frequency=0.5, duration=args.duration, ts=args.ts,
                       device="sim", runs_dir=runs, seed=1, realtime=False, observer=observer)
    return (time.process_time() - t0) / result.summary["samples"]


def _fifo() -> bool:
    """SCHED_FIFO for the loop's process, not for what it starts (the browser, the emulator)."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0), os.sched_param(60))
        return True
    except (PermissionError, OSError, AttributeError):
        return False


def _renice_browser(nice: int, server_pid: int) -> int:
    """Every thread of this process's descendants (playwright's driver, Chromium) but the server's
    to ``nice``; returns how many. Linux: nice is per thread (/proc/PID/task/TID)."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                ppid = int(open(f"/proc/{entry}/stat").read().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
            children.setdefault(ppid, []).append(int(entry))
    todo, done = list(children.get(os.getpid(), [])), 0
    while todo:
        pid = todo.pop()
        if pid == server_pid:
            continue
        todo += children.get(pid, [])
        try:
            for tid in os.listdir(f"/proc/{pid}/task"):
                os.setpriority(os.PRIO_PROCESS, int(tid), nice)
                done += 1
        except OSError:
            pass
    return done


MODES = ("without", "publish", "with")  #: no view; publishing, the page blank; the page open


def view_columns(args) -> None:
    fifo = getattr(args, "fifo", False) and _fifo()
    loads = []
    with tempfile.TemporaryDirectory() as tmp:
        runs = Path(tmp) / "runs"
        runs.mkdir()
        proc, info = _server(runs)
        lat = {m: [] for m in MODES}
        cost = {m: [] for m in MODES}
        updates = []
        try:
            # One browser for the whole bench, started before the first run (its start-up costs
            # seconds of CPU); but for "with" runs its page is about:blank.
            with browser_context() as context:
                page = context.new_page()
                for _ in range(args.repeat):
                    for mode in MODES:
                        if mode == "with":
                            page.goto(info.url)
                            page.wait_for_function("window.pservoView !== undefined", timeout=120_000)
                            if getattr(args, "nice_browser", None) is not None:  # after goto: a new renderer
                                _renice_browser(args.nice_browser, proc.pid)
                        else:
                            page.goto("about:blank")
                        time.sleep(1.0)  # the page's first layout and paint
                        pub = publish.Publisher(info.udp_port, info.token) if mode != "without" else None
                        if mode == "with":
                            e0, u0 = page.evaluate("[window.pservoView.events, window.pservoView.updates]")
                        late, wall = _paced(args, runs, pub)
                        if mode == "with":
                            e1, u1 = page.evaluate("[window.pservoView.events, window.pservoView.updates]")
                            updates.append(((e1 - e0) / wall, (u1 - u0) / wall))
                        lat[mode].append(late)
                        cost[mode].append(_cost(args, runs, pub))
                        if pub is not None:
                            pub.close()
                        loads.append(os.getloadavg()[0])
        finally:
            proc.terminate()
            proc.wait(timeout=30)

    us = 1e6

    def stats(mode):
        x = np.concatenate(lat[mode])
        if x.size == 0:  # every run of this kind failed before its second tick (see the statuses)
            return {"p50": math.nan, "p99": math.nan, "max": math.nan, "overruns": 0, "ticks": 0,
                    "cost": float(np.median(cost[mode])) * us}
        return {"p50": np.percentile(x, 50) * us, "p99": np.percentile(x, 99) * us, "max": x.max() * us,
                "overruns": int(np.count_nonzero(x >= args.ts)), "ticks": x.size,
                "cost": float(np.median(cost[mode])) * us}

    st = {m: stats(m) for m in MODES}
    a, b = st["without"], st["with"]

    def row(label, key, fmt, ratio=True):
        cells = [format(st[m][key], fmt) for m in MODES]
        return (label, *cells, f"{b[key] / a[key]:.3f}" if ratio and a[key] else "")

    rows = [
        ("paced device", f"{args.device}" + (" --realtime" if args.device == "sim" else " (emulator, 2nd process)")),
        ("runs of each kind, duration", f"{args.repeat} x {args.duration:g} s at {args.ts * 1e3:g} ms, interleaved"),
        ("loop scheduling", ("SCHED_FIFO (not inherited)" if fifo else "SCHED_OTHER")
         + (f"; browser at nice {args.nice_browser}" if getattr(args, "nice_browser", None) is not None else "")),
        row("paced ticks", "ticks", "d", ratio=False),
        row("lateness median (us)", "p50", ".1f"),
        row("lateness p99 (us)", "p99", ".1f"),
        row("lateness max (us)", "max", ".0f", ratio=False),
        row("overruns", "overruns", "d", ratio=False),
        row("CPU per sample, unpaced sim (us, median)", "cost", ".2f"),
        ("page: data events / s, redraws / s (paced)", " / ".join(f"{e:.0f}, {u:.0f}" for e, u in updates)),
        ("paced runs, in order (" + ", ".join(MODES) + ", ...)", "; ".join(STATUSES)),
        ("load average (1 min) after each run", " ".join(f"{x:.2f}" for x in loads) + f" on {os.cpu_count()} cores"),
    ]
    width = max(len(r[0]) for r in rows)
    heads = ("without view", "publishing only", "page open", "page / without")
    print(f"{'quantity':<{width}}  " + "  ".join(f"{h:>15}" for h in heads))
    print(f"{'-' * width}  " + "  ".join("-" * 15 for _ in heads))
    for r in rows:
        if len(r) == 2:
            print(f"{r[0]:<{width}}  {r[1]}")
        else:
            print(f"{r[0]:<{width}}  " + "  ".join(f"{c:>15}" for c in r[1:]))
    print(json.dumps(st, default=float), file=sys.stderr)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=10.0, help="test duration of each run (s), default 10")
    ap.add_argument("--ts", type=float, default=1e-3, help="sample time (s), default 1 ms")
    ap.add_argument("--device", choices=["can", "sim"], default="sim")
    ap.add_argument("--repeat", type=int, default=2, help="runs of each kind, interleaved (default 2)")
    ap.add_argument("--fifo", action="store_true", help="SCHED_FIFO for the loop (needs root/CAP_SYS_NICE)")
    ap.add_argument("--nice-browser", type=int, metavar="N", help="run the browser's threads at nice N (e.g. 19)")
    view_columns(ap.parse_args())


if __name__ == "__main__":
    main()

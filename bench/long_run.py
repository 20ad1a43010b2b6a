"""Long runs: memory that does not grow with duration, and what the run file costs.

1. Peak RSS (the child's ru_maxrss) of `pservo -q --device model:H track --ref
   sine --duration D` for D = 60, 600, 3600 s, each in a fresh process. Goal
   (issue 10): the 3600 s figure within 1.3x of the 60 s one.
2. File size per hour at 1 kHz, with and without compression (deflate level 1
   + byte shuffle, the default), for model:H (p1, p2 not measured: NaN) and for
   the sim (all seven signals measured): the signals of a recorded run are
   written again through RunFile block by block, as the loop writes them.
3. The cost per sample of compressing: the time of those writes with minus
   without compression, per sample (all seven signals).

Usage: python bench/long_run.py [--durations 60,600,3600]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

PSERVO = [sys.executable, "-m", "pservo"]


def peak_rss(args: list[str]) -> tuple[float, float, str]:
    """(peak RSS in MB, wall s, stdout) of one pservo command in a fresh process."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    out = proc.stdout.read()
    err = proc.stderr.read()
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(args)} failed ({proc.returncode}): {err.strip()}")
    return usage.ru_maxrss / 1024.0, wall, out.strip()


def rewrite(path: Path, compress: bool, folder: Path) -> tuple[int, float, int]:
    """Write the signals of run file ``path`` again, in the loop's blocks (0.2 s,
    one chunk each): (file size in bytes, seconds spent writing, samples)."""
    from pservo.runner.loop import block_samples
    from pservo.store.runfile import SIGNAL_NAMES, RunFile, open_run

    rec = open_run(path)
    data = np.vstack([rec.signals[name] for name in SIGNAL_NAMES])
    block = block_samples(rec.ts, paced=False)
    run = RunFile.create(folder, rec.kind, device=rec.attrs["device"], rig=rec.attrs["rig"],
                         protocol=rec.attrs["protocol"], controller=rec.attrs["controller"], seed=1,
                         chunk=block, compress=compress)
    spent = 0.0
    for k0 in range(0, data.shape[1], block):
        part = data[:, k0:k0 + block]
        t0 = time.perf_counter()
        run.append(part)
        spent += time.perf_counter() - t0
    run.close("complete")
    return run.path.stat().st_size, spent, data.shape[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--durations", default="60,600,3600")
    opts = parser.parse_args()
    durations = [float(d) for d in opts.durations.split(",")]
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        rows, files = [], {}
        for d in durations:
            runs = tmp / f"runs-{d:g}"
            mb, wall, out = peak_rss([*PSERVO, "--runs", str(runs), "-q", "--seed", "1", "--device", "model:H",
                                      "track", "--ref", "sine", "--duration", f"{d:g}"])
            files[d] = Path(out)
            rows.append((d, mb, wall, files[d].stat().st_size))
        sim_runs = tmp / "runs-sim"
        _, _, sim_out = peak_rss([*PSERVO, "--runs", str(sim_runs), "-q", "--seed", "1", "track", "--ref", "sine",
                                  "--duration", "60"])
        print("peak RSS of `pservo -q --device model:H track --ref sine --duration D` (fresh process each)")
        print(f"{'D (s)':>8} {'peak RSS (MB)':>14} {'x the first':>12} {'wall (s)':>9} {'run file (MB)':>14}")
        for d, mb, wall, size in rows:
            print(f"{d:8g} {mb:14.1f} {mb / rows[0][1]:12.2f} {wall:9.1f} {size / 1e6:14.2f}")
        print()
        print("run file size per hour at 1 kHz (signals written again in 0.2 s blocks, one chunk each)")
        print(f"{'device':>8} {'compression':>12} {'MB per hour':>12} {'write us/sample':>16}")
        longest = max(durations)
        for name, path in (("model:H", files[longest]), ("sim", Path(sim_out))):
            sizes = {}
            for compress in (False, True):
                out_dir = tmp / f"again-{name}-{compress}"
                size, spent, n = rewrite(path, compress, out_dir)
                sizes[compress] = (size, spent, n)
                per_hour = size * 3600.0 / (n * 1e-3) / 1e6
                label = "deflate 1" if compress else "none"
                print(f"{name:>8} {label:>12} {per_hour:12.1f} {spent / n * 1e6:16.2f}")
            (s0, w0, n), (s1, w1, _) = sizes[False], sizes[True]
            print(f"{name:>8} compressed to {s1 / s0:.2f} of the size; compressing costs "
                  f"{(w1 - w0) / n * 1e6:+.2f} us per sample (7 signals)")
    print()
    print(f"load average before: {', '.join(f'{x:.2f}' for x in load0)}; after: "
          f"{', '.join(f'{x:.2f}' for x in os.getloadavg())} (2 cores shared)")


if __name__ == "__main__":
    main()

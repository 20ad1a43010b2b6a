"""Sweep speed (issue 15): the cost of a new FO plant in the tuner's loop, the
cost of one sweep row, cases per second on 1 and 2 local Dask workers (the
scaling ratio), the wall time of the 10,000-case Monte Carlo over the
simulated rig (docs/sweeps/rig-montecarlo.toml: PID and FOPID on the four
track references, i.e. 8 runs a case), measured on a fraction and
extrapolated, and what a 64-worker cluster would take by the measured cost.

The machine is shared: every figure is printed with the load average.

    .venv/bin/python bench/sweep.py [--cases N]   (N rig cases for the fraction, default 12)
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

ROOT = Path(__file__).resolve().parents[1]
MC = ROOT / "docs/sweeps/rig-montecarlo.toml"
TS = 1e-3


def load() -> str:
    with open("/proc/loadavg") as fh:
        return " ".join(fh.read().split()[:3])


def old_discretise(tf, ts):
    """The discretisation before issue 15 (every lag of the pulse response), for the comparison."""
    from pservo.analysis import loopsim
    from pservo.fractional.timeresp import zoh_pulse_response

    n = int(round(loopsim.HORIZON_S / ts))
    near_n = min(loopsim.NEAR_SAMPLES, n // 2)
    g = zoh_pulse_response(tf, n, ts)
    lag = np.arange(near_n, n)
    rates = np.r_[0.0, np.logspace(math.log10(0.3 / (n * ts)), math.log10(3.0 / (near_n * ts)), loopsim.TAIL_TERMS)]
    basis = np.exp(-np.outer((lag - near_n) * ts, rates))
    weight, *_ = np.linalg.lstsq(basis, g[near_n:], rcond=None)
    return loopsim.SampledPlant(loopsim._EMPTY, np.ascontiguousarray(g[:near_n]), np.exp(-rates * ts), weight, n)


def timed(f, repeat=3):
    out = []
    for _ in range(repeat):
        t = time.perf_counter()
        value = f()
        out.append(time.perf_counter() - t)
    return statistics.median(out), value


def discretisation(console: Console) -> None:
    from pservo.analysis import loopsim
    from pservo.analysis.tune import track_references
    from pservo.controllers import resolve_controller_params
    from pservo.store.modelfile import resolve_model

    tf = resolve_model("H_fo").tf
    t_old, p_old = timed(lambda: old_discretise(tf, TS))
    t_new, p_new = timed(lambda: loopsim._discretise(tf, TS, None))
    loopsim.discretise_plant(tf, TS)
    t_gain, _ = timed(lambda: loopsim.discretise_plant(tf * 1.137, TS), repeat=5)
    refs = track_references(TS)
    loop = loopsim.Loop(tf, TS, -0.35, 0.35)
    prm = resolve_controller_params("fopid-study", TS)
    loop.ise(prm, refs["sine"])
    t_sim, _ = timed(lambda: [loop.ise(prm, r) for r in refs.values()], repeat=5)
    e_old = loopsim.plant_error(tf, TS, p_old, 30000)
    e_new = loopsim.plant_error(tf, TS, p_new, 30000)
    t = Table(title=f"tuner's loop, a new FO plant H_FO at ts = 1 ms (load {load()})")
    for col in ("", "time (ms)", "step error over 30 s (m/V)"):
        t.add_column(col, justify="left" if not col else "right")
    t.add_row("discretise: every lag (before)", f"{t_old * 1e3:.1f}", f"{e_old:.2e}")
    t.add_row("discretise: 400 log-spaced lags (now)", f"{t_new * 1e3:.1f}", f"{e_new:.2e}")
    t.add_row("the same plant times a gain (cached)", f"{t_gain * 1e3:.3f}", "")
    t.add_row("simulate the four references (FOPID)", f"{t_sim * 1e3:.1f}", "")
    t.caption = (f"new plant {t_old / t_new:.1f}x cheaper; of the rest, the pole search of the Laplace inversion "
                 f"(pservo.fractional) is most")
    console.print(t)


def sweep_rate(client, spec, out: Path):
    from pservo.sweep.engine import run_sweep
    from pservo.sweep.results import SweepResults

    if out.exists():
        out.unlink()
    t = time.perf_counter()
    summary = run_sweep(spec, out, client=client)
    wall = time.perf_counter() - t
    res = SweepResults(out)
    return wall, summary, res


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", type=int, default=12, help="rig cases of the Monte Carlo fraction (8 runs each)")
    args = ap.parse_args()
    console = Console()
    console.print(f"cores: {os.cpu_count()}, load average {load()} (a shared machine: 9 people on 2 cores)")
    discretisation(console)

    from distributed import Client, LocalCluster

    from pservo.sweep import load_spec
    from pservo.sweep.spec import parse_spec
    from pservo.store.modelfile import read_toml

    data = read_toml(MC, "sweep file")
    data["samples"] = args.cases
    spec = parse_spec(data, MC)
    tmp = Path(tempfile.mkdtemp(prefix="pservo-bench-sweep-"))
    rows = {}
    table = Table(title=f"Monte Carlo fraction: {args.cases} rig cases x PID, FOPID x 4 references "
                        f"({args.cases * 8} runs)")
    for col in ("workers", "wall (s)", "cases/s", "runs/s", "wall s per run", "CPU s per run", "failed", "load before"):
        table.add_column(col, justify="right")
    for n in (1, 2):
        before = load()
        with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                          silence_logs=logging.ERROR) as cluster, \
                Client(cluster) as client:
            # warm the workers (numba caches, imports) on a one-case sweep first
            warm = parse_spec({**data, "samples": 1}, MC)
            sweep_rate(client, warm, tmp / f"warm{n}.h5")
            wall, summary, res = sweep_rate(client, spec, tmp / f"mc{n}.h5")
        rows[n] = (wall, summary)
        table.add_row(str(n), f"{wall:.1f}", f"{args.cases / wall:.3f}", f"{summary.ran / wall:.2f}",
                      f"{summary.cost_per_row:.3f}", f"{summary.cpu_per_row:.3f}", str(summary.failed), before)
    console.print(table)
    ratio = rows[1][0] / rows[2][0]
    per_case = rows[2][0] / args.cases
    cost_case = rows[2][1].cost_per_row * 8
    cpu_case = statistics.mean([rows[1][1].cpu_per_row, rows[2][1].cpu_per_row]) * 8
    total = 10_000
    t = Table(title=f"10,000 rig cases (80,000 runs), extrapolated from the fraction (load now {load()})")
    t.add_column("")
    t.add_column("value", justify="right")
    t.add_row("scaling 2 workers / 1 worker", f"{ratio:.2f}x (goal 1.7x; other users load the 2 cores)")
    t.add_row("wall time on 2 local workers", f"{total * per_case / 60:.1f} min (goal 10 min)")
    t.add_row("wall time per case (8 runs) in a worker, under this load", f"{cost_case:.2f} s")
    t.add_row("CPU time per case (8 runs)", f"{cpu_case:.2f} s")
    t.add_row("2 unloaded cores (by the CPU time)", f"{total * cpu_case / 2 / 60:.1f} min")
    t.add_row("64 workers (by the CPU time per case)", f"{total * cpu_case / 64 / 60:.1f} min")
    t.caption = "measured on a fraction and extrapolated linearly (the cases are independent); see docs/sweep.md"
    console.print(t)

    # the lambda-mu map of tune --map as a sweep (engine loopsim), a coarse grid extrapolated to 101 x 101
    from pservo.analysis.loopsim import Gains
    from pservo.sweep.maps import map_sweep

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                      silence_logs=logging.ERROR) as cluster:
        g = Gains(7.609, 29.365, 0.799, 0.011, 1.134)
        map_sweep("H", g, TS, -5.0, 5.0, 5, tmp / "warm.png", workers=None, scheduler=cluster.scheduler_address)
        t0 = time.perf_counter()
        map_sweep("H", g, TS, -5.0, 5.0, 21, tmp / "map.png", scheduler=cluster.scheduler_address)
        wall = time.perf_counter() - t0
    console.print(f"lambda-mu map on H as a sweep (loopsim engine, 2 workers): 21 x 21 in {wall:.1f} s -> "
                  f"101 x 101 about {wall * (101 / 21) ** 2 / 60:.1f} min (load {load()})")


if __name__ == "__main__":
    main()

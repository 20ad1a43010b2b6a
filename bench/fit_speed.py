"""Cost of the fits (issue 12: ``fit --model tf3`` took about 7 s).

Makes a step and a DFT identification run on the simulated rig (seed 7, the
README's), then times, in one process after a warm-up call (imports excluded):

- tf3 as before: scipy ``cont2discrete`` at every residual evaluation (the
  old ``_tf3_response``, kept here only for this comparison), BLAS threads
  as they come;
- tf3 now: the closed-form discretisation (``fit.tf3_discrete``), one BLAS thread;
- int and fo (with and without ``--delay``).

Each row is the median of 3. The difference between the old and new tf3
parameters is printed against their sigmas. Prints the load average: the
machine is shared.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from pservo.analysis import fit as F
from pservo.runner import run_identify
from pservo.store.runfile import open_run


def _old_tf3_response(p, r, ts, y0):
    from scipy import signal

    K, Tw, zeta, Tp = p
    den = np.polymul([Tw * Tw, 2 * zeta * Tw, 1.0], [Tp, 1.0])
    numd, dend, _ = signal.cont2discrete(([K], den), ts, method="zoh")
    return y0 + signal.lfilter(np.ravel(numd), dend, r - r[0])


def _median_time(fn, n=3):
    times, out = [], None
    for _ in range(n):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        step = open_run(run_identify("step", runs_dir=Path(tmp), seed=7).path)
        dft = open_run(run_identify("dft", runs_dir=Path(tmp), seed=9).path)
        F.fit_run(step, "tf3")  # warm-up: imports
        load0 = Path("/proc/loadavg").read_text().split()[:3]
        t_new, new = _median_time(lambda: F.fit_run(step, "tf3"))
        new_response, new_quiet = F._tf3_response, F._one_blas_thread
        import contextlib

        F._tf3_response, F._one_blas_thread = _old_tf3_response, contextlib.nullcontext
        try:
            t_old, old = _median_time(lambda: F.fit_run(step, "tf3"))
        finally:
            F._tf3_response, F._one_blas_thread = new_response, new_quiet
        rows = [("tf3 before (cont2discrete per evaluation)", t_old, old), ("tf3 now (closed form, 1 BLAS thread)",
                                                                            t_new, new)]
        for method in ("int", "fo"):
            for delay in (False, True):
                t, res = _median_time(lambda m=method, d=delay: F.fit_run(dft, m, delay=d))
                rows.append((f"{method}{' --delay' if delay else ''}", t, res))
        load1 = Path("/proc/loadavg").read_text().split()[:3]
    table = Table(title=f"fit cost (median of 3, s); load average {' '.join(load0)} -> {' '.join(load1)}")
    table.add_column("fit")
    table.add_column("time (s)", justify="right")
    table.add_column("fit %", justify="right")
    for name, t, res in rows:
        table.add_row(name, f"{t:.3f}", f"{res.fit_percent:.3f}")
    console = Console()
    console.print(table)
    z = {n: (new.parameters[n] - old.parameters[n]) / new.uncertainties[n] for n in new.parameters}
    console.print("tf3 now - before, in sigmas: " + ", ".join(f"{n} {v:+.2g}" for n, v in z.items()))


if __name__ == "__main__":
    main()

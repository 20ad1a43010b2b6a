"""Tuning speed and outcome: PID and FOPID on the paper's H(s) and H_FO(s)
(the four track references, valve +-5 V), and the cost of one loop simulation.

Goal (issue 6): FOPID tuning on the FO model in <= 20 s. Prints a table.
"""

from __future__ import annotations

import time

from rich.console import Console
from rich.table import Table

from pservo.analysis.loopsim import Loop
from pservo.analysis.tune import track_references, tune
from pservo.controllers import load_controller
from pservo.fractional import parse

TS = 1e-3
PLANTS = {
    "H": "2.325/(s*(0.000725*s^2+0.02704*s+1))",
    "H_FO": "2.317/(s*(0.00208*s^1.717+0.02287*s^0.978+1))",
}


def main() -> None:
    refs = track_references(TS)
    samples = sum(len(r) for r in refs.values())
    table = Table(title=f"tuning on the four track references ({samples} samples per evaluation), ts = 1 ms")
    for col in ("plant", "controller", "tuned C(s)", "cost start -> tuned", "simulations", "time (s)", "ms / simulation"):
        table.add_column(col, justify="left" if col in ("plant", "controller", "tuned C(s)") else "right")
    for name, expr in PLANTS.items():
        plant = parse(expr)
        loop = Loop(plant, TS)
        ctl = load_controller("fopid", TS)
        loop.ise(ctl, refs["sine"])  # compile and design once
        t0 = time.perf_counter()
        for _ in range(5):
            for r in refs.values():
                loop.ise(ctl, r)
        per_eval_ms = (time.perf_counter() - t0) / 5 * 1e3
        pid = tune(plant, "pid", refs, TS)
        table.add_row(name, "pid", pid.gains.expression(), f"{pid.cost_before:.3g} -> {pid.cost_after:.3g}",
                      str(pid.evaluations), f"{pid.seconds:.1f}", f"{per_eval_ms:.1f}")
        fo = tune(plant, "fopid", refs, TS)  # from a PID tuned first, as the paper
        table.add_row(name, "fopid (incl. its PID)", fo.gains.expression(),
                      f"{fo.cost_before:.3g} -> {fo.cost_after:.3g}", str(fo.evaluations), f"{fo.seconds:.1f}",
                      f"{per_eval_ms:.1f}")
    Console(width=200).print(table)


if __name__ == "__main__":
    main()

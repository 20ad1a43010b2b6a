"""The lambda-mu map of ``pservo tune --map`` as a sweep: the tuned gains with
lambda and mu on a fine grid (``--map-points`` each way), run on Dask with the
tuner's loop (engine loopsim); the results file stays beside the PNG for
``pservo report``."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np


def map_sweep(model_spec: str, gains, ts: float, u_min: float, u_max: float, points: int, png: Path, *,
              references=None, protocol=None, workers=None, scheduler=None, progress=None):
    """(lam, mu, values (len(mu), len(lam)), results path): the total ISE over the
    references at each grid point (inf where a row failed or ISE >= 1e6)."""
    from pservo.analysis.tune import TRACK_REFS, search_implementation
    from pservo.controllers import save_controller_file
    from pservo.sweep.engine import run_sweep
    from pservo.sweep.results import SweepResults
    from pservo.sweep.spec import parse_spec

    png = Path(png)
    ctl = png.with_name(png.stem + "-controller.toml")
    out = png.with_suffix(".h5")
    params = gains.params(ts, u_min, u_max, search_implementation("fopid"))
    save_controller_file(ctl, params.replace(type="fopid", lam=gains.lam, mu=gains.mu))
    lam = np.linspace(0.005, 1.0, points)
    mu = np.linspace(0.05, 1.95, points)
    data = {
        "device": f"model:{model_spec}", "controllers": [str(ctl.resolve())], "engine": "loopsim",
        "references": list(references or TRACK_REFS), "ts": ts, "samples": 1, "seed": 0,
        "vary": {"lam": {"dist": "grid", "values": lam.tolist()}, "mu": {"dist": "grid", "values": mu.tolist()}},
    }
    if protocol is not None:
        data["protocol"] = str(protocol)
    spec = parse_spec(data, png.with_name(png.stem + "-sweep.toml"))
    if out.exists():
        out.unlink()
    run_sweep(spec, out, workers=workers, scheduler=scheduler, progress=progress)
    res = SweepResults(out)
    total = np.zeros(res.n_cases)
    for i in range(res.n_rows):
        x = res.metrics["ise"][i] if res.row_status[i] == "complete" else math.inf
        total[res.case[i]] += x
    total[~np.isfinite(total) | (total >= 1e6)] = math.inf
    values = total.reshape(len(lam), len(mu)).T  # lam varies slowest (file order)
    return lam, mu, values, out

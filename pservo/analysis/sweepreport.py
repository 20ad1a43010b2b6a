"""Reports of sweep results (pservo.sweep.results): per controller and
reference the distribution of ISE (median, 90th and 99th percentiles, worst
case and its parameters), which controller wins in what share of the cases,
one record per row for JSON/CSV, and figures (ISE distributions side by
side; ISE against each varied parameter).

Percentiles: numpy's default linear interpolation between order statistics
(Hyndman and Fan 1996, definition 7), over the rows that completed. A case
where a controller's run failed or could not run counts as a loss for that
controller in the win share (its ISE is not comparable); a case every
controller failed has no winner and is counted apart.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: fields of each JSON/CSV record, before the varied parameters
FIELDS = ("case", "seed", "controller", "ref", "ise", "iae", "itae", "max_abs_error", "saturated_fraction",
          "status", "reason")


@dataclass
class Table:
    title: str
    columns: list
    rows: list


def _g(x, digits=4) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.{digits}g}"


def _params_text(res, case: int) -> str:
    parts = [f"{name}={res.case_values[name][case]:.4g}" for name in res.varied]
    return f"#{case}" + (": " + " ".join(parts) if parts else "")


def ise_stats(res, controller: int, ref: int) -> dict:
    """n, complete, failed (failed + error), median, p90, p99, worst ISE and its case, over complete rows."""
    sel = (res.controller == controller) & (res.ref == ref)
    status = res.row_status[sel]
    ise = res.metrics["ise"][sel]
    cases = res.case[sel]
    ok = (status == "complete") & np.isfinite(ise)
    out = {"n": int(sel.sum()), "complete": int(ok.sum()), "pending": int(np.sum(status == "pending")),
           "failed": int(np.sum((status != "complete") & (status != "pending")))}
    if ok.any():
        x = ise[ok]
        out["median"], out["p90"], out["p99"] = (float(v) for v in np.percentile(x, [50, 90, 99]))
        k = int(np.argmax(x))
        out["worst"], out["worst_case"] = float(x[k]), int(cases[ok][k])
    else:
        out.update(median=math.nan, p90=math.nan, p99=math.nan, worst=math.nan, worst_case=None)
    return out


def win_share(res, ref: int | None = None) -> dict:
    """controller name -> share of (case, reference) pairs where it had the lowest
    ISE (``ref`` None: over every reference); key None: pairs with no winner."""
    nc = len(res.controllers)
    counts = {name: 0 for name in res.controllers}
    counts[None] = 0
    refs = range(len(res.references)) if ref is None else [ref]
    total = 0
    for k in refs:
        ise = np.full((res.n_cases, nc), math.inf)
        seen = np.zeros((res.n_cases, nc), dtype=bool)
        sel = res.ref == k
        c, ctl = res.case[sel], res.controller[sel]
        ok = (res.row_status[sel] == "complete") & np.isfinite(res.metrics["ise"][sel])
        vals = np.where(ok, res.metrics["ise"][sel], math.inf)
        ise[c, ctl] = vals
        seen[c, ctl] = res.row_status[sel] != "pending"
        done = seen.all(axis=1)  # cases every controller has run
        best = np.argmin(ise, axis=1)
        nowin = ~np.isfinite(ise.min(axis=1))
        for i in np.nonzero(done)[0]:
            total += 1
            if nowin[i]:
                counts[None] += 1
            else:
                counts[res.controllers[best[i]]] += 1
    return {k: (v / total if total else math.nan) for k, v in counts.items()}


def tables(res) -> list[Table]:
    state = "" if res.status == "complete" else f" [{'interrupted' if res.interrupted else res.status}]"
    out = []
    for c, name in enumerate(res.controllers):
        t = Table(f"{name}: ISE (m^2 s) over {res.n_cases} cases of {Path(res.path).name}{state}",
                  ["ref", "ok", "failed", "median", "p90", "p99", "worst", "worst case"], [])
        for k, ref in enumerate(res.references):
            s = ise_stats(res, c, k)
            t.rows.append([ref, str(s["complete"]), str(s["failed"]) + (f" (+{s['pending']} pending)" if s["pending"] else ""),
                           _g(s["median"]), _g(s["p90"]), _g(s["p99"]), _g(s["worst"]),
                           _params_text(res, s["worst_case"]) if s["worst_case"] is not None else "-"])
        out.append(t)
    if len(res.controllers) > 1:
        t = Table("win share: lowest ISE on the same case", ["reference", *res.controllers, "no winner"], [])
        for k in [*range(len(res.references)), None]:
            share = win_share(res, k)
            t.rows.append(["all" if k is None else res.references[k],
                           *(f"{100 * share[n]:.1f} %" if math.isfinite(share[n]) else "-" for n in res.controllers),
                           f"{100 * share[None]:.1f} %" if math.isfinite(share[None]) else "-"])
        out.append(t)
    return out


def records(results: list) -> list[dict]:
    """One dict per row of every file: FIELDS, then each varied parameter by name, then ``file``."""
    out = []
    for res in results:
        for d in res.records():
            d["file"] = str(res.path)
            out.append(d)
    return out


def to_json(results: list) -> str:
    return json.dumps(records(results), indent=1)


def to_csv(results: list) -> str:
    recs = records(results)
    varied = []
    for res in results:
        varied += [v for v in res.varied if v not in varied]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=[*FIELDS, *varied, "file"], extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for d in recs:
        w.writerow({k: ("" if v is None else v) for k, v in d.items()})
    return buf.getvalue()


def figures(res, folder) -> list[Path]:
    """ISE distributions side by side (one panel per reference, a box per
    controller, log scale) and the sensitivity plot (ISE against each varied
    parameter, a panel per reference and parameter; failed runs as crosses
    at the top). Returns the paths."""
    from pservo.analysis.figures import _plt, _save

    plt = _plt()
    folder = Path(folder)
    stem = Path(res.path).stem
    written = []
    nr = len(res.references)
    fig, axes = plt.subplots(1, nr, figsize=(3.2 * nr + 1, 4), squeeze=False)
    for k, ref in enumerate(res.references):
        ax = axes[0][k]
        data, labels = [], []
        for c, name in enumerate(res.controllers):
            sel = (res.controller == c) & (res.ref == k) & (res.row_status == "complete")
            x = res.metrics["ise"][sel]
            x = x[np.isfinite(x) & (x > 0)]
            if x.size:
                data.append(x)
                labels.append(name)
        if data:
            ax.boxplot(data, whis=(1, 99))
            ax.set_xticks(range(1, len(labels) + 1), labels, rotation=20)
            ax.set_yscale("log")
        ax.set_title(ref)
        ax.set_ylabel("ISE (m^2 s)" if k == 0 else "")
    fig.suptitle(f"ISE over {res.n_cases} cases (box: quartiles, whiskers: 1st-99th percentile)")
    fig.tight_layout()
    written.append(_save(fig, folder / f"{stem}-ise.png"))
    if res.varied:
        nv = len(res.varied)
        fig, axes = plt.subplots(nr, nv, figsize=(3.4 * nv + 1, 2.8 * nr + 0.6), squeeze=False)
        for k, ref in enumerate(res.references):
            for j, name in enumerate(res.varied):
                ax = axes[k][j]
                for c, cname in enumerate(res.controllers):
                    sel = (res.controller == c) & (res.ref == k) & (res.row_status == "complete")
                    x = res.case_values[name][res.case[sel]]
                    y = res.metrics["ise"][sel]
                    ax.plot(x, y, ".", ms=3, alpha=0.6, label=cname)
                if np.any(res.metrics["ise"][res.ref == k] > 0):
                    ax.set_yscale("log")
                top = ax.get_ylim()[1]
                for c, cname in enumerate(res.controllers):  # failed runs: a cross at the top of the panel
                    bad = (res.controller == c) & (res.ref == k) & (res.row_status != "complete") & \
                          (res.row_status != "pending")
                    if bad.any():
                        ax.plot(res.case_values[name][res.case[bad]], np.full(int(bad.sum()), top), "x", ms=4,
                                label=f"{cname} failed", clip_on=False)
                if k == nr - 1:
                    ax.set_xlabel(name)
                if j == 0:
                    ax.set_ylabel(f"{ref}: ISE (m^2 s)")
                if k == 0 and j == nv - 1:
                    ax.legend(loc="best", fontsize=7)
        fig.suptitle("sensitivity: ISE against each varied parameter")
        fig.tight_layout()
        written.append(_save(fig, folder / f"{stem}-sensitivity.png"))
    return written

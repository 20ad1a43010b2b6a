"""``pservo demo``: the whole paper on the simulated rig, then its simulation study.

On one simulated rig (its friction state carries from run to run, as on the
real one): warm-up; step and DFT identification; the three fits (tf3, int,
fo); PID and FOPID tuning on the fitted fractional model; the four tracking
references with both tuned controllers. Then the paper's simulation study:
the four references on ``model:H`` and ``model:H_fo`` with the paper's PID and
FOPID (Table 1). Then a report (tables, figures) of it all.

Everything goes under one folder::

    OUT/runs/*.h5            every run file
    OUT/models/*.toml        the fitted models
    OUT/controllers/*.toml   the tuned controllers
    OUT/figures/*.png        track runs, step fit, Bode of the fits, ISE map
    OUT/report.md            the tables (also printed)

Progress: ``on_stage(index, total, text)`` before each stage, ``on_run`` the
runner's progress of the run going on. The library never prints.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from pservo.errors import PservoError, RunFailed

#: The paper's Table 1, simulation part: ref -> (H+PID, H+FOPID, H_FO+PID, H_FO+FOPID).
PAPER_TABLE1 = {
    "sine": (0.00451, 0.00016, 0.00452, 0.00016),
    "step": (0.01409, 0.01407, 0.01410, 0.01408),
    "ramp": (0.00119, 0.00005, 0.00119, 0.000045),
    "multistep": (0.01309, 0.01286, 0.01298, 0.01275),
}
#: The paper's Table 1, experiment on the rig: ref -> (PID, FOPID); None: not given.
PAPER_RIG = {"sine": (0.00142, 0.00029), "ramp": (0.00007, 0.00005), "multistep": (None, 0.00766)}
REFS = ("sine", "step", "ramp", "multistep")
#: The simulation study's controllers: the paper's PID and FOPID with the valve
#: limited to +-0.35 V (calibrations/laski/*-study.toml, where the choice is explained);
#: its references are the track protocol's defaults.
STUDY_CONTROLLERS = {"pid": "pid-study", "fopid": "fopid-study"}
#: Shorter tests of the fast configuration (s).
FAST_DURATIONS = {"sine": 4.0, "step": 1.4, "ramp": 1.4, "multistep": 6.0}


@dataclass
class DemoResult:
    out_dir: Path
    runs: list = field(default_factory=list)  #: run files, in order
    failed: list = field(default_factory=list)  #: (stage, message) of what did not complete
    fits: dict = field(default_factory=dict)  #: method -> FitResult
    tunes: dict = field(default_factory=dict)  #: controller -> TuneResult
    rig_ise: dict = field(default_factory=dict)  #: (ref, controller) -> ISE on the simulated rig
    sim_ise: dict = field(default_factory=dict)  #: (ref, plant, controller) -> ISE on the model
    seconds: float = 0.0
    summary_markdown: str = ""


def _stages(fast: bool) -> list[str]:
    return (["warm-up", "step identification", "DFT identification", "fits (tf3, int, fo)",
             "PID tuning", "FOPID tuning"]
            + [f"rig: {ref} with {c}" for ref in REFS for c in ("pid", "fopid")]
            + [f"simulation: {ref} on {p} with {c}" for ref in REFS for p in ("H", "H_fo") for c in ("pid", "fopid")]
            + ["report and figures"])


def run_demo(
    out_dir,
    *,
    seed: int | None = None,
    fast: bool = False,
    on_stage: Callable[[int, int, str], None] | None = None,
    on_run: Callable | None = None,
    rig_path: Path | None = None,
) -> DemoResult:
    """Run the demo into ``out_dir`` (see the module doc). ``fast``: 8 warm-up
    moves and shorter sine and multi-step tests. Returns what it made; a stage
    that fails is recorded in ``failed`` and the demo goes on where it can."""
    from pservo.analysis.fit import fit_run, to_model
    from pservo.analysis.tune import track_references, tune
    from pservo.controllers import save_controller_file
    from pservo.devices import open_device
    from pservo.runner import draw_seed, run_identify, run_track, run_warmup
    from pservo.store.modelfile import save_model_file
    from pservo.store.runfile import ensure_runs_dir, open_run

    t0 = time.perf_counter()
    out = Path(out_dir)
    runs_dir = ensure_runs_dir(out / "runs")
    for sub in ("models", "controllers", "figures"):
        ensure_runs_dir(out / sub)
    seed = draw_seed() if seed is None else int(seed)
    result = DemoResult(out_dir=out)
    stages = _stages(fast)
    step = iter(range(len(stages)))

    def stage(text: str) -> None:
        i = next(step)
        if on_stage is not None:
            on_stage(i, len(stages), text)

    common = dict(runs_dir=runs_dir, progress=on_run)
    dev = open_device("sim", rig_path, seed)
    try:
        stage(stages[0])
        r = run_warmup(device=dev, seed=seed, moves=8 if fast else None, **common)
        result.runs.append(r.path)
        stage(stages[1])
        r_step = run_identify("step", device=dev, seed=seed + 1, **common)
        result.runs.append(r_step.path)
        stage(stages[2])
        r_dft = run_identify("dft", device=dev, seed=seed + 2, **common)
        result.runs.append(r_dft.path)
        stage(stages[3])
        for method, run in (("tf3", r_step), ("int", r_dft), ("fo", r_dft)):
            try:
                # the paper's J (its first harmonics, where the loop crosses over, dominate): the
                # tuner's plant; a noise-weighted fit without a dead time bends to the band's top
                fit = fit_run(open_run(run.path), method, **({} if method == "tf3" else {"weighting": "paper"}))
            except (RunFailed, ValueError) as exc:
                result.failed.append((f"fit {method}", str(exc)))
                continue
            result.fits[method] = fit
            save_model_file(out / "models" / f"{method}.toml", to_model(fit, run.path.name))
        plant = result.fits.get("fo") or result.fits.get("int")
        controllers = {"pid": "pid", "fopid": "fopid"}
        refs = track_references(1e-3)
        if fast:  # the first 3 s of each reference, fewer simplex steps
            refs = {k: v[:3000] for k, v in refs.items()}
        for c in ("pid", "fopid"):
            stage(stages[4 if c == "pid" else 5])
            if plant is None:
                result.failed.append((f"tune {c}", "no fitted valve -> position model"))
                continue
            try:
                start = result.tunes["pid"].gains if c == "fopid" and "pid" in result.tunes else None
                tr = tune(plant.tf, c, refs, 1e-3, start=start, max_evals=100 if fast else 600)
            except RunFailed as exc:
                result.failed.append((f"tune {c}", str(exc)))
                continue
            result.tunes[c] = tr
            path = out / "controllers" / f"{c}-tuned.toml"
            save_controller_file(path, tr.params(1e-3, -5.0, 5.0))
            controllers[c] = str(path)
        for ref in REFS:
            for c in ("pid", "fopid"):
                stage(f"rig: {ref} with {c}")
                duration = FAST_DURATIONS[ref] if fast else None
                try:
                    r = run_track(ref, controllers[c], duration=duration, device=dev, seed=seed + 3, **common)
                except PservoError as exc:  # refused before it moved (e.g. where the piston is)
                    result.failed.append((f"rig {ref} {c}", str(exc)))
                    _bring_back(dev)
                    continue
                result.runs.append(r.path)
                if r.ok:
                    result.rig_ise[(ref, c)] = r.metrics.get("ise")
                else:
                    result.failed.append((f"rig {ref} {c}", f"{r.status}: {r.reason}"))
                    _bring_back(dev)
    finally:
        dev.close()
    for ref in REFS:
        for p in ("H", "H_fo"):
            for c in ("pid", "fopid"):
                stage(f"simulation: {ref} on {p} with {c}")
                duration = FAST_DURATIONS[ref] if fast else None
                r = run_track(ref, STUDY_CONTROLLERS[c], duration=duration, device=f"model:{p}", seed=seed + 4, **common)
                result.runs.append(r.path)
                if r.ok:
                    result.sim_ise[(ref, p, c)] = r.metrics.get("ise")
                else:
                    result.failed.append((f"simulation {ref} {p} {c}", f"{r.status}: {r.reason}"))
    stage(stages[-1])
    _report(result, out, fast, {r_step.path: ["tf3"], r_dft.path: ["int", "fo"]})
    result.seconds = time.perf_counter() - t0
    result.summary_markdown = _summary(result, fast)
    (out / "report.md").write_text(result.summary_markdown + "\n")
    return result


def _study_valve_v() -> float:
    from pservo.controllers import resolve_controller_params

    return resolve_controller_params(STUDY_CONTROLLERS["pid"]).u_max


def _bring_back(dev, target_m: float = 0.3, kp_v_per_m: float = 4.0, ts: float = 1e-3, seconds: float = 3.0) -> None:
    """After a failed run on the simulated rig (e.g. it left the soft limits and
    stopped there), move the piston back to ``target_m`` under a P loop with no
    run file, so that the demo's next test can start. Simulated device only:
    the soft limits are the runner's, and a real rig is never driven here."""
    if not getattr(dev, "virtual_clock", False):
        return
    centre = dev.valve.centre_v
    for _ in range(int(seconds / ts)):
        dev.command(centre + max(-1.0, min(1.0, kp_v_per_m * (target_m - dev.read().position))))
        dev.advance(ts)
    dev.centre()


def _report(result: DemoResult, out: Path, fast: bool, fitted: dict) -> None:
    from pservo.analysis import report
    from pservo.analysis.figures import ise_map_figure, report_figures
    from pservo.analysis.loopsim import Loop
    from pservo.analysis.tune import ise_map, track_references

    rows = report.rows_of(result.runs)
    (out / "report.json").write_text(report.to_json(rows) + "\n")
    fits = {path: [result.fits[m] for m in methods if m in result.fits] for path, methods in fitted.items()}
    # fast: figures of the rig runs only (the simulation study has 16 more)
    paths = [p for p, row in zip(result.runs, rows) if not (fast and str(row["plant"]).startswith("model:"))]
    report_figures(paths, out / "figures", fits=fits)
    fo = result.tunes.get("fopid")
    plant = result.fits.get("fo") or result.fits.get("int")
    if fo is not None and plant is not None:
        import numpy as np

        refs = track_references(1e-3)
        loop = Loop(plant.tf, 1e-3)
        points = 6 if fast else 12
        lam, mu = np.linspace(0.005, 1.0, points), np.linspace(0.05, 1.95, points)
        ise_map_figure(lam, mu, ise_map(loop, refs, fo.gains, lam, mu), out / "figures" / "ise-map.png",
                       best=(fo.gains.lam, fo.gains.mu))


def _g(x) -> str:
    return "-" if x is None else f"{x:.3g}"


def _summary(result: DemoResult, fast: bool) -> str:
    lines = [f"# pservo demo{' (fast)' if fast else ''}: {result.out_dir}", ""]
    if result.fits:
        lines += ["## Fitted models (simulated rig)", "", "| model | expression | fit % | J |", "| --- | --- | --- | --- |"]
        for m, f in result.fits.items():
            lines.append(f"| {m} | `{f.expression}` | {f.fit_percent:.2f} | {f.J:.3g} |")
        lines.append("")
    if result.tunes:
        lines += ["## Tuned controllers (on the fitted model, valve +-5 V)", "", "| controller | C(s) | cost before | cost after |",
                  "| --- | --- | --- | --- |"]
        for c, t in result.tunes.items():
            lines.append(f"| {c} | `{t.gains.expression()}` | {t.cost_before:.3g} | {t.cost_after:.3g} |")
        lines.append("")
    lines += ["## Simulation study beside the paper's Table 1", "",
              f"The paper's PID and FOPID on model:H and model:H_fo, valve +-{_study_valve_v()} V "
              "(`pid-study`, `fopid-study`); the track protocol's references.", "",
              "| reference | H+PID | H+FOPID | H_FO+PID | H_FO+FOPID | PID/FOPID (H, H_FO) | paper: H+PID | H+FOPID | H_FO+PID | H_FO+FOPID | paper ratios |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for ref in REFS:
        v = [result.sim_ise.get((ref, p, c)) for p in ("H", "H_fo") for c in ("pid", "fopid")]
        ratio = [(v[0] / v[1]) if v[0] and v[1] else None, (v[2] / v[3]) if v[2] and v[3] else None]
        paper = PAPER_TABLE1[ref]
        lines.append(f"| {ref} | " + " | ".join(_g(x) for x in v)
                     + f" | {_g(ratio[0])}, {_g(ratio[1])} | " + " | ".join(_g(x) for x in paper)
                     + f" | {paper[0] / paper[1]:.3g}, {paper[2] / paper[3]:.3g} |")
    lines += ["", "## Simulated rig: ISE (m^2 s) of the tuned controllers, and which won", "",
              "| reference | PID | FOPID | winner | paper's rig: PID | FOPID |", "| --- | --- | --- | --- | --- | --- |"]
    for ref in REFS:
        p, f = result.rig_ise.get((ref, "pid")), result.rig_ise.get((ref, "fopid"))
        win = "-" if p is None or f is None else ("FOPID" if f < p else "PID")
        paper = PAPER_RIG.get(ref, (None, None))
        lines.append(f"| {ref} | {_g(p)} | {_g(f)} | {win} | {_g(paper[0])} | {_g(paper[1])} |")
    if result.failed:
        lines += ["", "## Not completed", ""] + [f"- {s}: {m}" for s, m in result.failed]
    lines += ["", f"{len(result.runs)} runs in {result.out_dir / 'runs'}, figures in {result.out_dir / 'figures'}; "
              f"{result.seconds:.0f} s."]
    return "\n".join(lines)

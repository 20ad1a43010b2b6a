"""Figures of the paper, as PNG files (matplotlib, Agg back end: no display needed).

- :func:`track_figure`: reference and position, error, valve command of a
  track run (the paper's Figs. 7-13);
- :func:`warmup_figure`: position and reference, valve command of a warm-up
  run, its moves marked;
- :func:`step_fit_figure`: a step record and the fitted G(s) (Fig. 5);
- :func:`bode_figure`: measured harmonics Y_k / U_k and the fitted models;
- :func:`ise_map_figure`: ISE over the lambda-mu plane (Fig. 6);
- :func:`report_figures`: all that applies to a list of run files.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from pservo.errors import BadInput


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=110)
    except OSError as exc:
        raise BadInput(f"cannot write figure {path}: {exc.strerror or exc}") from None
    finally:
        _plt().close(fig)
    return path


def _fixed_layout(fig, height_in: float) -> None:
    """Margins for the report's 8-inch-wide time-series figures, fixed: tight_layout
    would draw the whole figure once more to measure it (about half of each
    figure's time, issue 12). Room for 6-character tick labels and one label line."""
    fig.subplots_adjust(left=0.1, right=0.98, top=1.0 - 0.35 / height_in, bottom=0.55 / height_in, hspace=0.12)


def _position_panel(ax, t, r, y) -> None:
    ax.plot(t, r, "k--", lw=1, label="reference")
    ax.plot(t, y, lw=1.2, label="position")
    ax.set_ylabel("position (m)")
    ax.legend(loc="best")


def track_figure(record, path) -> Path:
    plt = _plt()
    s = record.signals
    t, r, y, v = s["t"], s["reference"], s["position"], s["valve"]
    fig, ax = plt.subplots(3, 1, sharex=True, figsize=(8, 7))
    _position_panel(ax[0], t, r, y)
    ax[1].plot(t, (r - y) * 1e3, lw=1)
    ax[1].set_ylabel("error (mm)")
    ax[2].plot(t, v, lw=1)
    ax[2].set_ylabel("valve (V)")
    ax[2].set_xlabel("t (s)")
    w = record.attrs.get("test_window_s")
    if isinstance(w, (list, tuple)) and len(w) == 2:
        for a in ax:
            a.axvspan(w[0], w[1], color="0.93", zorder=0)
    title = f"{record.attrs.get('ref', 'track')}: {Path(record.path).name} ({record.status_text})"
    ise = record.metrics.get("ise")
    if ise is not None:
        title += f", ISE {float(ise):.3g} m^2 s"
    ax[0].set_title(title, fontsize=9)
    for a in ax:
        a.grid(True, alpha=0.3)
    _fixed_layout(fig, 7)
    return _save(fig, path)


def warmup_figure(record, path) -> Path:
    """Position and reference vs time, valve vs time of a warm-up run; each move's start marked."""
    plt = _plt()
    s = record.signals
    t, r, y, v = s["t"], s["reference"], s["position"], s["valve"]
    fig, ax = plt.subplots(2, 1, sharex=True, figsize=(8, 5.5))
    _position_panel(ax[0], t, r, y)
    ax[1].plot(t, v, lw=1)
    ax[1].set_ylabel("valve (V)")
    ax[1].set_xlabel("t (s)")
    moves = [e[0] for e in record.events_with("move")]
    for a in ax:
        for tm in moves:
            a.axvline(tm, color="0.75", lw=0.8, zorder=0)
        a.grid(True, alpha=0.3)
    title = f"warm-up: {Path(record.path).name} ({record.status_text}), {len(moves)} move(s)"
    ax[0].set_title(title, fontsize=9)
    _fixed_layout(fig, 5.5)
    return _save(fig, path)


def step_fit_figure(t, reference, position, yhat, fit_percent, expression, path) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(t, reference, "k--", lw=1, label="set point")
    ax.plot(t, position, lw=1.2, label="position (record)")
    ax.plot(t, yhat, lw=1.2, label=f"model, fit {fit_percent:.2f} %")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("position (m)")
    ax.set_title(f"step fit: G(s) = {expression}", fontsize=8)
    ax.legend(loc="best")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def bode_figure(harmonics, models: dict, path) -> Path:
    """``models``: label -> callable H(w) (rad/s -> complex)."""
    plt = _plt()
    w_meas = harmonics.w
    ratio = harmonics.ratio
    w = np.logspace(np.log10(w_meas.min() / 2), np.log10(w_meas.max() * 2), 400)
    fig, ax = plt.subplots(2, 1, sharex=True, figsize=(8, 6))
    ax[0].semilogx(w_meas, 20 * np.log10(np.abs(ratio)), "ko", ms=4, label="measured Y/U")
    ax[1].semilogx(w_meas, np.degrees(np.unwrap(np.angle(ratio))), "ko", ms=4)
    for label, h in models.items():
        hw = h(w)
        ax[0].semilogx(w, 20 * np.log10(np.abs(hw)), lw=1.2, label=label)
        ax[1].semilogx(w, np.degrees(np.unwrap(np.angle(hw))), lw=1.2)
    ax[0].set_ylabel("magnitude (dB, m/V)")
    ax[1].set_ylabel("phase (deg)")
    ax[1].set_xlabel("w (rad/s)")
    ax[0].legend(loc="best", fontsize=8)
    for a in ax:
        a.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def ise_map_figure(lam, mu, values, path, best=None) -> Path:
    """Heat map of ``values`` (shape (len(mu), len(lam))), log colour scale."""
    plt = _plt()
    from matplotlib.colors import LogNorm

    v = np.array(values, dtype=float)
    finite = v[np.isfinite(v) & (v > 0)]
    if finite.size == 0:
        raise BadInput("the ISE map has no finite value to draw")
    v = np.where(np.isfinite(v) & (v > 0), v, np.nan)
    fig, ax = plt.subplots(figsize=(7, 5))
    mesh = ax.pcolormesh(lam, mu, v, shading="nearest", norm=LogNorm(finite.min(), finite.max()), cmap="viridis")
    fig.colorbar(mesh, ax=ax, label="ISE (m^2 s, sum over references)")
    if best is not None:
        ax.plot([best[0]], [best[1]], "r*", ms=12, label=f"tuned (lambda {best[0]:.3g}, mu {best[1]:.3g})")
        ax.legend(loc="best", fontsize=8)
    ax.set_xlabel("lambda (order of the integral)")
    ax.set_ylabel("mu (order of the derivative)")
    ax.set_title("ISE over the lambda-mu plane (gains fixed)", fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def report_figures(paths, out_dir, fits: dict | None = None) -> list[Path]:
    """Every figure that applies to the runs: track and warm-up plots, step fits, Bode of the DFT fits.

    ``fits``: run path -> fit results already made (pservo.analysis.fit.fit_run),
    used instead of fitting again. Identification runs that cannot be fitted
    (interrupted, too short) are skipped."""
    # pservo.analysis.fit (scipy.signal, scipy.optimize) only for identification runs (start-up, issue 12)
    from pservo.errors import PservoError
    from pservo.store.runfile import open_run

    out_dir = Path(out_dir)
    written = []
    for p in paths:
        record = open_run(Path(p))
        stem = Path(p).stem
        if record.kind == "track" and len(record.signals.get("t", ())) > 1:
            from pservo.analysis.report import controller_label, plant_label, reference_label

            plant = plant_label(record).replace("model:", "")
            name = re.sub(r"[^A-Za-z0-9._+-]", "_", f"{stem}-{reference_label(record)}-{plant}-{controller_label(record)}")
            written.append(track_figure(record, out_dir / f"{name}.png"))
        elif record.kind == "warmup" and len(record.signals.get("t", ())) > 1:
            written.append(warmup_figure(record, out_dir / f"{stem}-moves.png"))
        elif record.kind == "identify-step":
            from pservo.analysis.fit import fit_run

            done = {f.method: f for f in (fits or {}).get(Path(p), [])}
            try:
                res = done.get("tf3") or fit_run(record, "tf3")
            except PservoError:
                continue
            e = res.extra
            written.append(step_fit_figure(e["t"], e["reference"], e["position"], e["yhat"], res.fit_percent,
                                           res.expression, out_dir / f"{stem}-step-fit.png"))
        elif record.kind == "identify-dft":
            from pservo.analysis.fit import fit_run
            from pservo.analysis.modelplots import dft_bode_figure

            done = {f.method: f for f in (fits or {}).get(Path(p), [])}
            try:  # a delay where the phase asks for one (fit.fit_run)
                fi = done.get("int") or fit_run(record, "int", delay="auto")
                fo = done.get("fo") or fit_run(record, "fo", delay="auto")
            except PservoError:
                continue
            written.append(dft_bode_figure({"int": fi, "fo": fo}, out_dir / f"{stem}-bode.png",
                                           title=f"{Path(p).name}: valve -> position", make_folder=True))
    return written

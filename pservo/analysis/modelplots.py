"""Figures of the model tools (``pservo response --plot``, ``pservo bode --plot``):
PNG files drawn with matplotlib's Agg back end (no display needed).

Pure: arrays in, a file out; nothing is computed here but the drawing.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pservo.errors import BadInput


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _write(fig, path) -> Path:
    path = Path(path)
    plt = _pyplot()
    try:
        if path.suffix.lower() != ".png":
            raise BadInput(f"plot file must end in .png, not {path.name!r}")
        if path.parent and not path.parent.is_dir():
            raise BadInput(f"folder of the plot file does not exist: {path.parent}")
        fig.savefig(path, dpi=110)
    except OSError as exc:
        raise BadInput(f"cannot write plot {path}: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)
    return path


def response_figure(t, y, path, title: str = "", ylabel: str = "y", input_kind: str = "step") -> Path:
    """y(t) against t (s) as a PNG at ``path``; the unit input is drawn for a step or ramp."""
    t, y = np.asarray(t, dtype=float), np.asarray(y, dtype=float)
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.0, 4.0), layout="constrained")
    if input_kind == "step":
        ax.plot(t, np.ones_like(t), color="0.6", lw=1.0, ls="--", label="input (unit step)")
    elif input_kind == "ramp":
        ax.plot(t, t, color="0.6", lw=1.0, ls="--", label="input (unit ramp)")
    ax.plot(t, np.where(np.isfinite(y), y, np.nan), lw=1.5, label="response")
    ax.set_xlabel("t (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return _write(fig, path)


def bode_figure(w, mag_db, phase_deg, path, title: str = "", impl=None, impl_label: str = "") -> Path:
    """Magnitude (dB) and phase (deg) against w (rad/s, log axis) as a PNG;
    ``impl`` = (mag_db, phase_deg) of an implementation drawn on top."""
    w = np.asarray(w, dtype=float)
    plt = _pyplot()
    fig, (top, bottom) = plt.subplots(2, 1, sharex=True, figsize=(7.0, 5.5), layout="constrained")
    top.semilogx(w, mag_db, lw=1.5, label="exact")
    bottom.semilogx(w, phase_deg, lw=1.5, label="exact")
    if impl is not None:
        top.semilogx(w, impl[0], lw=1.0, ls="--", label=impl_label or "implementation")
        bottom.semilogx(w, impl[1], lw=1.0, ls="--", label=impl_label or "implementation")
        top.legend(loc="best", fontsize=8)
    top.set_ylabel("magnitude (dB)")
    bottom.set_ylabel("phase (deg)")
    bottom.set_xlabel("w (rad/s)")
    top.set_title(title, fontsize=9)
    for ax in (top, bottom):
        ax.grid(True, which="both", alpha=0.3)
    return _write(fig, path)


def dft_bode_figure(fits, path, title: str = "", make_folder: bool = False) -> Path:
    """Bode plot of a DFT identification: every measured harmonic Y_k / U_k with its
    +-2 sigma bar (from the scatter between periods), the fitted band shaded, the
    harmonics outside it hollow (at the noise: not fitted), and each fitted model's
    prediction of Y/U (the sampled response with the held input, delay included).
    The measured phase is unwrapped from harmonic to harmonic, on the branch of
    the first model at the fundamental.

    ``fits``: label -> FitResult of int or fo fits of the same record
    (pservo.analysis.fit); the first one's harmonics and band are drawn
    (``make_folder``: create the folder of ``path``, as ``report --figures`` does)."""
    from pservo.analysis.dft import frf_relative_sigma
    from pservo.analysis.fit import predicted_ratio

    fits = dict(fits)
    if make_folder:
        try:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise BadInput(f"cannot write figure {path}: {exc.strerror or exc}") from None
    if not fits:
        raise BadInput("no fit to draw")
    first = next(iter(fits.values()))
    h_all = first.extra["all_harmonics"]
    band = first.quality["band_rad_s"]
    w_meas = h_all.w
    ratio = h_all.ratio
    s = frf_relative_sigma(h_all) / np.sqrt(2.0)  # relative sigma of |G| and sigma of arg G (rad)
    inside = (w_meas >= band[0] * (1 - 1e-12)) & (w_meas <= band[1] * (1 + 1e-12))
    w = np.logspace(np.log10(w_meas.min() / 2), np.log10(w_meas.max() * 1.2), 500)
    curves = {label: predicted_ratio(res, w) for label, res in fits.items()}
    ref_phase = np.degrees(np.unwrap(np.angle(next(iter(curves.values())))))
    mag = 20 * np.log10(np.abs(ratio))
    phase = np.degrees(np.unwrap(np.angle(ratio)))  # each harmonic on the branch nearest the one below
    phase += 360.0 * np.round((np.interp(np.log(w_meas[0]), np.log(w), ref_phase) - phase[0]) / 360.0)
    up = 20 * np.log10(1 + 2 * s)
    down = -20 * np.log10(np.clip(1 - 2 * s, 1e-3, None))  # the bar below, capped at 60 dB
    dphi = np.degrees(np.minimum(2 * s, np.pi))

    plt = _pyplot()
    fig, (top, bottom) = plt.subplots(2, 1, sharex=True, figsize=(8.0, 6.5), layout="constrained")
    for ax in (top, bottom):
        ax.axvspan(band[0], band[1], color="tab:green", alpha=0.08, lw=0)
    top.errorbar(w_meas[inside], mag[inside], yerr=[down[inside], up[inside]], fmt="ko", ms=3.5, lw=0.8,
                 capsize=1.5, label="measured Y/U, +-2 sigma (fitted)")
    top.errorbar(w_meas[~inside], mag[~inside], yerr=[down[~inside], up[~inside]], fmt="o", mfc="none",
                 color="0.55", ms=3.5, lw=0.6, capsize=1.0, label="measured, at the noise (not fitted)")
    bottom.errorbar(w_meas[inside], phase[inside], yerr=dphi[inside], fmt="ko", ms=3.5, lw=0.8, capsize=1.5)
    bottom.errorbar(w_meas[~inside], phase[~inside], yerr=dphi[~inside], fmt="o", mfc="none", color="0.55",
                    ms=3.5, lw=0.6, capsize=1.0)
    for (label, res), g in zip(fits.items(), curves.values()):
        q = res.quality
        text = (f"{label}: fit {res.fit_percent:.1f} %, in band max {q['max_gain_error_db']:.2g} dB / "
                f"{q['max_phase_error_deg']:.2g} deg, chi2/dof {q['chi2_per_dof']:.3g}\n  {res.expression}")
        top.semilogx(w, 20 * np.log10(np.abs(g)), lw=1.3, label=text)
        bottom.semilogx(w, np.degrees(np.unwrap(np.angle(g))), lw=1.3)
    top.set_xscale("log")
    top.set_ylabel("magnitude (dB)")
    bottom.set_ylabel("phase (deg)")
    bottom.set_xlabel("w (rad/s)")
    k0, k1 = first.quality["band_harmonics"]
    head = title or "DFT identification"
    top.set_title(f"{head}\nfitted band {band[0]:.3g}..{band[1]:.3g} rad/s (harmonics {k0}..{k1}, shaded); "
                  f"models drawn as the sampled response with the held input", fontsize=8.5)
    top.legend(loc="lower left", fontsize=6.5)
    lo = np.nanmin(np.r_[mag[inside], *(20 * np.log10(np.abs(g)) for g in curves.values())])
    top.set_ylim(max(lo, np.nanmin(mag)) - 15, np.nanmax(mag) + 10)
    for ax in (top, bottom):
        ax.grid(True, which="both", alpha=0.3)
    return _write(fig, path)

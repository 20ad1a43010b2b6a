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

"""The Nyquist figure of ``pservo nyquist``: L(jw) for w > 0 and its mirror,
the critical point -1, the unit circle (|L| = 1: gain crossovers) and the Ms
circle (centre -1, radius 1/Ms: the curve touches it where |1 + L| is least)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pservo.analysis.modelplots import _pyplot, _write


def nyquist_figure(h, path, ms: float, title: str = "") -> Path:
    h = np.asarray(h, dtype=complex)
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 6.0), layout="constrained")
    ax.plot(h.real, h.imag, lw=1.5, label="L(jw), w > 0")
    ax.plot(h.real, -h.imag, lw=1.0, ls="--", alpha=0.6, label="w < 0")
    phi = np.linspace(0, 2 * np.pi, 361)
    ax.plot(np.cos(phi), np.sin(phi), color="0.5", lw=0.8, label="unit circle")
    if np.isfinite(ms) and ms > 0:
        ax.plot(-1 + np.cos(phi) / ms, np.sin(phi) / ms, color="tab:red", lw=0.8, label=f"Ms circle (Ms = {ms:.3g})")
    ax.plot([-1], [0], "r+", ms=10)
    finite = h[np.isfinite(h)]
    # the region around -1 that decides stability; all of the curve if it is small
    reach = min(3.0, 1.1 * float(np.max(np.abs(finite)))) if finite.size else 3.0
    reach = max(reach, 1.0 + 2.0 / ms if np.isfinite(ms) and ms > 0 else 2.0, 1.5)
    ax.set_xlim(-reach, reach)
    ax.set_ylim(-reach, reach)
    ax.set_aspect("equal")
    ax.set_xlabel("Re L")
    ax.set_ylabel("Im L")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    import textwrap

    ax.set_title("\n".join(textwrap.wrap(title, 90)), fontsize=8)
    return _write(fig, path)

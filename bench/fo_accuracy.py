"""Accuracy and time of FO time responses: pservo's Laplace inversion, pservo's
time-stepping solvers, and the Python peers that are installed (python-control
with an Oustaloup approximation of every s^q, built here; the `fotf` package
needs Python >= 3.12 and is checked for).

References (independent of pservo): 1 - E_a(-t^a) by the Mittag-Leffler power
series at 50 digits (mpmath), every 10th sample of the [0, 5] s, 1 ms grid plus
the first 50; the paper's loop by mpmath's de Hoog inversion at 25 digits on 15
instants in [0, 1.4] s. Prints one table; takes about half a minute.
"""

from __future__ import annotations

import importlib.util
import math
import time
import warnings

import control
import mpmath as mp
import numpy as np
from rich.console import Console
from rich.table import Table

from pservo.fractional import parse
from pservo.fractional.solver import FOStepper, simulate_loop
from pservo.fractional.timeresp import step_response, zoh_response

H_FO = "2.317/(s*(0.00208*s^1.717+0.02287*s^0.978+1))"
C_FO = "7.609+29.365*s^-0.011+0.799*s^1.134"


def timed(fn, repeat=3):
    best, out = math.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return out, best


# references ---------------------------------------------------------------
def ml_step(a, ts):
    with mp.workdps(50):
        am = mp.mpf(a)
        tmax = mp.mpf(max(ts))
        coef, k = [], 0
        while True:
            c = 1 / mp.gamma(am * k + 1)
            coef.append(c)
            if k > 5 and c * tmax ** (am * k) < mp.mpf(10) ** -35:
                break
            k += 1
        coef.reverse()
        out = []
        for t in ts:
            z, acc = -(mp.mpf(t) ** am), mp.mpf(0)
            for c in coef:
                acc = acc * z + c
            out.append(float(1 - acc))
    return np.array(out)


def loop_laplace(s):
    h = mp.mpf("2.317") / (s * (mp.mpf("0.00208") * s ** mp.mpf("1.717") + mp.mpf("0.02287") * s ** mp.mpf("0.978") + 1))
    c = mp.mpf("7.609") + mp.mpf("29.365") * s ** mp.mpf("-0.011") + mp.mpf("0.799") * s ** mp.mpf("1.134")
    return h * c / (1 + h * c) / s


# peer: python-control with Oustaloup --------------------------------------
def oustaloup(gamma, w_low=1e-3, w_high=1e4, n=5):
    """Oustaloup's recursive approximation of s^gamma, -1 < gamma < 1, order 2n+1
    (A. Oustaloup et al., IEEE TCS-I 47 (2000) 25-39)."""
    k = np.arange(-n, n + 1)
    ratio = w_high / w_low
    zeros = -w_low * ratio ** ((k + n + 0.5 * (1 - gamma)) / (2 * n + 1))
    poles = -w_low * ratio ** ((k + n + 0.5 * (1 + gamma)) / (2 * n + 1))
    return control.zpk(zeros, poles, w_high**gamma)


def s_power(q, w_low=1e-3, w_high=1e4, n=5):
    """s^q as python-control tf: integer part exact, the rest Oustaloup."""
    whole = math.floor(q + 0.5)
    frac = q - whole
    s = control.tf([1, 0], [1])
    out = control.tf([1], [1]) if abs(frac) < 1e-12 else control.tf(oustaloup(frac, w_low, w_high, n))
    for _ in range(abs(whole)):
        out = out * s if whole > 0 else out / s
    return out


def peer_lag(a):
    return 1 / (s_power(a) + 1)


def peer_loop(*band):
    """The paper's loop in python-control's polynomial (tf) arithmetic, every s^q by Oustaloup."""
    s = control.tf([1, 0], [1])
    h = 2.317 / (s * (0.00208 * s_power(1.717, *band) + 0.02287 * s_power(0.978, *band) + 1))
    c = 7.609 + 29.365 * s_power(-0.011, *band) + 0.799 * s_power(1.134, *band)
    return control.feedback(h * c, 1)


def main() -> None:
    table = Table(title="FO time responses: max abs error against independent references, best-of-3 time")
    for col in ("case", "method", "max abs error", "time (s)"):
        table.add_column(col, justify="right" if col in ("max abs error", "time (s)") else "left")

    t = np.arange(5001) * 1e-3
    idx = np.union1d(np.arange(0, 5001, 10), np.arange(50))
    for a in (0.3, 0.5, 0.8, 1.2, 1.5, 1.8):
        case = f"step 1/(s^{a}+1), [0,5] s, 1 ms"
        tf = parse(f"1/(s^{a}+1)")
        ref = ml_step(a, t[idx])
        y, dt_s = timed(lambda: step_response(tf, t))
        table.add_row(case, "pservo timeresp (Talbot)", f"{np.max(np.abs(y[idx] - ref)):.1e}", f"{dt_s:.3f}")
        for method in ("gl", "bdf2"):
            y, dt_s = timed(lambda: FOStepper(tf, 1e-3, method).run(np.ones_like(t)), repeat=1)
            table.add_row("", f"pservo FOStepper {method}", f"{np.max(np.abs(y[idx] - ref)):.1e}", f"{dt_s:.3f}")
        try:
            sys = peer_lag(a)
            (_, y), dt_s = timed(lambda: control.step_response(sys, t), repeat=1)
            table.add_row("", "control + Oustaloup N=5", f"{np.max(np.abs(y[idx] - ref)):.1e}", f"{dt_s:.3f}")
        except Exception as exc:  # a peer failing is a result too
            table.add_row("", "control + Oustaloup N=5", f"failed: {type(exc).__name__}", "")

    # the paper's loop
    h, c = parse(H_FO), parse(C_FO)
    loop = (h * c).feedback()
    t = np.arange(1401) * 1e-3
    ridx = np.array([1, 3, 10, 20, 35, 50, 70, 100, 150, 220, 300, 450, 700, 1000, 1400])
    with mp.workdps(25):
        ref = np.array([float(mp.invertlaplace(loop_laplace, t[i], method="dehoog")) for i in ridx])
    case = "step H_FO C_FO/(1+H_FO C_FO), [0,1.4] s"
    y, dt_s = timed(lambda: step_response(loop, t))
    table.add_row(case, "pservo timeresp (Talbot)", f"{np.max(np.abs(y[ridx] - ref)):.1e}", f"{dt_s:.3f}")
    for method in ("gl", "bdf2"):
        y, dt_s = timed(lambda: FOStepper(loop, 1e-3, method).run(np.ones_like(t)), repeat=1)
        table.add_row("", f"pservo FOStepper {method} (closed loop)", f"{np.max(np.abs(y[ridx] - ref)):.1e}", f"{dt_s:.3f}")
    (y, _), dt_s = timed(lambda: simulate_loop(h, c, np.ones_like(t), 1e-3), repeat=1)
    table.add_row("", "pservo simulate_loop (sampled, ZOH)", f"{np.max(np.abs(y[ridx] - ref)):.1e}", f"{dt_s:.3f}")
    for band in ((1e-2, 1e3, 2), (1e-2, 1e3, 3), (1e-3, 1e4, 5)):
        label = f"control + Oustaloup N={band[2]} [{band[0]:g},{band[1]:g}]"
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # its overflow is reported as the error
                sys = peer_loop(*band)
                (_, y), dt_s = timed(lambda: control.step_response(sys, t), repeat=1)
            err = np.max(np.abs(y[ridx] - ref))
            table.add_row("", label, f"{err:.1e}" if np.isfinite(err) else "nan (overflow)", f"{dt_s:.3f}")
        except Exception as exc:
            table.add_row("", label, f"failed: {type(exc).__name__}", "")

    # speed: 14 s at 1 ms, and ZOH against python-control's exact discretisation
    t14 = np.arange(14001) * 1e-3
    _, dt_s = timed(lambda: step_response(loop, t14))
    table.add_row("step of the paper's loop, 14 s at 1 ms", "pservo timeresp", "(speed)", f"{dt_s:.3f}")
    rng = np.random.default_rng(1)
    u = rng.uniform(-1, 1, len(t14))
    hi = parse("2.325/(s*(0.000725*s^2+0.02704*s+1))")
    _, ref = control.forced_response(control.c2d(hi.to_control(), 1e-3, "zoh"), t14, u)
    y, dt_s = timed(lambda: zoh_response(hi, u, 1e-3))
    table.add_row("ZOH random input on H, 14 s at 1 ms", "pservo zoh_response vs control c2d+lsim", f"{np.max(np.abs(y - ref)):.1e}", f"{dt_s:.3f}")
    _, dt_s = timed(lambda: zoh_response(h, u, 1e-3))
    table.add_row("ZOH random input on H_FO, 14 s at 1 ms", "pservo zoh_response", "(speed)", f"{dt_s:.3f}")

    console = Console(width=140)
    console.print(table)
    fotf_here = importlib.util.find_spec("fotf") is not None
    console.print(f"peer `fotf`: {'installed' if fotf_here else 'not installed (needs Python >= 3.12)'}")


if __name__ == "__main__":
    main()

"""Accuracy and time of FO time responses: pservo's Laplace inversion, pservo's
time-stepping solvers, and the Python peers that are installed (python-control
with an Oustaloup approximation of every s^q, built here; the `fotf` package
needs Python >= 3.12 and is checked for).

References (independent of pservo): 1 - E_a(-t^a) by the Mittag-Leffler power
series at 50 digits (mpmath), every 10th sample of the [0, 5] s, 1 ms grid plus
the first 50; the paper's loop by mpmath's de Hoog inversion at 25 digits on 15
instants in [0, 1.4] s; repeated and clustered poles by the series of the
Prabhakar (three-parameter Mittag-Leffler) function at 60 digits.  A second
table: the time-stepping solver's cost against the number of steps, 1e3 to
1e6 (goal: linear, 1e6 steps of the paper's sampled loop within 10 s) and its
error against the exact responses at dt = 1e-3.  Prints the load average:
the machine is shared.  Takes a few minutes.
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


def prabhakar_step(a, g, lam, ts):
    """Step response of 1/(s^a + lam)^g: t^(a g) E^g_(a, a g + 1)(-lam t^a) (series, 60 digits)."""
    out = []
    with mp.workdps(60):
        a, lam = mp.mpf(a), mp.mpf(lam)
        for tt in ts:
            tt = mp.mpf(float(tt))
            z, total, k, poch = -lam * tt**a, mp.mpf(0), 0, mp.mpf(1)
            while True:
                term = poch * z**k / (mp.factorial(k) * mp.gamma(a * k + a * g + 1))
                total += term
                if k > 10 and abs(term) < mp.mpf(10) ** -40 * max(1, abs(total)):
                    break
                poch *= g + k
                k += 1
            out.append(float(tt ** (a * g) * total))
    return np.array(out)


def cluster_step(a, lam2, ts):
    """Step response of 1/((s^a+1)(s^a+lam2)) as one series (60 digits)."""
    out = []
    with mp.workdps(60):
        a, lam2 = mp.mpf(a), mp.mpf(lam2)
        e = lam2 - 1
        for tt in ts:
            z, total, k = mp.mpf(float(tt)) ** a, mp.mpf(0), 0
            while True:
                term = (-z) ** k * (1 - lam2**k) / e / mp.gamma(a * k + a + 1)
                total += term
                if k > 10 and abs(term) < mp.mpf(10) ** -40:
                    break
                k += 1
            out.append(float(z * total))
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
            for start in ("exact", "none"):  # exact: the step's response from the inversion (a step is then exact)
                y, dt_s = timed(lambda: FOStepper(tf, 1e-3, method, start=start).run(np.ones_like(t)), repeat=1)
                table.add_row("", f"pservo FOStepper {method}, start={start}", f"{np.max(np.abs(y[idx] - ref)):.1e}", f"{dt_s:.3f}")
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
        y, dt_s = timed(lambda: FOStepper(loop, 1e-3, method, start="none").run(np.ones_like(t)), repeat=1)
        table.add_row("", f"pservo FOStepper {method} (closed loop, start=none)", f"{np.max(np.abs(y[ridx] - ref)):.1e}", f"{dt_s:.3f}")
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

    # repeated and clustered fractional poles (issue 11)
    t = np.arange(5001) * 1e-3
    pick = np.r_[np.arange(1, 5001, 97), np.arange(1380, 1420, 3), 5000]
    for a, g in ((1.5, 2), (1.8, 2), (1.9, 2), (1.5, 3), (1.9, 3)):
        case = f"step 1/(s^{a}+1)^{g}, [0,5] s"
        y, dt_s = timed(lambda: step_response(parse(f"1/(s^{a}+1)^{g}"), t), repeat=1)
        table.add_row(case, "pservo timeresp (Laurent parts)", f"{np.max(np.abs(y[pick] - prabhakar_step(a, g, 1.0, t[pick]))):.1e}", f"{dt_s:.3f}")
    for e in (1e-3, 1e-4, 1e-5):
        lam2 = 1.0 + e
        case = f"step 1/((s^1.5+1)(s^1.5+1+{e:g})), [0,5] s"
        y, dt_s = timed(lambda: step_response(parse(f"1/((s^1.5+1)*(s^1.5+{lam2!r}))"), t), repeat=1)
        table.add_row(case, "pservo timeresp (cluster expansion)", f"{np.max(np.abs(y[pick] - cluster_step(1.5, lam2, t[pick]))):.1e}", f"{dt_s:.3f}")

    console = Console(width=140)
    console.print(table)
    console.print(solver_table())
    console.print(f"load average: {open('/proc/loadavg').read().strip()}")
    fotf_here = importlib.util.find_spec("fotf") is not None
    console.print(f"peer `fotf`: {'installed' if fotf_here else 'not installed (needs Python >= 3.12)'}")


def solver_table() -> Table:
    """Cost of the time-stepping solver against the number of steps (dt = 1 ms)."""
    from pservo.fractional.solver import ZOHStepper
    from pservo.fractional.timeresp import ramp_response

    table = Table(title="time-stepping solver: cost against steps (dt = 1 ms), error against exact responses")
    for col in ("case", "steps", "time (s)", "us/step", "max abs error"):
        table.add_column(col, justify="left" if col == "case" else "right")
    h, c = parse(H_FO), parse(C_FO)
    simulate_loop(h, c, np.ones(300), 1e-3, -5.0, 5.0)  # compile once
    for n in (1_000, 10_000, 100_000, 1_000_000):
        t0 = time.perf_counter()
        simulate_loop(h, c, np.ones(n), 1e-3, -5.0, 5.0)
        dt_s = time.perf_counter() - t0
        table.add_row("paper's sampled loop, valve limits +-5 V (simulate_loop)", f"{n:.0e}", f"{dt_s:.2f}", f"{1e6 * dt_s / n:.1f}", "")
    # the fast sums against the direct O(n^2) sums of the same loop
    n = 4000
    y_fast, u_fast = simulate_loop(h, c, np.ones(n), 1e-3, -5.0, 5.0)
    a = np.zeros(n + 1)
    from pservo.fractional.solver import _operator
    from pservo.fractional.timeresp import zoh_pulse_response

    a, b, g = _operator(c.den, n, 1e-3, "bdf2"), _operator(c.num, n, 1e-3, "bdf2"), zoh_pulse_response(h, n + 1, 1e-3)
    y, u, e, v = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
    for m in range(n):
        y[m] = float(np.sum(g[m:0:-1] * u[:m])) if m else 0.0
        e[m] = 1.0 - y[m]
        v[m] = (float(np.sum(b[m::-1] * e[: m + 1])) - float(np.sum(a[m:0:-1] * v[:m]))) / a[0]
        u[m] = min(max(v[m], -5.0), 5.0)
    table.add_row("  same loop, fast sums vs direct O(n^2) sums", f"{n}", "", "", f"{np.max(np.abs(y_fast - y)):.1e}")
    for a_ in (0.5, 1.5):
        tf = parse(f"1/(s^{a_}+1)")
        for n in (1_000, 10_000, 100_000):
            tt = np.arange(n) * 1e-3
            t0 = time.perf_counter()
            y = FOStepper(tf, 1e-3).run(tt)
            dt_s = time.perf_counter() - t0
            err = np.max(np.abs(y - ramp_response(tf, tt))) if n <= 100_000 else float("nan")
            table.add_row(f"FOStepper bdf2, ramp into 1/(s^{a_}+1) (Python per step)", f"{n:.0e}", f"{dt_s:.2f}", f"{1e6 * dt_s / n:.1f}", f"{err:.1e}")
        y = FOStepper(tf, 1e-3).run(np.ones(5001))
        table.add_row(f"FOStepper bdf2, step into 1/(s^{a_}+1): y(0) = {y[0]:g}", "5e3", "", "", f"{np.max(np.abs(y - step_response(tf, np.arange(5001) * 1e-3))):.1e}")
    z = ZOHStepper(h, 1e-3)
    rng = np.random.default_rng(2)
    u = rng.uniform(-1, 1, 100_000)
    t0 = time.perf_counter()
    out = np.array([z.step(x) for x in u])
    dt_s = time.perf_counter() - t0
    ref = zoh_response(h, u, 1e-3)
    table.add_row("ZOHStepper on H_FO, random held input (vs FFT of exact pulses)", "1e5", f"{dt_s:.2f}", f"{1e6 * dt_s / len(u):.1f}", f"{np.max(np.abs(out[:-1] - ref[1:])):.1e}")
    return table


if __name__ == "__main__":
    main()

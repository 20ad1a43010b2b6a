"""The real-time controllers: accuracy of the discrete C_FO(z) against the ideal
C_FO(jw), and the cost of one ``update`` in CPython, per implementation.

    .venv/bin/python bench/controller.py

Accuracy: the paper's C_FO(s) = 7.609 + 29.365 s^-0.011 + 0.799 s^1.134 at
ts = 1 ms, worst magnitude (dB) and phase (deg) error from 0.1 to 300 rad/s
(1000 log-spaced points); goal (issue 3) 0.1 dB and 0.5 deg. "Nyquist gain"
is |C(z = -1)| over |C_FO(j pi/ts)|, and "noise V rms" the command's rms for
white measurement noise of 0.01 mm rms (the paper's sensor accuracy), the
rms of |C(e^{jw ts})| over [0, pi/ts] times 1e-5 m: the price paid above the band.

Cost: median of 200 blocks of 50 updates each, after 1 s and after 100 s of
samples (1,000 and 100,000 updates); goal median <= 3 us and the same at 100 s.
The full-memory Grunwald-Letnikov form shows why it is not used: its cost
grows with the history (the Grunwald-Letnikov states at 100 s, their input
histories, are preloaded rather than run, to keep the bench short).

In the loop: the sampled loop with the FO plant H_FO (exact ZOH from the
plant's step response, pservo.fractional.timeresp) against the ideal
continuous loop, unit step, over [0, 1.4] s; goal gap <= 0.02. The shipped
fopid is matched to H_FO (``loop_plant``, pservo.controllers.redesign: one
gain trim within 0.05 dB); "plain fit" is the same without the trim.
"""

from __future__ import annotations

import math
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pservo.controllers import ControllerParams, Implementation, SumOfPowersController, load_controller  # noqa: E402
from pservo.controllers.realise import design_operator  # noqa: E402

TS = 1e-3
FOPID = dict(type="fopid", kp=7.609, ki=29.365, lam=0.011, kd=0.799, mu=1.134, ts=TS)

CASES = [
    ("fit order 8 cap 4 (default)", Implementation()),
    ("fit order 6 cap 4", Implementation(order=6)),
    ("fit order 10 cap 4", Implementation(order=10)),
    ("fit order 8 cap 2", Implementation(high_gain_cap=2.0)),
    ("oustaloup order 9", Implementation(method="oustaloup", order=9)),
    ("oustaloup order 15, band 1e-3..1e4", Implementation(method="oustaloup", order=15, w_low=1e-3, w_high=3000.0)),
    ("refined-oustaloup order 9", Implementation(method="refined-oustaloup", order=9)),
    ("grunwald-letnikov memory 1000", Implementation(method="grunwald-letnikov", memory=1000)),
    ("grunwald-letnikov full memory", Implementation(method="grunwald-letnikov", memory=0)),
]


def ideal(w):
    return 7.609 + 29.365 * (1j * w) ** -0.011 + 0.799 * (1j * w) ** 1.134


def accuracy_table() -> None:
    w = np.logspace(-1, math.log10(300.0), 1000)
    print("Accuracy of the discrete FOPID at ts = 1 ms, 0.1..300 rad/s (goal 0.1 dB, 0.5 deg)")
    print(
        f"{'implementation':44s} {'states':>6s} {'max dB':>8s} {'max deg':>8s} {'Nyquist gain':>12s} "
        f"{'noise V rms':>11s} {'design s':>9s}"
    )
    w_all = np.linspace(1e-3, math.pi / TS, 20001)
    for label, impl in CASES:
        design_operator.cache_clear()
        t0 = time.perf_counter()
        c = SumOfPowersController(ControllerParams(**FOPID, implementation=impl))
        h = c.discrete_freqresp(w)
        t_design = time.perf_counter() - t0
        ratio = h / ideal(w)
        mag = np.max(np.abs(20 * np.log10(np.abs(ratio))))
        ph = np.max(np.abs(np.degrees(np.angle(ratio))))
        wn = np.array([math.pi / TS * (1 - 1e-9)])
        nyq = abs(c.discrete_freqresp(wn)[0]) / abs(ideal(wn)[0])
        noise = math.sqrt(np.mean(np.abs(c.discrete_freqresp(w_all)) ** 2)) * 1e-5
        states = c.describe()["states"] if impl.memory != 0 else "grows"
        print(f"{label:44s} {states!s:>6s} {mag:8.4f} {ph:8.3f} {nyq:12.2f} {noise:11.3f} {t_design:9.3f}")
    c = load_controller("fopid")
    ratio = c.discrete_freqresp(w) / ideal(w)
    print(
        f"{'shipped fopid (fit + loop trim ' + format(c.loop_match.gain_db, '.3f') + ' dB)':44s} {c.describe()['states']:>6d} "
        f"{np.max(np.abs(20 * np.log10(np.abs(ratio)))):8.4f} {np.max(np.abs(np.degrees(np.angle(ratio)))):8.3f}"
    )
    c = load_controller("pid")
    ratio = c.discrete_freqresp(w) / (6.786 + 0.07022 / (1j * w) + 0.0216 * 1j * w)
    print(
        f"{'pid (tustin, filter 1000 rad/s)':44s} {c.describe()['states']:>6d} "
        f"{np.max(np.abs(20 * np.log10(np.abs(ratio)))):8.4f} {np.max(np.abs(np.degrees(np.angle(ratio)))):8.3f}"
    )
    print()


def _median_update_us(c, history: int, preload_gl: bool = False) -> float:
    c.reset()
    rng = np.random.default_rng(1)
    e = (0.01 * np.sin(np.arange(history + 10_000) * 0.003) + rng.normal(0, 1e-4, history + 10_000)).tolist()
    if preload_gl:  # the state after `history` samples: the (capped) input history
        for op in c.operators:
            keep = history if op.design.full_memory else min(history, len(op.w) - 1)
            op.hist = e[:keep]
    else:
        for k in range(history):
            c.update(e[k], 0.0)
    update = c.update
    blocks = []
    base = history
    n_blocks, per = (200, 50) if not preload_gl or history < 10_000 else (10, 5)
    for b in range(n_blocks):
        xs = e[base + b * per : base + (b + 1) * per]
        t0 = time.perf_counter()
        for x in xs:
            update(x, 0.0)
        blocks.append((time.perf_counter() - t0) / per)
    return statistics.median(blocks) * 1e6


def cost_table() -> None:
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"Cost of one update in CPython (median of blocks; goal <= 3 us, constant); load average {load:.1f} on {os.cpu_count()} CPUs")
    print(f"{'implementation':38s} {'after 1 s':>10s} {'after 100 s':>12s}")
    rows = [
        ("fopid fit order 8 (default)", Implementation(), False),
        ("fopid refined-oustaloup order 9", Implementation(method="refined-oustaloup", order=9), False),
        ("fopid grunwald-letnikov memory 1000", Implementation(method="grunwald-letnikov", memory=1000), True),
        ("fopid grunwald-letnikov full memory", Implementation(method="grunwald-letnikov", memory=0), True),
    ]
    for label, impl, preload in rows:
        c = SumOfPowersController(ControllerParams(**FOPID, implementation=impl))
        t1 = _median_update_us(c, 1000, preload)
        t100 = _median_update_us(c, 100_000, preload)
        print(f"{label:38s} {t1:8.2f} us {t100:10.2f} us")
    c = load_controller("pid")
    print(f"{'pid (tustin)':38s} {_median_update_us(c, 1000):8.2f} us {_median_update_us(c, 100_000):10.2f} us")
    t0 = time.perf_counter()
    for k in range(1000):
        SumOfPowersController(ControllerParams(**dict(FOPID, kp=7.0 + k * 1e-3)))
    print(f"construction from parameters (gains changed, design cached): {(time.perf_counter() - t0) * 1e3:.3f} us")
    print()


def sampled_step(ctrl, plant_step: np.ndarray) -> np.ndarray:
    """The sampled loop's unit-step response at the sample instants: the plant
    driven by the held commands, y(kT) = sum_{j<k} (u_j - u_{j-1}) S((k - j) T),
    exact for a ZOH input given the plant's step response S."""
    n = len(plant_step)
    du = np.zeros(n)
    y = np.zeros(n)
    u_prev = 0.0
    ctrl.reset()
    for k in range(n):
        y[k] = float(np.dot(du[:k], plant_step[k:0:-1])) if k else 0.0
        u = ctrl.update(1.0, y[k])
        du[k] = u - u_prev
        u_prev = u
    return y


def loop_table() -> None:
    try:
        from pservo.fractional.timeresp import step_response
    except ImportError:
        print("In the loop: pservo.fractional.timeresp is not available: gap not measured")
        return
    from pservo.fractional import parse

    plant = parse("2.317/(s*(0.00208*s^1.717+0.02287*s^0.978+1))")
    print("In the loop: FO plant H_FO, unit step, [0, 1.4] s, no output limits (goal gap <= 0.02 at 1 ms)")
    print(f"{'controller':44s} {'ts':>8s} {'max |y_sampled - y_ideal|':>26s} {'at t':>8s}")
    rows = []
    for ts in (1e-3, 2e-3, 5e-4):
        rows += [("fopid (shipped: fit + loop trim)", "fopid", ts, True), ("fopid (plain fit)", "fopid", ts, False)]
    for label, spec, ts, trim in rows + [("pid (tustin)", "pid", 1e-3, False)]:
        n = int(round(1.4 / ts)) + 1
        t = np.arange(n) * ts
        c = load_controller(spec, ts=ts)
        impl = c.params.implementation if trim else c.params.implementation.operators_only()
        c = SumOfPowersController(c.params.replace(u_min=-1e12, u_max=1e12, implementation=impl))
        if trim:
            label = f"{label[:-1]} {c.loop_match.gain_db:.3f} dB)"
        try:
            plant_step = np.asarray(step_response(plant, t), dtype=float)
            y_ideal = np.asarray(step_response((c.ideal_tf() * plant).feedback(), t), dtype=float)
        except Exception as exc:  # report, do not hide: the ideal loop could not be computed
            print(f"{label:44s} {ts:8.0e} {'n/a: ' + str(exc)[:60]:>26s}")
            continue
        gap = np.abs(sampled_step(c, plant_step) - y_ideal)
        print(f"{label:44s} {ts:8.0e} {gap.max():26.4f} {t[gap.argmax()]:8.3f}")
    print()


if __name__ == "__main__":
    accuracy_table()
    cost_table()
    loop_table()

"""The simulated rig's kernel as numba functions (see :mod:`pservo.devices.sim.kernel`,
which chooses between these and their ahead-of-time build, :mod:`pservo.devices.sim.aot`).
This file is the kernel's source: the ahead-of-time build compiles the same functions."""

from __future__ import annotations

import math

from numba import njit

from pservo.devices.sim.kernel import (  # noqa: F401 (the layouts, by name)
    A_IN, A_OUT, A_WORK, AREA, B, CCOLD, CLK, CMAX, DW, DWELL, DWG, DWT, E, FC, FLOWK, FS, G, LOAD, MASS, P1, P2, PA,
    PHI_RL, PS, RL, RT, SD, STROKE, STUCK, T, TANH_G, TAU, V, V0, VISC, VS, VSTICK, VSTOP, W, WV, X, ZV, S,
)


@njit(cache=True)
def _edge_flow(c, pa, pb, par):
    if pa >= pb:
        up, down, sign = pa, pb, 1.0
    else:
        up, down, sign = pb, pa, -1.0
    if up <= 0.0:
        return 0.0
    r = down / up
    b, rl = par[B], par[RL]
    if r <= b:
        f = 1.0
    elif r <= rl:
        z = (r - b) / (1.0 - b)
        f = math.sqrt(1.0 - z * z)
    elif r < 1.0:
        f = par[PHI_RL] * (1.0 - r) / (1.0 - rl)
    else:
        f = 0.0
    return sign * c * par[FLOWK] * up * f


@njit(cache=True)
def _chamber_rate(p_ch, volume, volume_rate, q_supply, q_exhaust, par):
    q = q_supply - q_exhaust
    alpha = par[A_IN] if q > 0.0 else par[A_OUT]
    return par[RT] / volume * alpha * q - par[A_WORK] * p_ch * volume_rate / volume


@njit(cache=True)
def advance(st, par, u, n, h):
    """Advance the state vector ``st`` in place by n sub-steps of h (s) with the
    normalised valve input u held (see the reference module for each step).
    Returns (x, t, p1, p2) after the step, to spare the caller array look-ups."""
    wv, zv = par[WV], par[ZV]
    x, v, p1, p2, s, sd, w, stuck, dwell, t = st[X], st[V], st[P1], st[P2], st[S], st[SD], st[W], st[STUCK], st[DWELL], st[T]
    area, m, visc = par[AREA], par[MASS], par[VISC]
    for _ in range(n):
        # spool
        sd += h * (wv * wv * (u - s) - 2.0 * zv * wv * sd)
        s += h * sd
        # opening and edge conductances
        sa = min(abs(s), 1.0)
        if par[G] < 1e-9:
            a = sa
        else:
            a = math.tanh(par[G] * sa) / par[TANH_G]
        c_open = par[CMAX] * a + par[CLK]
        c_leak = par[CLK]
        if s >= 0.0:
            c_s1, c_2e, c_s2, c_1e = c_open, c_open, c_leak, c_leak
        else:
            c_s1, c_2e, c_s2, c_1e = c_leak, c_leak, c_open, c_open
        # pressures
        vol1 = par[V0] + area * x
        vol2 = par[V0] + area * (par[STROKE] - x)
        dp1 = _chamber_rate(p1, vol1, area * v, _edge_flow(c_s1, par[PS], p1, par), _edge_flow(c_1e, p1, par[PA], par), par)
        dp2 = _chamber_rate(p2, vol2, -area * v, _edge_flow(c_s2, par[PS], p2, par), _edge_flow(c_2e, p2, par[PA], par), par)
        p1 += h * dp1
        p2 += h * dp2
        # piston with Karnopp friction
        f_net = area * (p1 - p2) - par[LOAD]
        k = 1.0 + par[CCOLD] * w
        fs = par[FS] * k
        fc = par[FC] * k
        if stuck != 0.0:
            dwell += h
            breakaway = fs * (1.0 + par[DWG] * dwell / (dwell + par[DWT]))
            into_stop = (x <= 0.0 and f_net < 0.0) or (x >= par[STROKE] and f_net > 0.0)
            if abs(f_net) > breakaway and not into_stop:
                stuck = 0.0
                dwell = 0.0
                v = h * (f_net - math.copysign(fs, f_net)) / (m + h * visc)
        else:
            v_old = v
            z2 = (v_old / par[VS]) ** 2
            # exp(-z2) < 1e-30 changes nothing in double precision: skip it
            stribeck = (fs - fc) * math.exp(-z2) if z2 < 69.0 else 0.0
            coulomb = math.copysign(1.0, v_old) * (fc + stribeck)
            v_new = (m * v_old + h * (f_net - coulomb)) / (m + h * visc)
            if v_new * v_old < 0.0 or abs(v_new) < par[VSTICK]:
                if abs(f_net) <= fs:
                    stuck = 1.0
                    dwell = 0.0
                    v_new = 0.0
                elif v_new * v_old < 0.0:
                    v_new = h * (f_net - math.copysign(fs, f_net)) / (m + h * visc)
            v = v_new
        x += h * v
        # end stops
        stroke = par[STROKE]
        if x <= 0.0 or x >= stroke:
            x = min(max(x, 0.0), stroke)
            if (x == 0.0 and v < 0.0) or (x == stroke and v > 0.0):
                v = -par[E] * v
            push = -f_net if x == 0.0 else f_net
            if abs(v) < par[VSTOP] or (push > 0.0 and abs(v) * m <= h * push):
                v = 0.0
                if stuck == 0.0:
                    stuck = 1.0
                    dwell = 0.0
        # cold state
        if stuck != 0.0:
            w += h * (1.0 - w) / par[TAU]
        else:
            w -= h * w * abs(v) / par[DW]
        t += h
    st[X], st[V], st[P1], st[P2], st[S], st[SD], st[W], st[STUCK], st[DWELL], st[T] = x, v, p1, p2, s, sd, w, stuck, dwell, t
    return x, t, p1, p2

"""The fast kernel of the simulated rig: the sub-steps of
:mod:`pservo.devices.sim.reference`, compiled with numba.

Method and accuracy: identical to the reference (fixed explicit sub-steps,
0.1 ms by default, same order of operations); the two agree to rounding
(tested to 1e-9 m on positions over a simulated second; measured 3e-16 m).
The one shortcut: the Stribeck term (Fs' - Fc') exp(-(v/vs)^2) is skipped
where exp(-(v/vs)^2) < 1e-30, which changes no result in double precision. The state and the
parameters travel as float64 arrays so that a call from Python costs well
under a microsecond of dispatch; ``cache=True`` keeps the compiled code on disk
so that start-up after the first run stays quick.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from pservo.devices.sim.params import SimParams
from pservo.devices.sim.reference import SimState

# state vector layout
X, V, P1, P2, S, SD, W, STUCK, DWELL, T = range(10)
STATE_SIZE = 10

# parameter vector layout (derived values precomputed)
(
    PS, PA, RT, AREA, STROKE, V0, MASS, LOAD, WV, ZV, G, TANH_G, CMAX, B, RL, PHI_RL, CLK, FLOWK,
    A_IN, A_OUT, A_WORK, FS, FC, VS, VISC, VSTICK, CCOLD, DW, TAU, DWG, DWT, E, VSTOP,
) = range(33)  # fmt: skip
PAR_SIZE = 33


def pack_params(p: SimParams) -> np.ndarray:
    """The parameter vector of the kernel (SI units, derived values included)."""
    b, rl = p.critical_ratio, p.laminar_ratio
    par = np.zeros(PAR_SIZE)
    par[PS], par[PA] = p.supply_pa, p.p_atm_pa
    par[RT] = p.gas_constant_j_kg_k * p.temperature_k
    par[AREA], par[STROKE], par[V0] = p.area_m2, p.stroke_m, p.dead_volume_m3
    par[MASS], par[LOAD] = p.mass_kg, p.load_force_n
    par[WV], par[ZV] = 2.0 * math.pi * p.spool_frequency_hz, p.spool_damping
    par[G] = p.opening_gain
    par[TANH_G] = math.tanh(p.opening_gain) if p.opening_gain >= 1e-9 else 0.0
    par[CMAX], par[B], par[RL] = p.cmax_m3_s_pa, b, rl
    par[PHI_RL] = math.sqrt(1.0 - ((rl - b) / (1.0 - b)) ** 2)
    par[CLK] = p.leak_m3_s_pa
    par[FLOWK] = p.rho0_kg_m3 * math.sqrt(p.t0_k / p.temperature_k)
    par[A_IN], par[A_OUT], par[A_WORK] = p.alpha_in, p.alpha_out, p.alpha_work
    par[FS], par[FC], par[VS], par[VISC] = p.static_friction_n, p.coulomb_friction_n, p.stribeck_velocity_m_s, p.viscous_n_s_m
    par[VSTICK], par[CCOLD], par[DW], par[TAU] = p.stick_velocity_m_s, p.cold_gain, p.cold_distance_m, p.idle_time_constant_s
    par[DWG], par[DWT] = p.dwell_gain, p.dwell_time_s
    par[E], par[VSTOP] = p.restitution, p.stop_stick_velocity_m_s
    return par


def pack_state(st: SimState) -> np.ndarray:
    out = np.empty(STATE_SIZE)
    out[:] = (st.x, st.v, st.p1, st.p2, st.spool, st.spool_rate, st.w, 1.0 if st.stuck else 0.0, st.dwell_s, st.t)
    return out


def unpack_state(a: np.ndarray) -> SimState:
    return SimState(
        x=float(a[X]), v=float(a[V]), p1=float(a[P1]), p2=float(a[P2]), spool=float(a[S]), spool_rate=float(a[SD]),
        w=float(a[W]), stuck=bool(a[STUCK] != 0.0), dwell_s=float(a[DWELL]), t=float(a[T]),
    )  # fmt: skip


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

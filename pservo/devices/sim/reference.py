"""The readable reference integrator of the simulated rig, in plain Python.

Model: docs/physics.md (valve spool and ISO 6358 edges, chamber
pressures after Richer and Hurmuzlu, piston with Karnopp stick-slip, Stribeck,
viscous friction, cold state, dwell, end stops).

Method: fixed explicit sub-steps h (0.1 ms by default), in the order of the
model note: spool (semi-implicit Euler), flows and pressures (explicit Euler),
velocity with the friction logic (viscous part implicit), position (with the
new velocity), end stops, cold state. Accuracy: first order in h; at
h = 0.1 ms the position error is near 0.1 mm rms on closed-loop moves, and
explicit Euler is stable up to about 0.5 ms at V0 = 30 cm^3 (model note,
"Numerics"). The fast kernel (:mod:`pservo.devices.sim.kernel`) implements the
same steps and is tested against this module.

References: D. Karnopp, "Computer simulation of stick-slip friction in
mechanical dynamic systems", J. Dyn. Syst. Meas. Control 107 (1985) 100-103;
E. Richer and Y. Hurmuzlu, "A high performance pneumatic force actuator
system: part I", J. Dyn. Syst. Meas. Control 122 (2000) 416-425;
ISO 6358-1:2013, flow-rate characteristics of pneumatic components.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pservo.devices.sim.params import SimParams


@dataclass
class SimState:
    """The true state of the rig (SI units)."""

    x: float  #: piston position (m), 0..stroke
    v: float  #: piston velocity (m/s)
    p1: float  #: chamber 1 pressure (Pa, absolute); chamber 1 grows with x
    p2: float  #: chamber 2 pressure (Pa, absolute)
    spool: float  #: normalised spool position s (-1..1)
    spool_rate: float  #: ds/dt (1/s)
    w: float  #: cold-friction state, 1 after a long idle, 0 warm
    stuck: bool  #: piston held by static friction
    dwell_s: float  #: time stuck so far (s)
    t: float = 0.0  #: simulated time (s)


def valve_input(valve_v: float, p: SimParams) -> float:
    """Normalised valve command u = clip((U - Uc) / span, -1, 1)."""
    return min(1.0, max(-1.0, (valve_v - p.valve_centre_v) / p.valve_span_v))


def opening(s: float, p: SimParams) -> float:
    """Opening a(s) = tanh(g |s|) / tanh(g) of an edge (linear |s| for g = 0), |s| capped at 1."""
    s = min(abs(s), 1.0)
    g = p.opening_gain
    if g < 1e-9:
        return s
    return math.tanh(g * s) / math.tanh(g)


def phi(r: float, p: SimParams) -> float:
    """ISO 6358 flow function of the pressure ratio r = p_down / p_up, with the
    linear tail above rl that removes the infinite slope at r -> 1."""
    b, rl = p.critical_ratio, p.laminar_ratio
    if r <= b:
        return 1.0
    if r <= rl:
        return math.sqrt(1.0 - ((r - b) / (1.0 - b)) ** 2)
    tail = math.sqrt(1.0 - ((rl - b) / (1.0 - b)) ** 2)
    return tail * (1.0 - r) / (1.0 - rl) if r < 1.0 else 0.0


def edge_flow(c: float, pa: float, pb: float, p: SimParams) -> float:
    """Mass flow (kg/s) through an edge of conductance c from pa to pb (negative if
    pb > pa): q = c rho0 p_up sqrt(T0 / T_up) phi(p_down / p_up), T_up = Ts."""
    if pa >= pb:
        up, down, sign = pa, pb, 1.0
    else:
        up, down, sign = pb, pa, -1.0
    if up <= 0.0:
        return 0.0
    return sign * c * p.rho0_kg_m3 * up * math.sqrt(p.t0_k / p.temperature_k) * phi(down / up, p)


def chamber_rate(p_ch: float, volume: float, volume_rate: float, q_supply: float, q_exhaust: float, p: SimParams) -> float:
    """dp/dt of a chamber (Pa/s) after Richer and Hurmuzlu, temperature held at Ts:
    (R Ts / V) a_q q - a p V' / V, with q = q_supply - q_exhaust the net mass flow
    in (kg/s) and a_q = a_in when it charges the chamber, a_out when it empties it.

    The polytropic coefficient is chosen by the sign of the *net* flow, not
    applied to the in- and out-flows separately: with the temperature held at
    Ts, a chamber whose mass stays constant must keep its pressure (p V = m R Ts),
    while the split form makes the balanced leakage of a centred valve pump the
    chambers slowly from 552 kPa up to 625 kPa, a drift that slows the P-loop
    step by 15 % (t63 0.14 s instead of G's 0.126 s). Whenever the valve is
    open one edge dominates by orders of magnitude and the two forms agree."""
    q = q_supply - q_exhaust
    alpha = p.alpha_in if q > 0.0 else p.alpha_out
    rt = p.gas_constant_j_kg_k * p.temperature_k
    return rt / volume * alpha * q - p.alpha_work * p_ch * volume_rate / volume


def pressure_rates(st: SimState, p: SimParams) -> tuple[float, float]:
    """dp1/dt, dp2/dt (Pa/s) at the state's spool, pressures, position and velocity."""
    c_open = p.cmax_m3_s_pa * opening(st.spool, p) + p.leak_m3_s_pa
    c_leak = p.leak_m3_s_pa
    # s >= 0 opens supply -> 1 and 2 -> exhaust; s < 0 the mirror edges.
    c_s1, c_2e, c_s2, c_1e = (c_open, c_open, c_leak, c_leak) if st.spool >= 0 else (c_leak, c_leak, c_open, c_open)
    ps, pa, area = p.supply_pa, p.p_atm_pa, p.area_m2
    v1 = p.dead_volume_m3 + area * st.x
    v2 = p.dead_volume_m3 + area * (p.stroke_m - st.x)
    dp1 = chamber_rate(st.p1, v1, area * st.v, edge_flow(c_s1, ps, st.p1, p), edge_flow(c_1e, st.p1, pa, p), p)
    dp2 = chamber_rate(st.p2, v2, -area * st.v, edge_flow(c_s2, ps, st.p2, p), edge_flow(c_2e, st.p2, pa, p), p)
    return dp1, dp2


def friction_levels(st: SimState, p: SimParams) -> tuple[float, float]:
    """(Fs', Fc') scaled by the cold state: k = 1 + c_cold w."""
    k = 1.0 + p.cold_gain * st.w
    return p.static_friction_n * k, p.coulomb_friction_n * k


def substep(st: SimState, p: SimParams, u: float, h: float) -> None:
    """Advance ``st`` in place by one sub-step h (s) with normalised valve input u."""
    # spool: s'' = wv^2 (u - s) - 2 zv wv s'
    wv = 2.0 * math.pi * p.spool_frequency_hz
    st.spool_rate += h * (wv * wv * (u - st.spool) - 2.0 * p.spool_damping * wv * st.spool_rate)
    st.spool += h * st.spool_rate
    # flows and pressures
    dp1, dp2 = pressure_rates(st, p)
    st.p1 += h * dp1
    st.p2 += h * dp2
    # piston with Karnopp friction
    f_net = p.area_m2 * (st.p1 - st.p2) - p.load_force_n
    fs, fc = friction_levels(st, p)
    m, b = p.mass_kg, p.viscous_n_s_m
    if st.stuck:
        st.dwell_s += h
        breakaway = fs * (1.0 + p.dwell_gain * st.dwell_s / (st.dwell_s + p.dwell_time_s))
        # at an end stop, a force into the stop is taken by the stop: no break-away
        into_stop = (st.x <= 0.0 and f_net < 0.0) or (st.x >= p.stroke_m and f_net > 0.0)
        if abs(f_net) > breakaway and not into_stop:
            st.stuck = False
            st.dwell_s = 0.0
            st.v = h * (f_net - math.copysign(fs, f_net)) / (m + h * b)
    else:
        v_old = st.v
        direction = math.copysign(1.0, v_old)
        coulomb = direction * (fc + (fs - fc) * math.exp(-((v_old / p.stribeck_velocity_m_s) ** 2)))
        v_new = (m * v_old + h * (f_net - coulomb)) / (m + h * b)
        if v_new * v_old < 0.0 or abs(v_new) < p.stick_velocity_m_s:
            if abs(f_net) <= fs:
                st.stuck = True
                st.dwell_s = 0.0
                v_new = 0.0
            elif v_new * v_old < 0.0:
                # the motion reverses: restart from rest against the static level
                v_new = h * (f_net - math.copysign(fs, f_net)) / (m + h * b)
        st.v = v_new
    st.x += h * st.v
    # end stops at 0 and L
    if st.x <= 0.0 or st.x >= p.stroke_m:
        st.x = min(max(st.x, 0.0), p.stroke_m)
        if (st.x == 0.0 and st.v < 0.0) or (st.x == p.stroke_m and st.v > 0.0):
            st.v = -p.restitution * st.v
        # stick below 1 mm/s, or when the force into the stop cancels the rebound within the sub-step
        push = -f_net if st.x == 0.0 else f_net
        if abs(st.v) < p.stop_stick_velocity_m_s or (push > 0.0 and abs(st.v) * m <= h * push):
            st.v = 0.0
            if not st.stuck:
                st.stuck = True
                st.dwell_s = 0.0
    # cold state: decays with travel, recovers at rest
    if st.stuck:
        st.w += h * (1.0 - st.w) / p.idle_time_constant_s
    else:
        st.w -= h * st.w * abs(st.v) / p.cold_distance_m
    st.t += h


def integrate(st: SimState, p: SimParams, valve_v: float, duration_s: float) -> None:
    """Advance ``st`` by ``duration_s`` with the valve command (absolute V) held,
    in n = ceil(duration / substep) equal sub-steps."""
    n, h = substeps(duration_s, p.substep_s)
    u = valve_input(valve_v, p)
    for _ in range(n):
        substep(st, p, u, h)


def substeps(duration_s: float, substep_s: float) -> tuple[int, float]:
    """(n, h): the fewest equal sub-steps h <= substep_s that make up duration_s."""
    n = max(1, math.ceil(duration_s / substep_s - 1e-9))
    return n, duration_s / n


def equilibrium_pressure(p: SimParams) -> float:
    """Chamber pressure (Pa, absolute) at rest with the valve centred: the root of
    q(supply -> p) = q(p -> exhaust) through the centred edges, by bisection
    (60 halvings: to machine precision)."""
    lo, hi = p.p_atm_pa, p.supply_pa
    c = p.leak_m3_s_pa + p.cmax_m3_s_pa * opening(0.0, p)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        net = edge_flow(c, p.supply_pa, mid, p) - edge_flow(c, mid, p.p_atm_pa, p)
        lo, hi = (mid, hi) if net > 0 else (lo, mid)
    return 0.5 * (lo + hi)


def initial_state(p: SimParams, position_m: float = 0.3, cold_state: float = 1.0) -> SimState:
    """At rest at ``position_m``, valve centred, chamber pressures at equilibrium."""
    pe = equilibrium_pressure(p)
    return SimState(x=position_m, v=0.0, p1=pe, p2=pe, spool=0.0, spool_rate=0.0, w=cold_state, stuck=True, dwell_s=0.0)

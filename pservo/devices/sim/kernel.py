"""The fast kernel of the simulated rig: the sub-steps of
:mod:`pservo.devices.sim.reference`, compiled with numba.

``kernel.advance`` is, in this order of preference (chosen on first use):

1. ahead-of-time compiled (:mod:`pservo.devices.sim.aot`, built by ``make
   install`` into ``_kernel_aot*.so`` beside this file): loading it costs
   nothing beyond numpy, no numba at run time;
2. numba's ``njit(cache=True)`` (:mod:`pservo.devices.sim.kernel_jit`): the
   first run of a fresh clone compiles it into ``__pycache__`` (a few
   seconds), later runs load it from there (numba's start-up, about 1 s).

The compiled module is used only if its stamp (the SHA-256 of the kernel's
source, numba's and Python's versions) matches: an edited kernel falls back
to numba until rebuilt. ``PSERVO_SIM_KERNEL=jit`` forces numba.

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


def __getattr__(name: str):
    # ``advance`` (and the helpers, for tests) resolved on first use, then a plain attribute
    if name == "advance":
        fn = _load_advance()
        globals()["advance"] = fn
        return fn
    if name in ("_edge_flow", "_chamber_rate"):
        from pservo.devices.sim import kernel_jit

        return getattr(kernel_jit, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


#: which implementation ``advance`` is: "aot" or "jit" (set on first use)
backend: str | None = None


def _load_advance():
    global backend
    import os

    if os.environ.get("PSERVO_SIM_KERNEL", "") != "jit":
        from pservo.devices.sim import aot

        fn = aot.load()
        if fn is not None:
            backend = "aot"
            return fn
    from pservo.devices.sim import kernel_jit

    backend = "jit"
    return kernel_jit.advance

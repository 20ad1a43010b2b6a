"""Parameters of the simulated rig (docs/physics.md), with units.

Two shipped sets: ``laski`` (default; calibrated to the paper's identified
models H(s) and G(s)) and ``datasheet`` (the paper's nominal 0.8 kg moving mass
and a linear valve opening curve). A rig file's ``[sim]`` section picks a set
with ``parameter_set`` and may override any parameter by its name below;
unknown keys are bad input.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

from pservo.errors import BadInput
from pservo.store.schema import Num, check_table, shown


@dataclass(frozen=True)
class SimParams:
    """Every physical and numerical parameter of the sim device (SI units)."""

    name: str = "laski"  #: parameter-set name, for the record
    # supply and gas
    supply_gauge_pa: float = 0.63e6  #: supply pressure above atmosphere (Pa), paper
    p_atm_pa: float = 101.3e3  #: atmospheric (exhaust) pressure (Pa)
    temperature_k: float = 293.0  #: chamber and supply temperature Ts (K), held constant
    gas_constant_j_kg_k: float = 287.0  #: R of air (J/(kg K))
    # cylinder
    bore_m: float = 0.032  #: piston diameter (m), paper; area A = pi bore^2 / 4 = 8.04e-4 m^2
    stroke_m: float = 0.6  #: stroke L (m), paper; end stops at 0 and L
    dead_volume_m3: float = 30e-6  #: V0 per side, with tubing (m^3), assumed
    mass_kg: float = 2.9  #: effective moving mass (kg), calibrated
    load_force_n: float = 0.0  #: external load opposing +x (N)
    # valve (Festo MPYE-5-1/8-HF-010)
    valve_centre_v: float = 5.0  #: command of the mechanical centre Uc (V)
    valve_span_v: float = 5.0  #: command from centre to full opening (V)
    spool_frequency_hz: float = 100.0  #: fv, spool 2nd-order natural frequency (Hz)
    spool_damping: float = 0.7  #: zv
    opening_gain: float = 4.2  #: g of a(s) = tanh(g|s|)/tanh(g); 0 means linear
    cmax_m3_s_pa: float = 2.75e-8  #: ISO 6358 sonic conductance at full opening (m^3/(s Pa))
    critical_ratio: float = 0.3  #: ISO 6358 b (-)
    laminar_ratio: float = 0.995  #: rl: linear tail of phi above it (-)
    leak_m3_s_pa: float = 1.5e-10  #: Clk, leakage conductance of every edge (m^3/(s Pa))
    rho0_kg_m3: float = 1.185  #: ISO 6358 reference density (kg/m^3)
    t0_k: float = 293.15  #: ISO 6358 reference temperature (K)
    # chambers (Richer and Hurmuzlu 2000)
    alpha_in: float = 1.4  #: polytropic coefficient of charging (-)
    alpha_out: float = 1.0  #: of discharging (-)
    alpha_work: float = 1.2  #: of the volume-change term (-)
    # friction (Karnopp stick-slip, Stribeck, viscous; cold state; dwell)
    static_friction_n: float = 30.0  #: Fs (N), warm
    coulomb_friction_n: float = 22.0  #: Fc (N), warm
    stribeck_velocity_m_s: float = 0.01  #: vs (m/s)
    viscous_n_s_m: float = 110.0  #: b (N s/m), calibrated
    stick_velocity_m_s: float = 1e-4  #: |v| below it may re-stick (m/s)
    cold_gain: float = 0.5  #: c_cold: Fs', Fc' = (1 + c_cold w) Fs, Fc (-)
    cold_distance_m: float = 0.8  #: Dw: w decays as exp(-travel / Dw) while moving (m)
    idle_time_constant_s: float = 1800.0  #: tau_idle: w recovers towards 1 at rest (s)
    dwell_gain: float = 0.2  #: Fs* = Fs' (1 + dwell_gain td / (td + dwell_time_s)) (-)
    dwell_time_s: float = 1.0  #: (s)
    # end stops
    restitution: float = 0.2  #: e at the stops (-)
    stop_stick_velocity_m_s: float = 1e-3  #: below it the piston sticks at a stop (m/s)
    # sensor
    sensor_quantum_m: float = 10e-6  #: q, position resolution (m)
    sensor_noise_m: float = 3e-6  #: standard deviation of the position noise (m)
    sensor_offset_m: float = 0.0  #: the sensor reads offset + gain * x (m): hidden, found by ``pservo calibrate``
    sensor_gain: float = 1.0  #: (-)
    # numerics
    substep_s: float = 1e-4  #: longest explicit sub-step (s); 0.1 ms is the reference accuracy

    @property
    def area_m2(self) -> float:
        return math.pi * self.bore_m**2 / 4.0

    @property
    def supply_pa(self) -> float:
        """Absolute supply pressure (Pa)."""
        return self.supply_gauge_pa + self.p_atm_pa

    def to_dict(self) -> dict:
        return asdict(self)

    def overrides(self) -> dict:
        """The parameters that differ from the shipped set named ``name`` (all
        of them, if there is no such set)."""
        base = PARAMETER_SETS.get(self.name)
        mine = self.to_dict()
        if base is None:
            return {k: v for k, v in mine.items() if k != "name"}
        return {k: v for k, v in mine.items() if k != "name" and v != getattr(base, k)}


#: The shipped parameter sets.
PARAMETER_SETS: dict[str, SimParams] = {
    "laski": SimParams(),
    "datasheet": SimParams(name="datasheet", mass_kg=0.8, opening_gain=0.0),
}

#: Keys of a rig file's [sim] section that are not parameters.
DEVICE_KEYS = {"parameter_set", "initial_position_m", "cold_state"}

#: the range of every parameter, with its unit (pservo.store.schema.Num): physically
#: meaningful and numerically safe. A parameter without an entry must only be finite.
RANGES: dict[str, Num] = {
    "supply_gauge_pa": Num("Pa", 0.0, 2e6, low_open=True),
    "p_atm_pa": Num("Pa", 1e4, 2e5),
    "temperature_k": Num("K", 200.0, 400.0),
    "gas_constant_j_kg_k": Num("J/(kg K)", 50.0, 5000.0),
    "bore_m": Num("m", 1e-3, 0.5),
    "stroke_m": Num("m", 1e-3, 5.0),
    "dead_volume_m3": Num("m^3", 1e-9, 1e-2),
    "mass_kg": Num("kg", 1e-3, 1e3),
    "load_force_n": Num("N", -1e5, 1e5),
    "valve_centre_v": Num("V", -15.0, 15.0),
    "valve_span_v": Num("V", 0.0, 15.0, low_open=True),
    "spool_frequency_hz": Num("Hz", 0.0, 1000.0, low_open=True),
    "spool_damping": Num("", 0.0, 10.0, low_open=True),
    "opening_gain": Num("", 0.0, 100.0),
    "cmax_m3_s_pa": Num("m^3/(s Pa)", 0.0, 1e-5, low_open=True),
    "critical_ratio": Num("", 0.0, 1.0, low_open=True, high_open=True),
    "laminar_ratio": Num("", 0.0, 1.0, low_open=True, high_open=True),
    "leak_m3_s_pa": Num("m^3/(s Pa)", 0.0, 1e-6),
    "rho0_kg_m3": Num("kg/m^3", 0.0, 10.0, low_open=True),
    "t0_k": Num("K", 200.0, 400.0),
    "alpha_in": Num("", 0.5, 2.0),
    "alpha_out": Num("", 0.5, 2.0),
    "alpha_work": Num("", 0.5, 2.0),
    "static_friction_n": Num("N", 0.0, 1e4),
    "coulomb_friction_n": Num("N", 0.0, 1e4),
    "stribeck_velocity_m_s": Num("m/s", 0.0, 10.0, low_open=True),
    "viscous_n_s_m": Num("N s/m", 0.0, 1e5),
    "stick_velocity_m_s": Num("m/s", 0.0, 1.0, low_open=True),
    "cold_gain": Num("", 0.0, 10.0),
    "cold_distance_m": Num("m", 0.0, 1e3, low_open=True),
    "idle_time_constant_s": Num("s", 0.0, 1e7, low_open=True),
    "dwell_gain": Num("", 0.0, 10.0),
    "dwell_time_s": Num("s", 0.0, 1e4, low_open=True),
    "restitution": Num("", 0.0, 1.0, high_open=True),
    "stop_stick_velocity_m_s": Num("m/s", 0.0, 10.0, low_open=True),
    "sensor_quantum_m": Num("m", 0.0, 1e-2),
    "sensor_noise_m": Num("m", 0.0, 1e-2),
    "sensor_offset_m": Num("m", -10.0, 10.0),
    "sensor_gain": Num("", 0.0, 100.0, low_open=True),
    # above 1 ms the explicit integration is unstable; at 0.1 us a simulated sample already
    # costs about its own length in wall time (measured 0.97 ms per 1 ms sample, 97 ns a
    # sub-step, load average 6.2); 1e-12 s took 30 s a sample
    "substep_s": Num("s", 1e-7, 1e-3, why="above 1 ms the explicit integration is unstable; below 0.1 us "
                     "one sample of simulated time takes far longer than real time (30 s a sample at 1e-12 s)"),
}
#: device options of a [sim] section (not parameters)
OPTION_FIELDS = {"initial_position_m": Num("m"), "cold_state": Num("", 0.0, 1.0)}


def _check(p: SimParams, where: str) -> SimParams:
    for f in fields(p):
        if f.name == "name":
            continue
        RANGES.get(f.name, Num()).check(getattr(p, f.name), f.name, where)
    if not 0 < p.critical_ratio < p.laminar_ratio < 1:
        raise BadInput(f"{where}: need 0 < critical_ratio < laminar_ratio < 1")
    if p.coulomb_friction_n > p.static_friction_n:
        raise BadInput(f"{where}: coulomb_friction_n must not exceed static_friction_n")
    return p


def sim_params(parameter_set: str = "laski", overrides: dict | None = None, where: str = "sim") -> SimParams:
    """A shipped parameter set with ``overrides`` (name -> number); BadInput naming
    an unknown set, an unknown parameter or a value out of range."""
    if parameter_set not in PARAMETER_SETS:
        raise BadInput(f"{where}: unknown parameter_set {shown(parameter_set)} (valid: {', '.join(PARAMETER_SETS)})")
    names = {f.name for f in fields(SimParams)} - {"name"}
    overrides = dict(overrides or {})
    unknown = set(overrides) - names
    if unknown:
        raise BadInput(f"{where}: unknown sim parameter(s) {', '.join(sorted(unknown))}")
    values = {key: float(RANGES.get(key, Num()).check(value, key, where)) for key, value in overrides.items()}
    return _check(replace(PARAMETER_SETS[parameter_set], **values), where)


def params_from_section(section: dict, where: str = "[sim]") -> tuple[SimParams, dict]:
    """Split a rig file's [sim] section into (parameters, device options).

    Device options: ``initial_position_m`` (m, default 0.3) and ``cold_state``
    (w at the start, 0..1, default 1.0: after a long idle)."""
    section = dict(section)
    name = section.pop("parameter_set", "laski")
    if not isinstance(name, str):
        raise BadInput(f"{where}: parameter_set must be a name, not {shown(name)}")
    options = check_table({k: section.pop(k) for k in OPTION_FIELDS if k in section}, OPTION_FIELDS, where, partial=True)
    return sim_params(name, section, where), options  # initial_position_m within the stroke: SimDevice

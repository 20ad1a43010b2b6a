"""``sim``: the physics simulator of the paper's rig as a Device (virtual clock)."""

from __future__ import annotations

import math

import numpy as np

from pservo.devices.base import Device, Sample, ValveRange
from pservo.devices import WallClockPacer
from pservo.devices.sim import kernel
from pservo.devices.sim import reference as ref
from pservo.devices.sim.params import SimParams
from pservo.errors import BadInput

_NOISE_BLOCK = 4096  # normal deviates drawn at once (a scalar draw per sample costs more than the physics)


def sensor_correction(rig) -> tuple[float, float]:
    """The rig file's ``[sensor]`` position correction: (offset_m, gain) with
    position = (reading - offset_m) / gain; (0, 1) without one."""
    if rig is None:
        return 0.0, 1.0
    section = rig.section("sensor")
    where = f"rig file {rig.path} [sensor]"
    unknown = set(section) - {"position_offset_m", "position_gain"}
    if unknown:
        raise BadInput(f"{where}: unknown key(s) {', '.join(sorted(unknown))}")
    values = []
    for key, default in (("position_offset_m", 0.0), ("position_gain", 1.0)):
        value = section.get(key, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise BadInput(f"{where}: {key} must be a number, not {value!r}")
        values.append(float(value))
    if values[1] <= 0:
        raise BadInput(f"{where}: position_gain must be positive, not {values[1]!r}")
    return values[0], values[1]


class SimDevice(Device):
    """The simulated rig: valve, chambers, piston with stick-slip, sensor.

    ``advance(dt)`` integrates the physics with the valve command held, in equal
    sub-steps of at most ``params.substep_s`` (0.1 ms), with the compiled kernel
    (``implementation="fast"``) or the pure-Python reference (``"reference"``).
    After every advance the sensor takes one reading: position
    q round((x + n) / q) with n ~ N(0, sensor_noise_m), from a numpy Generator
    seeded with ``seed``; chamber pressures are the true ones (Pa absolute).
    ``read()`` returns that reading (the same until the next advance).
    """

    kind = "sim"
    virtual_clock = True

    def __init__(
        self,
        params: SimParams | None = None,
        seed: int | None = None,
        initial_position_m: float = 0.3,
        cold_state: float = 1.0,
        *,
        valve: ValveRange | None = None,
        rig=None,
        realtime: bool = False,
        implementation: str = "fast",
    ):
        super().__init__(valve if valve is not None else (rig.valve if rig is not None else None))
        self.params = params if params is not None else SimParams()
        self.rig = rig
        if implementation not in ("fast", "reference"):
            raise BadInput(f"sim: implementation must be 'fast' or 'reference', not {implementation!r}")
        self.implementation = implementation
        if not (isinstance(initial_position_m, (int, float)) and 0.0 <= initial_position_m <= self.params.stroke_m):
            raise BadInput(f"sim: initial_position_m must be within the stroke 0..{self.params.stroke_m} m, not {initial_position_m!r}")
        if not (isinstance(cold_state, (int, float)) and 0.0 <= cold_state <= 1.0):
            raise BadInput(f"sim: cold_state must be within 0..1, not {cold_state!r}")
        if seed is None:
            seed = int(np.random.SeedSequence().entropy % (2**63))
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise BadInput(f"sim: the seed must be a non-negative integer, not {seed!r}")
        self.seed = int(seed)
        self.initial_position_m = float(initial_position_m)
        self.cold_state = float(cold_state)
        self._par = kernel.pack_params(self.params)
        self._st = kernel.pack_state(ref.initial_state(self.params, self.initial_position_m, self.cold_state))
        self._u = 0.0  # normalised valve input held now
        self._write(self.valve.centre_v)
        self._rng = np.random.default_rng(self.seed)
        self._noise: list[float] = []
        self._noise_i = 0
        self._pacer = WallClockPacer() if realtime else None
        self._quantum = self.params.sensor_quantum_m
        # the sensor reads offset + gain * x ([sim] sensor_offset_m, sensor_gain: the truth, hidden);
        # the rig file's [sensor] correction (from `pservo calibrate`) maps a reading back to metres
        self._s_off, self._s_gain = self.params.sensor_offset_m, self.params.sensor_gain
        self._c_off, self._c_gain = sensor_correction(rig)
        self._dt_s = None
        self._nsub, self._h = 0, 0.0
        # device time = _t_base + _ticks * _dt_s: exact multiples of the sample
        # time instead of a sum of sub-steps that drifts by ~1e-12 s
        self._t_base, self._ticks = 0.0, 0
        st = self._st
        self._x, self._t, self._p1, self._p2 = (float(st[i]) for i in (kernel.X, kernel.T, kernel.P1, kernel.P2))
        self._sense()

    # the true state, for tests and the emulator ----------------------------
    @property
    def state(self) -> ref.SimState:
        """The true state (a copy): x, v, p1, p2, spool, spool_rate, w, stuck, dwell_s, t."""
        return kernel.unpack_state(self._st)

    @property
    def t(self) -> float:
        """Simulated time (s)."""
        return self._t

    # Device hooks ------------------------------------------------------------
    def _read(self) -> Sample:
        if self._sample is None:
            self._sample = Sample(t=self._t, position=self._y, p1=self._p1, p2=self._p2, age=0.0)
        return self._sample

    def read_values(self) -> tuple[float, float, float, float]:
        return self._y, self._p1, self._p2, 0.0  # what _read() holds, without the Sample

    def _write(self, valve_v: float) -> None:
        p = self.params
        self._u = min(1.0, max(-1.0, (valve_v - p.valve_centre_v) / p.valve_span_v))

    def _advance(self, dt_s: float) -> None:
        if dt_s != self._dt_s:  # the sub-step split, cached: the runner repeats one dt
            if not dt_s > 0.0 or not math.isfinite(dt_s):
                raise BadInput(f"sim: advance needs a positive time step, not {dt_s!r} s")
            if self._dt_s is not None:
                self._t_base += self._ticks * self._dt_s
            self._dt_s, self._ticks = dt_s, 0
            self._nsub, self._h = ref.substeps(dt_s, self.params.substep_s)
        if self.implementation == "fast":
            self._x, _, self._p1, self._p2 = kernel.advance(self._st, self._par, self._u, self._nsub, self._h)
        else:
            st = kernel.unpack_state(self._st)
            for _ in range(self._nsub):
                ref.substep(st, self.params, self._u, self._h)
            self._st = kernel.pack_state(st)
            self._x, self._p1, self._p2 = st.x, st.p1, st.p2
        self._ticks += 1
        self._t = self._st[kernel.T] = self._t_base + self._ticks * dt_s
        self._sense()
        if self._pacer is not None:
            self._pacer.wait_until(self._t)

    def _sense(self) -> None:
        """One sensor reading: y = q round((x + n) / q), n from the seeded Generator."""
        i = self._noise_i
        if i >= len(self._noise):
            # a list of Python floats: numpy scalars make the arithmetic and round() below slow
            self._noise = (self._rng.standard_normal(_NOISE_BLOCK) * self.params.sensor_noise_m).tolist()
            i = 0
        self._noise_i = i + 1
        y = self._x + self._noise[i]
        if self._s_gain != 1.0 or self._s_off != 0.0:
            y = self._s_off + self._s_gain * y
        q = self._quantum
        self._y = q * round(y / q) if q > 0.0 else float(y)
        if self._c_gain != 1.0 or self._c_off != 0.0:
            self._y = (self._y - self._c_off) / self._c_gain
        self._sample = None

    def describe(self) -> dict:
        return {
            "kind": self.kind,
            "parameter_set": self.params.name,
            "parameters": self.params.to_dict(),
            "overrides": self.params.overrides(),
            "seed": self.seed,
            "initial_position_m": self.initial_position_m,
            "cold_state": self.cold_state,
            "implementation": self.implementation,
            "valve": vars(self.valve),
            "rig": str(self.rig.path) if self.rig is not None and self.rig.path is not None else None,
        }

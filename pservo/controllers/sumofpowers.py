"""The real-time controller: a sum of terms k s^a on the error, per sample.

u = kp e + sum_i ki_i I_i(e) + sum_j kd_j D_j(d), e = reference - measurement,
d = e (default, as the paper) or -measurement (``derivative_on =
"measurement"``: no derivative kick on reference steps), each I_i / D_j a
discrete realisation of s^a (:mod:`pservo.controllers.realise`).

Saturation and anti-windup: the command is clamped to [u_min, u_max] (V
relative to the valve centre). Anti-windup is by *clamping* (conditional
integration): when the unclamped command lies beyond a limit and the error
drives it further that way, the integral and fractional-integral terms are
not advanced that sample (their states and output are held).

Bumpless start: ``reset(measurement, output)`` makes the first command equal
``output`` (clamped to the limits): on the first update every operator is
preloaded with the states of its first input held constant (no derivative
kick), and the first integral term takes the difference, put on its slowest
mode (a fractional integral) or its accumulator (an integer one), so that it
fades with the integral's own dynamics instead of jumping. Without an
integral term only the derivative kick is avoided. ``reset()`` without a
measurement starts from zero states. The runner starts its runs after an
approach ramp, so the first error is small and so is the offset.

A non-finite reference or measurement raises RunFailed (the states are left
untouched), so that the runner stops the run instead of commanding NaN.

Cost: built from a stored realisation (:mod:`pservo.controllers.realisation`,
what :func:`pservo.controllers.load_controller` does for a controller file
with a matching ``[realisation]``), construction reads coefficients and
designs nothing. Built from parameters alone (the tuner's candidates), the
operator coefficients are designed on first use and cached per (order, ts,
implementation), so changing gains never redesigns; a controller whose
implementation names ``loop_plant`` is then built at once: the loop redesign
(:mod:`pservo.controllers.redesign`, one gain trim on every term, seconds,
cached) may refuse the plant, and must not run in the loop. ``update`` costs
a fixed number of float operations.
"""

from __future__ import annotations

import math

import numpy as np

from pservo.controllers.base import Controller
from pservo.controllers.params import ControllerParams
from pservo.controllers.realise import OperatorState, design_operator
from pservo.errors import RunFailed
from pservo.fractional import FOTF


class SumOfPowersController(Controller):
    """A PID, a PI^lambda D^mu or any sum of k s^a, as a discrete real-time filter."""

    def __init__(self, params: ControllerParams, realisation=None):
        """``realisation``: a :class:`pservo.controllers.realisation.Realisation` of
        ``params`` to run (nothing designed); None: designed on first use."""
        params.check()
        self.params = params
        self.ts = float(params.ts)
        self.u_min = float(params.u_min)
        self.u_max = float(params.u_max)
        terms = params.power_terms()
        self._kp0 = math.fsum(k for k, a in terms if a == 0.0)
        self.kp = self._kp0  #: times the redesign's trim once built
        self._int_terms = [(k, a) for k, a in terms if a < 0]
        self._der_terms = [(k, a) for k, a in terms if a > 0]
        self._on_measurement = params.derivative_on == "measurement"
        self._ints: list[OperatorState] | None = None
        self._ders: list[OperatorState] | None = None
        self._pending: tuple[float, float] | None = None
        self._i_out = 0.0
        self._trim = 1.0
        self.loop_match = None  #: the redesign (LoopMatch) once built, if the implementation names a plant
        self.realisation = realisation  #: what it runs, if built from one (else designed: None)
        if realisation is not None or params.implementation.loop_plant:
            self._build()  # the redesign takes ~0.1 s and may refuse the plant: now, not in the loop

    # design (lazy) ----------------------------------------------------------
    def _build(self) -> None:
        impl = self.params.implementation
        real = self.realisation
        if real is not None:  # stored coefficients: nothing designed
            g = real.gain_trim
            self.loop_match = real.loop_match
            designs = list(real.operators)
        else:
            g = 1.0
            if impl.loop_plant:  # digital redesign against the plant: one gain trim (redesign.py)
                from pservo.controllers.redesign import loop_match

                self.loop_match = loop_match(self.params)
                g = self.loop_match.gain
            ops = impl.operators_only()
            designs = [design_operator(a, self.ts, ops) for _, a in self._int_terms + self._der_terms]
        self._trim = g
        self.kp = self._kp0 * g
        n_int = len(self._int_terms)
        self._ints = [OperatorState(d, k * g) for (k, _), d in zip(self._int_terms, designs[:n_int])]
        self._ders = [OperatorState(d, k * g) for (k, _), d in zip(self._der_terms, designs[n_int:])]
        self._d_plan = [self._plan(op) for op in self._ders]
        self._i_plan = [self._plan(op) for op in self._ints]

    @staticmethod
    def _plan(op: OperatorState) -> tuple:
        """What the hot loop needs of one operator, bound once (v keeps its identity)."""
        if op.design.kind == "gl":
            return (op, None, None, None, None, None, None)
        return (None, op.v, op.r, op.c, range(op.n), op.k, op.half_ts)

    @property
    def gain_trim(self) -> float:
        """The factor on every term from the loop redesign (1 without ``loop_plant``)."""
        if self._ints is None:
            self._build()
        return self._trim

    @property
    def operators(self) -> list[OperatorState]:
        if self._ints is None:
            self._build()
        return self._ints + self._ders

    # Controller -------------------------------------------------------------
    def reset(self, measurement: float | None = None, output: float = 0.0) -> None:
        for op in self.operators:
            op.reset()
        self._i_out = 0.0
        self._pending = None if measurement is None else (float(measurement), float(output))

    def _bumpless(self, e: float, measurement: float) -> None:
        _, output = self._pending
        self._pending = None
        d_in = -float(measurement) if self._on_measurement else e
        d_sum = 0.0
        for op in self._ders:
            op.preload(d_in)
            d_sum += op.y
        wanted = min(max(output, self.u_min), self.u_max) - self.kp * e - d_sum
        ints = self._ints
        for op in ints[1:]:
            op.preload(e)
            wanted -= op.y
        if ints:
            ints[0].preload_for_output(e, wanted)
        self._i_out = sum(op.y for op in ints)

    def update(self, reference: float, measurement: float) -> float:
        if self._ints is None:
            self._build()
        # as a Python float: numpy scalars would make every operation below ~2x slower
        e = float(reference - measurement)
        if e - e != 0.0:  # NaN or infinite: never let it reach the states or the valve
            raise RunFailed(f"controller input is not finite (reference {reference}, measurement {measurement})")
        if self._pending is not None:
            self._bumpless(e, measurement)
        x_d = -float(measurement) if self._on_measurement else e
        d = 0.0
        # inline of OperatorState.advance (the same arithmetic): the hot path
        for op, v, r, c, idx, k, half_ts in self._d_plan:
            if op is not None:  # Grunwald-Letnikov
                d += op.advance(x_d)
                continue
            x = x_d
            for i in idx:
                vi = v[i]
                y = x + r[i] * vi
                v[i] = vi + c[i] * (x - vi)
                x = y
            if half_ts is not None:  # trapezoidal accumulator
                n = len(idx)
                acc = v[n] + half_ts * (x + v[n + 1])
                v[n + 1] = x
                v[n] = x = acc
            d += k * x
        u_pd = self.kp * e + d
        if not self._i_plan:
            u = u_pd
        else:
            i_new = 0.0
            saved = []
            for op, v, r, c, idx, k, half_ts in self._i_plan:
                if op is not None:
                    i_new += op.step(e)
                    continue
                saved.append(v[:])
                x = e
                for i in idx:
                    vi = v[i]
                    y = x + r[i] * vi
                    v[i] = vi + c[i] * (x - vi)
                    x = y
                if half_ts is not None:
                    n = len(idx)
                    acc = v[n] + half_ts * (x + v[n + 1])
                    v[n + 1] = x
                    v[n] = x = acc
                i_new += k * x
            u = u_pd + i_new
            if (u > self.u_max and e > 0.0) or (u < self.u_min and e < 0.0):
                u = u_pd + self._i_out  # clamping: hold the integrals
                j = 0
                for op, v, *_ in self._i_plan:
                    if op is None:
                        v[:] = saved[j]
                        j += 1
            else:
                for op, *_ in self._i_plan:
                    if op is not None:
                        op.commit(e)
                self._i_out = i_new
        if u > self.u_max:
            return self.u_max
        if u < self.u_min:
            return self.u_min
        return u

    def describe(self) -> dict:
        data = self.params.to_dict()
        data["expression"] = str(self.ideal_tf())
        data["states"] = sum(op.design.states for op in self.operators)
        errors = [op.design for op in self.operators if op.design.max_mag_db is not None]
        if self.loop_match is not None:
            data["loop_match"] = self.loop_match.to_dict()
        if errors:
            data["operator_max_mag_db"] = max(x.max_mag_db for x in errors)
            data["operator_max_phase_deg"] = max(x.max_phase_deg for x in errors)
        if self.realisation is not None:
            data["realisation"] = self.realisation.summary()
        else:  # designed here, from parameters (the tuner's candidates, a library caller)
            from pservo.controllers.realisation import DESIGN_VERSION, design_hash

            data["realisation"] = {"hash": design_hash(self.params), "version": DESIGN_VERSION, "source": "designed"}
        return data

    # frequency domain -------------------------------------------------------
    def ideal_tf(self) -> FOTF:
        """The ideal continuous C(s)."""
        return self.params.ideal_tf()

    def discrete_freqresp(self, w) -> np.ndarray:
        """Response of the implemented filter at z = e^{jw ts} (from the error; w in rad/s)."""
        w = np.asarray(w, dtype=float)
        ops = self.operators  # built: kp and every op.k carry the trim
        h = np.full(w.shape, self.kp, dtype=complex)
        for (k, _), op in zip(self._int_terms + self._der_terms, ops):
            h = h + self._trim * k * op.design.freqresp(w)
        return h

    def __repr__(self) -> str:
        return f"SumOfPowersController({self.ideal_tf()}, ts={self.ts})"

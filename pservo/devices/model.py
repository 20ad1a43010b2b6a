"""``model:SPEC``: a linear or fractional-order model drives the loop.

The model maps the valve command (V relative to the valve centre) to the piston
position (m). The command u_k is held over each sample interval (zero-order
hold) and the position is read at the sample instants t_n = n ts, before the
command of that instant; both paths below are exact for that input:

- rational (integer-order) models: the exact ZOH discretisation of a
  state-space realisation (controllable canonical form; Ad, Bd from the matrix
  exponential of the augmented matrix (pservo.devices.expm, Higham's Pade 13): C. Van Loan,
  "Computing integrals involving the matrix exponential", IEEE TAC 23 (1978)
  395-404): x_{n+1} = Ad x_n + Bd u_n, y_{n+1} = C x_{n+1} + D u_n. Exact to
  rounding for the low orders of the paper's models (the companion form loses
  accuracy at high orders, beyond about 10). Constant cost per sample.  A dead
  time T = (d + f) ts (0 <= f < 1) delays the held input: over one interval the
  plant sees u_{n-d-1} for f ts and then u_{n-d}, so
  x_{n+1} = Ad x_n + (G(ts) - G((1-f) ts)) u_{n-d-1} + G((1-f) ts) u_{n-d},
  G(tau) = int_0^tau e^{A s} ds B (exact, the modified z-transform).
- fractional-order models (long memory): superposition of held steps,

      y_n = y0 + sum_{k<n} g_(n-k) u_k,   g_m = S(m ts) - S((m-1) ts),

  with S the unit step response from ``pservo.fractional.timeresp.step_response``
  (its docstring states its method and its checked error; a dead time is an
  exact shift of S).  The sum over the whole history is an online convolution
  (:class:`pservo.fractional.solver.OnlineConvolution`): O(log^2 n) per
  sample, nothing truncated.
"""

from __future__ import annotations

import math

import numpy as np

from pservo.devices import WallClockPacer
from pservo.devices.base import Device, Sample, ValveRange
from pservo.errors import BadInput
from pservo.fractional import FOTF
from pservo.store.schema import Num, check_table

_FIRST_CHUNK = 1024  # samples of the step response computed at the first advance


#: a rig file's [model] section (pservo.store.schema): unit and range of each key
MODEL_OPTION_FIELDS = {
    "initial_position_m": Num("m", -5.0, 5.0),
    "quantisation_m": Num("m", 0.0, 1e-2),
    "noise_m": Num("m", 0.0, 1e-2),
}


def model_options(section: dict, where: str = "[model]") -> dict:
    """Device options from a rig file's [model] section: ``initial_position_m``
    (m), ``quantisation_m`` (m; 0 or absent: none), ``noise_m`` (m, standard
    deviation; 0 or absent: none). Unknown keys are bad input."""
    out = check_table(section, MODEL_OPTION_FIELDS, where, partial=True)
    if out.get("quantisation_m") == 0.0:
        out["quantisation_m"] = None
    return out


class _RationalZOH:
    """Exact ZOH propagation of a rational model: ``step(u)`` holds u (V) over
    one sample interval and returns the output at the next instant (a dead
    time: module docstring)."""

    def __init__(self, tf: FOTF, ts: float):
        from pservo.devices.expm import expm  # not scipy.linalg's: start-up (issue 12)

        num, den = tf.without_delay().num_den_polys()
        den = np.trim_zeros(np.asarray(den, dtype=float), "f")
        num = np.trim_zeros(np.asarray(num, dtype=float), "f")
        num, den = num / den[0], den / den[0]
        n = den.size - 1
        b = np.concatenate([np.zeros(n + 1 - num.size), num])  # b0 s^n + ... + bn
        self._d = float(b[0])
        self._c = (b[1:] - b[0] * den[1:])[::-1].copy()  # coefficients of s^0 .. s^(n-1)
        # companion form: x_i' = x_{i+1}, x_n' = -a_n x_1 - ... - a_1 x_n + u
        aug = np.zeros((n + 1, n + 1))
        if n > 1:
            aug[: n - 1, 1:n] = np.eye(n - 1)
        if n:
            aug[n - 1, :n] = -den[1:][::-1]
            aug[n - 1, n] = 1.0
        e = expm(aug * ts)
        self._ad, self._bd = e[:n, :n], e[:n, n]
        delay = tf.delay / ts
        self._d_samples = int(math.floor(delay + 1e-9))
        frac = max(0.0, delay - self._d_samples)
        if frac > 1e-9:
            g_rest = scipy.linalg.expm(aug * (1.0 - frac) * ts)[:n, n]  # G((1-f) ts)
            self._b_late, self._b_now = self._bd - g_rest, g_rest
        else:
            self._b_late, self._b_now = np.zeros(n), self._bd
        self._queue = [0.0] * (self._d_samples + 1)  # u_{n-d-1}, ..., u_n
        self._x = np.zeros(n)

    def step(self, u: float) -> float:
        self._queue.append(float(u))
        late = self._queue.pop(0)  # u_{n-d-1}
        now = self._queue[0]  # u_{n-d}
        self._x = self._ad @ self._x + self._b_late * late + self._b_now * now
        return float(self._c @ self._x) + self._d * now


class _FractionalStep:
    """Samples g(j ts) from pservo.fractional.timeresp.step_response."""

    def __init__(self, tf: FOTF, ts: float):
        try:
            from pservo.fractional.timeresp import step_response
        except ImportError as exc:  # the fractional time responses are not installed
            raise BadInput(f"model {tf} has fractional orders and pservo.fractional.timeresp is not available: {exc}") from None
        self._tf, self._ts, self._step = tf, ts, step_response

    def samples(self, j0: int, j1: int) -> np.ndarray:
        t = self._ts * np.arange(j0, j1, dtype=float)
        result = self._step(self._tf, t)
        if isinstance(result, tuple):  # (t, y) like scipy.signal.step
            result = result[-1]
        g = np.asarray(result, dtype=float).reshape(-1)
        if g.size != t.size:
            raise BadInput(f"the step response of {self._tf} came back with {g.size} values for {t.size} times")
        if j0 == 0:
            g[0] = 0.0  # the held step starts just after t = 0
        if not np.all(np.isfinite(g)):
            raise BadInput(f"the step response of {self._tf} is not finite at t = {t[~np.isfinite(g)][0]:g} s")
        return g


class _Superposition:
    """y_n - y0 = sum_{k<n} g_(n-k) u_k over the whole command history (any
    model with a step-response source; used for fractional orders), as an
    online convolution (O(log^2 n) per sample)."""

    def __init__(self, source: _FractionalStep):
        from pservo.fractional.solver import OnlineConvolution

        def kernel(n0: int, n1: int) -> np.ndarray:
            s = source.samples(max(n0 - 1, 0), n1)
            return np.diff(s, prepend=0.0) if n0 == 0 else np.diff(s)

        self._conv = OnlineConvolution(kernel, _FIRST_CHUNK)

    def step(self, u: float) -> float:
        self._conv.push(float(u))
        return self._conv.history()


class ModelDevice(Device):
    """A model (FOTF, valve V relative to centre -> position m) on a virtual clock.

    The valve command is clamped by the Device base (valve saturation); the
    sample time ts is fixed by the first ``advance(ts)`` and every later advance
    must use the same one. ``read()`` gives y at the current instant, plus
    N(0, noise_m) noise (seeded), quantised to ``quantisation_m`` if set.
    """

    kind = "model"
    virtual_clock = True

    def __init__(
        self,
        tf: FOTF,
        seed: int | None = None,
        initial_position_m: float = 0.3,
        quantisation_m: float | None = None,
        noise_m: float = 0.0,
        *,
        valve: ValveRange | None = None,
        rig=None,
        realtime: bool = False,
        model_spec: str | None = None,
    ):
        super().__init__(valve if valve is not None else (rig.valve if rig is not None else None))
        if not isinstance(tf, FOTF):
            raise BadInput(f"model device needs a transfer function, not {tf!r}")
        if not tf.num:
            raise BadInput("model device: the model is zero")
        if tf.relative_degree < 0:
            raise BadInput(f"model {tf} is improper (more s in the numerator than the denominator); it cannot be simulated")
        if quantisation_m is not None and not (quantisation_m > 0 and math.isfinite(quantisation_m)):
            raise BadInput(f"model device: quantisation_m must be positive, not {quantisation_m!r}")
        if not (noise_m >= 0 and math.isfinite(noise_m)):
            raise BadInput(f"model device: noise_m must not be negative, not {noise_m!r}")
        if not math.isfinite(initial_position_m):
            raise BadInput(f"model device: initial_position_m must be finite, not {initial_position_m!r}")
        self.tf = tf
        self.rig = rig
        self.model_spec = model_spec if model_spec is not None else str(tf)
        self.initial_position_m = float(initial_position_m)
        self.quantisation_m = quantisation_m
        self.noise_m = float(noise_m)
        if seed is None:
            seed = int(np.random.SeedSequence().entropy % (2**63))
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise BadInput(f"model device: the seed must be a non-negative integer, not {seed!r}")
        self.seed = int(seed)
        self._rng = np.random.default_rng(self.seed)
        self._pacer = WallClockPacer() if realtime else None
        self.ts: float | None = None
        self._propagator = None  # _RationalZOH or _Superposition, made at the first advance
        self._n = 0  # sample instants passed
        self._u = 0.0  # command held now (V relative to centre)
        self._y = self.initial_position_m  # true output now (m)
        self._sample = self._measure()

    @property
    def t(self) -> float:
        return 0.0 if self.ts is None else self._n * self.ts

    @property
    def position_m(self) -> float:
        """The model's output at the current instant, without noise or quantisation (m)."""
        return self._y

    # Device hooks -------------------------------------------------------------
    def _read(self) -> Sample:
        return self._sample

    def _write(self, valve_v: float) -> None:
        self._u = valve_v - self.valve.centre_v

    def _advance(self, dt_s: float) -> None:
        if not (dt_s > 0.0 and math.isfinite(dt_s)):
            raise BadInput(f"model device: advance needs a positive time step, not {dt_s!r} s")
        if self.ts is None:
            self.ts = float(dt_s)
            if self.tf.is_integer_order:
                self._propagator = _RationalZOH(self.tf, self.ts)
            else:
                self._propagator = _Superposition(_FractionalStep(self.tf, self.ts))
        elif abs(dt_s - self.ts) > 1e-9 * self.ts:
            raise BadInput(f"model device: the sample time is fixed at {self.ts:g} s by the first step; got {dt_s:g} s")
        self._y = self.initial_position_m + self._propagator.step(self._u)
        self._n += 1
        self._sample = self._measure()
        if self._pacer is not None:
            self._pacer.wait_until(self.t)

    def _measure(self) -> Sample:
        y = self._y
        if self.noise_m > 0:
            y += self.noise_m * float(self._rng.standard_normal())
        if self.quantisation_m is not None:
            y = self.quantisation_m * round(y / self.quantisation_m)
        return Sample(t=self.t, position=y)

    def describe(self) -> dict:
        return {
            "kind": self.kind,
            "model": self.model_spec,
            "expression": str(self.tf),
            "seed": self.seed,
            "initial_position_m": self.initial_position_m,
            "quantisation_m": self.quantisation_m,
            "noise_m": self.noise_m,
            "ts": self.ts,
            "valve": vars(self.valve),
            "rig": str(self.rig.path) if self.rig is not None and self.rig.path is not None else None,
        }

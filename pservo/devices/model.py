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
  accuracy at high orders, beyond about 10). Constant cost per sample.
- fractional-order models (long memory): superposition of held steps,

      y_n = y0 + sum_{k<n} (u_k - u_{k-1}) g((n - k) ts),    u_{-1} = 0,

  with g the unit step response from ``pservo.fractional.timeresp.step_response``
  (its docstring states its method and accuracy), sampled in chunks that double
  as the run grows. Cost per sample: one dot product over the history, O(n):
  14 s at 1 ms is about 10^8 multiply-adds in all (bench/sim_speed.py).
"""

from __future__ import annotations

import math

import numpy as np

from pservo.devices import WallClockPacer
from pservo.devices.base import Device, Sample, ValveRange
from pservo.errors import BadInput
from pservo.fractional import FOTF

_FIRST_CHUNK = 1024  # samples of the step response computed at the first advance


def _history_dot(du: np.ndarray, g_rev: np.ndarray, n: int) -> float:
    """sum_{k<n} du[k] g[n-k], with g_rev = g reversed (g[n-k] = g_rev[last-n+k]).

    In blocks of 4096: numpy's dot hands longer vectors to multithreaded BLAS,
    which on a loaded machine costs 20-100 times more than it saves."""
    last = g_rev.size - 1
    total = 0.0
    for k0 in range(0, n, 4096):
        k1 = min(n, k0 + 4096)
        total += float(np.dot(du[k0:k1], g_rev[last - n + k0 : last - n + k1]))
    return total


def model_options(section: dict, where: str = "[model]") -> dict:
    """Device options from a rig file's [model] section: ``initial_position_m``
    (m), ``quantisation_m`` (m; 0 or absent: none), ``noise_m`` (m, standard
    deviation; 0 or absent: none). Unknown keys are bad input."""
    allowed = {"initial_position_m", "quantisation_m", "noise_m"}
    unknown = set(section) - allowed
    if unknown:
        raise BadInput(f"{where}: unknown key(s) {', '.join(sorted(unknown))} (valid: {', '.join(sorted(allowed))})")
    out = {}
    for key, value in section.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise BadInput(f"{where}: {key} must be a number, not {value!r}")
        out[key] = float(value)
    if out.get("quantisation_m") == 0.0:
        out["quantisation_m"] = None
    return out


class _RationalZOH:
    """Exact ZOH propagation of a rational model: ``step(u)`` holds u (V) over
    one sample interval and returns the output at the next instant."""

    def __init__(self, tf: FOTF, ts: float):
        from pservo.devices.expm import expm  # not scipy.linalg's: start-up (issue 12)

        num, den = tf.num_den_polys()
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
        self._x = np.zeros(n)

    def step(self, u: float) -> float:
        self._x = self._ad @ self._x + self._bd * u
        return float(self._c @ self._x) + self._d * u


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
    """y_n - y0 as a sum of held steps over the whole command history (any
    model with a step-response source; used for fractional orders)."""

    def __init__(self, source: _FractionalStep):
        self._source = source
        self._g = np.zeros(0)  # g(j ts), j = 0 .. len-1
        self._g_rev = np.zeros(0)  # g reversed: a forward, contiguous slice is g[n], ..., g[1]
        self._du = np.zeros(_FIRST_CHUNK)  # command increments u_k - u_{k-1} (V)
        self._n = 0  # commands so far
        self._u_prev = 0.0

    def step(self, u: float) -> float:
        n = self._n
        if n >= self._du.size:
            self._du = np.concatenate([self._du, np.zeros(self._du.size)])
        self._du[n] = u - self._u_prev
        self._u_prev = u
        n += 1
        if n >= self._g.size:
            size = max(_FIRST_CHUNK, 2 * self._g.size)
            self._g = np.concatenate([self._g, self._source.samples(self._g.size, size)])
            self._g_rev = self._g[::-1].copy()
        self._n = n
        return _history_dot(self._du, self._g_rev, n)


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

"""Time-stepping solvers for linear fractional-order systems, for loops that
contain nonlinearities (valve saturation) which the Laplace inversion of
:mod:`pservo.fractional.timeresp` cannot see.

:class:`FOStepper` -- convolution quadrature (Lubich, "Discretized fractional
calculus", SIAM J. Math. Anal. 17 (1986) 704-719).  The system
sum a_k D^alpha_k y = sum b_k D^beta_k u (zero initial state, any real orders,
improper allowed: a PI^lambda D^mu controller) is discretised by replacing each
D^alpha at t_n = n h by h^-alpha sum_j omega_j^(alpha) f_(n-j), the weights being
the Taylor coefficients of delta(z)^alpha:

* ``"gl"``: delta(z) = 1 - z, Grunwald-Letnikov, first order;
* ``"bdf2"``: delta(z) = (1 - z)(3 - z)/2, Lubich's BDF2, second order for smooth
  inputs that start from zero (see below).

One step solves sum_j A_j y_(n-j) = sum_j B_j u_(n-j) for y_n, with
A_j = sum_k a_k h^-alpha_k omega_j^(alpha_k) (B likewise): the cost of step n is
two dot products of length n (the memory of a fractional operator).
Measured (tests/test_solver.py, against the exact responses of
:mod:`pservo.fractional.timeresp`) on 1/(s^a + 1) at h = 1e-3 over [0, 5] s:

============  ==========  ==========  ==========  ==========
input         GL a=0.5    GL a=1.5    BDF2 a=0.5  BDF2 a=1.5
============  ==========  ==========  ==========  ==========
ramp t        6.9e-5      4.2e-4      1.9e-6      2.7e-7
step, t>=0.1  6.7e-4      7.7e-4      5.3e-4      3.6e-4
step, t<0.1   3.1e-2      4.4e-4      2.5e-2      1.8e-4
============  ==========  ==========  ==========  ==========

GL is first order; BDF2 is of order min(2, 1 + a) for inputs that start
continuously from zero (the ramp: error / 2.7 and / 4.0 per halving of h), but,
as every convolution quadrature without starting corrections, only first order
for an input with a jump at t = 0 (the step); near t = 0 the solution
behaves like t^a and the error is largest.

:class:`ZOHStepper` -- the exact response to an input held between samples
(digital control with a zero-order hold), y((n+1) h) = sum_j u_j g_(n+1-j),
g the ZOH pulse response of :func:`pservo.fractional.timeresp.zoh_pulse_response`
(Laplace inversion, ~1e-14).  Exact for any (strictly) proper plant; the cost
of step n is one dot product of length n.

:func:`simulate_loop` -- the sampled unity-feedback loop r -> e -> C -> sat ->
ZOH -> P -> y, with the plant exact (:class:`ZOHStepper`) and the controller
discretised by :class:`FOStepper`.  Unsaturated, it converges to the continuous
loop P C / (1 + P C) at first order in h (the hold acts as a half-sample delay):
for the paper's H_FO with C_FO, max abs error on the unit step over [0, 1.4] s
is 2.1e-2 at h = 1e-3 and 2.0e-3 at h = 1e-4 with BDF2 (measured; the tests
check the first order between 2 and 1 ms).
Cost: the memories grow, O(n^2) in all; 14 000 samples (14 s at 1 ms) of that
loop take 0.5 s here.
"""

from __future__ import annotations

import math

import numpy as np

from pservo.errors import BadInput
from pservo.fractional.fotf import FOTF, Terms
from pservo.fractional.timeresp import zoh_pulse_response

METHODS = ("gl", "bdf2")


def binomial_series(alpha: float, n: int) -> np.ndarray:
    """Taylor coefficients of (1 - z)^alpha, j = 0..n-1: w_0 = 1,
    w_j = w_(j-1) (1 - (alpha + 1)/j) (the Grunwald-Letnikov weights; exact recurrence)."""
    j = np.arange(1, n, dtype=float)
    return np.concatenate([[1.0], np.cumprod(1.0 - (alpha + 1.0) / j)]) if n > 0 else np.zeros(0)


def cq_weights(alpha: float, n: int, method: str = "bdf2") -> np.ndarray:
    """Coefficients omega_j, j < n, of delta(z)^alpha for the method's delta (module docstring)."""
    if method == "gl":
        return binomial_series(alpha, n)
    if method == "bdf2":
        # ((1 - z)(3 - z)/2)^alpha = 1.5^alpha (1 - z)^alpha (1 - z/3)^alpha
        first = binomial_series(alpha, n)
        second = binomial_series(alpha, n) * (1.0 / 3.0) ** np.arange(n)
        return 1.5**alpha * np.convolve(first, second)[:n]
    raise BadInput(f"unknown method {method!r} (expected one of: {', '.join(METHODS)})")


def _operator(terms: Terms, n: int, h: float, method: str) -> np.ndarray:
    out = np.zeros(n)
    for coef, expo in terms:
        out += coef * h ** (-expo) * cq_weights(expo, n, method)
    return out


def _delay_samples(tf: FOTF, dt: float) -> int:
    """A dead time of the stepper as a whole number of samples (else bad input)."""
    if not tf.delay:
        return 0
    d = tf.delay / dt
    if tf.delay < 0 or abs(d - round(d)) > 1e-9 * max(1.0, d):
        raise BadInput(
            f"{tf}: a time-stepped dead time must be a whole number of samples of {dt:g} s (got {tf.delay:g} s)"
        )
    return int(round(d))


def _check_dt(dt) -> float:
    try:
        dt = float(dt)
    except (TypeError, ValueError):
        raise BadInput(f"sample time must be a number (s), not {dt!r}") from None
    if not (math.isfinite(dt) and dt > 0):
        raise BadInput(f"sample time must be > 0 (s), not {dt!r}")
    return dt


class FOStepper:
    """y_n of ``tf`` driven by samples u_0, u_1, ... (one :meth:`step` per sample).

    ``method`` ``"gl"`` or ``"bdf2"`` (module docstring for both and their
    accuracy); ``capacity`` is the initial memory length, doubled as needed.
    Cost of step n: O(n)."""

    def __init__(self, tf: FOTF, dt: float, method: str = "bdf2", capacity: int = 4096):
        if not isinstance(tf, FOTF):
            raise BadInput(f"a stepper needs an FOTF, not {type(tf).__name__}")
        if method not in METHODS:
            raise BadInput(f"unknown method {method!r} (expected one of: {', '.join(METHODS)})")
        self.tf, self.dt, self.method = tf, _check_dt(dt), method
        self.delay_samples = _delay_samples(tf, self.dt)
        self._grow(max(16, int(capacity)))
        if self._a[0] == 0.0:
            raise BadInput(f"{tf}: the discretised equation is singular at dt = {self.dt:g}")
        self.reset()

    def _grow(self, n: int) -> None:
        self._a = _operator(self.tf.den, n, self.dt, self.method)
        self._b = _operator(self.tf.num, n, self.dt, self.method)
        if hasattr(self, "_u"):
            self._u = np.concatenate([self._u, np.zeros(n - len(self._u))])
            self._y = np.concatenate([self._y, np.zeros(n - len(self._y))])

    def reset(self) -> None:
        """Back to the zero state (no input so far)."""
        self.n = 0
        self._u = np.zeros(len(self._a))
        self._y = np.zeros(len(self._a))
        self._pending = [0.0] * self.delay_samples

    def step(self, u: float) -> float:
        """Feed u_n, return y_n."""
        if self.delay_samples:  # exp(-d h s): the input d samples late, exactly
            self._pending.append(float(u))
            u = self._pending.pop(0)
        n = self.n
        if n >= len(self._a):
            self._grow(2 * len(self._a))
        self._u[n] = u
        # sum_j A_j y_(n-j) = sum_j B_j u_(n-j); histories reversed by slicing
        acc = np.dot(self._b[: n + 1], self._u[n::-1])
        if n:
            acc -= np.dot(self._a[1 : n + 1], self._y[n - 1 :: -1])
        y = acc / self._a[0]
        self._y[n] = y
        self.n = n + 1
        return float(y)

    def run(self, u) -> np.ndarray:
        """All outputs for an input sequence (from the current state)."""
        return np.array([self.step(x) for x in np.asarray(u, dtype=float)])


class ZOHStepper:
    """Exact sampled output of a proper ``tf`` whose input is held between samples.

    ``step(u_n)`` applies u_n on [n dt, (n+1) dt) and returns y((n+1) dt), the
    value before the next input takes effect (for a biproper tf, without the
    next sample's feedthrough).  ``output()`` is the current y(n dt)."""

    def __init__(self, tf: FOTF, dt: float, capacity: int = 4096):
        if not isinstance(tf, FOTF):
            raise BadInput(f"a stepper needs an FOTF, not {type(tf).__name__}")
        if not tf.is_proper:
            raise BadInput(f"{tf} is improper: no ZOH response (relative degree {tf.relative_degree:g})")
        self.tf, self.dt = tf, _check_dt(dt)
        self._g = zoh_pulse_response(tf, max(16, int(capacity)) + 1, self.dt)
        self.reset()

    def reset(self) -> None:
        self.n = 0
        self._u = np.zeros(len(self._g))
        self._y = 0.0

    def output(self) -> float:
        return self._y

    def step(self, u: float) -> float:
        n = self.n
        if n + 2 > len(self._g):
            self._g = zoh_pulse_response(self.tf, 2 * len(self._g), self.dt)
            self._u = np.concatenate([self._u, np.zeros(len(self._g) - len(self._u))])
        self._u[n] = u
        self._y = float(np.dot(self._g[1 : n + 2], self._u[n::-1]))
        self.n = n + 1
        return self._y


def simulate_loop(
    plant: FOTF,
    controller: FOTF,
    reference,
    dt: float,
    u_min: float = -math.inf,
    u_max: float = math.inf,
    method: str = "bdf2",
) -> tuple[np.ndarray, np.ndarray]:
    """Sampled unity-feedback loop (module docstring): at t_n = n dt,
    e_n = r_n - y_n, u_n = clip(C e_n, u_min, u_max) held until t_(n+1).

    ``plant`` strictly proper (so that y_n does not depend on u_n), reference
    samples r_n.  Returns (y, u), both of the length of ``reference``; y[0] = 0.
    The controller keeps the memory of e (no anti-windup)."""
    r = np.asarray(reference, dtype=float)
    if r.ndim != 1 or not np.all(np.isfinite(r)):
        raise BadInput("reference must be a 1-D array of finite samples")
    if not (isinstance(plant, FOTF) and plant.is_strictly_proper):
        raise BadInput("the plant of a sampled loop must be a strictly proper FOTF")
    if not u_min < u_max:
        raise BadInput(f"output limits need u_min < u_max, not {u_min} >= {u_max}")
    p = ZOHStepper(plant, dt, capacity=len(r) + 1)
    c = FOStepper(controller, dt, method=method, capacity=len(r) + 1)
    y, u = np.zeros(len(r)), np.zeros(len(r))
    for n in range(len(r)):
        u[n] = min(max(c.step(r[n] - y[n]), u_min), u_max)
        nxt = p.step(u[n])
        if n + 1 < len(r):
            y[n + 1] = nxt
    return y, u


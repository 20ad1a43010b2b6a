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
A_j = sum_k a_k h^-alpha_k omega_j^(alpha_k) (B likewise).  The two memory sums
(the whole history: nothing is truncated) are online convolutions
(:class:`OnlineConvolution`, Hairer-Lubich-Schlichte blocks, FFT for the long
ones): O(log^2 n) amortised per step, equal to the direct sums to rounding
(measured 2e-13 on the paper's loop over 4000 steps).

Start: for a proper tf the first sample is the height of a step whose
response u_0 S(t) is exact (:func:`pservo.fractional.timeresp.step_response`);
the quadrature handles u - u_0, which starts from zero (Lubich's remedy for
the t^a behaviour at 0).  So y_0 = u_0 H(inf) (0 for 1/(s^0.5+1), which was
1/(1 + h^-0.5) before), a step input is exact to 1e-14, and the rows "step"
below improve to that; ``start="none"`` gives the plain quadrature.
Measured (tests/test_solver.py, against the exact responses of
:mod:`pservo.fractional.timeresp`) on 1/(s^a + 1) at h = 1e-3 over [0, 5] s:

============  ==========  ==========  ==========  ==========
input         GL a=0.5    GL a=1.5    BDF2 a=0.5  BDF2 a=1.5
============  ==========  ==========  ==========  ==========
ramp t        6.9e-5      4.2e-4      1.9e-6      2.7e-7
step, t>=0.1  6.7e-4      7.7e-4      5.3e-4      3.6e-4
step, t<0.1   3.1e-2      4.4e-4      2.5e-2      1.8e-4
============  ==========  ==========  ==========  ==========

(the step rows with ``start="none"``; with the default exact start, below, a
step input is exact to 1e-14.)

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
Cost: a compiled loop (numba) for the short blocks, FFT for the long ones:
O(n log^2 n) in all, no BLAS (no thread contention); bench/fo_accuracy.py
prints the cost against 1e3 .. 1e6 steps.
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
        # the factor (1 - z/3)^alpha has coefficients below 3^-j: 40 of them reach
        # rounding, so the product is a short convolution (O(40 n), not O(n^2))
        first = binomial_series(alpha, n)
        m = min(n, 40)
        second = binomial_series(alpha, m) * (1.0 / 3.0) ** np.arange(m)
        out = np.zeros(n)
        for i, c in enumerate(second):
            out[i:] += c * first[: n - i]
        return 1.5**alpha * out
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


#: Blocks of the online convolution at or above this length are summed by FFT.
FFT_BLOCK = 64


def _lowbit(n: int) -> int:
    return n & -n


class OnlineConvolution:
    """acc[n] = sum_{k<n} a[n-k] x[k], available before x[n] is known (the
    history term of an implicit step), at O(log^2 n) amortised cost per value.

    The pairs (n, k), k < n, are covered once each by squares (Hairer, Lubich
    and Schlichte, "Fast numerical solution of nonlinear Volterra convolution
    equations", SIAM J. Sci. Stat. Comput. 6 (1985) 532-541): with L = 2^l the
    highest bit where k and n differ, k lies in a block [jL, (j+1)L) with j
    even and n in [(j+1)L, (j+2)L).  So when x[m] arrives, the block of the
    last L = lowbit(m+1) values is complete, and its contribution to the next
    L outputs (lags 1 .. 2L-1) is added at once: by direct sums below
    ``FFT_BLOCK``, by FFT above.  Contributions beyond the current capacity
    are deferred until it doubles, so the kernel is needed only up to the
    capacity.  Nothing is truncated: the sums are those of the direct O(n^2)
    convolution, to rounding (FFT: ~1e-16 log2(L) relative to sum |a| |x|).

    ``kernel(n0, n1)`` returns a[n0:n1]; it is called with growing ranges.
    ``capacity``: the expected number of values (it grows by doubling)."""

    def __init__(self, kernel, capacity: int = 1024):
        self._kernel = kernel
        self.n = 0
        cap = max(16, int(capacity))
        self._a = np.asarray(kernel(0, cap + 1), dtype=float)
        self._x = np.zeros(cap)
        self._acc = np.zeros(cap + 1)
        self._deferred: list[tuple[int, int]] = []  # blocks (k0, k1) whose outputs run past the capacity

    @property
    def head(self) -> float:
        """a[0], the weight of the value not yet pushed."""
        return float(self._a[0])

    def history(self) -> float:
        """acc[n]: the sum over the values pushed so far."""
        return float(self._acc[self.n])

    def _add_block(self, k0: int, k1: int, o0: int, o1: int) -> None:
        """acc[o] += sum_{k0 <= k < k1} a[o - k] x[k] for o0 <= o < o1."""
        if o1 <= o0:
            return
        lb = k1 - k0
        lag0, lag1 = o0 - (k1 - 1), o1 - 1 - k0
        block, kern = self._x[k0:k1], self._a[lag0 : lag1 + 1]
        if lb < FFT_BLOCK:
            part = np.convolve(block, kern)[lb - 1 : lb - 1 + (o1 - o0)]
        else:
            nfft = 1 << (lb + len(kern) - 1).bit_length()
            part = np.fft.irfft(np.fft.rfft(block, nfft) * np.fft.rfft(kern, nfft), nfft)[lb - 1 : lb - 1 + (o1 - o0)]
        self._acc[o0:o1] += part

    def _grow(self) -> None:
        old = len(self._x)
        cap = 2 * old
        self._x = np.concatenate([self._x, np.zeros(cap - old)])
        self._acc = np.concatenate([self._acc, np.zeros(cap + 1 - len(self._acc))])
        self._a = np.concatenate([self._a, np.asarray(self._kernel(len(self._a), cap + 1), dtype=float)])
        deferred, self._deferred = self._deferred, []
        for k0, k1 in deferred:  # their outputs in [old + 1, 2 (k1 - k0) + k0]
            end = k1 + (k1 - k0)
            self._add_block(k0, k1, old + 1, min(end, cap + 1))
            if end > cap + 1:
                self._deferred.append((k0, k1))  # cannot happen (end <= 2 k1 <= cap); kept for safety

    def push(self, x: float) -> None:
        m = self.n
        if m >= len(self._x):
            self._grow()
        self._x[m] = x
        size = _lowbit(m + 1)
        end = m + 1 + size
        cap = len(self._acc)
        self._add_block(m + 1 - size, m + 1, m + 1, min(end, cap))
        if end > cap:
            self._deferred.append((m + 1 - size, m + 1))
        self.n = m + 1


class FOStepper:
    """y_n of ``tf`` driven by samples u_0, u_1, ... (one :meth:`step` per sample).

    ``method`` ``"gl"`` or ``"bdf2"`` (module docstring for both and their
    accuracy).  The memory sums are online convolutions
    (:class:`OnlineConvolution`): the same sums as the direct quadrature, at
    O(log^2 n) amortised cost per step, with nothing truncated.

    ``start="exact"`` (default for a proper tf): the first sample is taken as
    the height of a step, whose response u_0 S(t_n) is exact (S from
    :func:`pservo.fractional.timeresp.step_response`); the quadrature handles
    u_n - u_0 only, which starts from zero.  So y_0 = u_0 H(inf) (0 for a
    strictly proper tf) and a step input is exact; smooth inputs keep the
    method's order.  ``start="none"``: the plain quadrature (improper tf, such
    as a controller, always)."""

    def __init__(self, tf: FOTF, dt: float, method: str = "bdf2", capacity: int = 4096, start: str | None = None):
        if not isinstance(tf, FOTF):
            raise BadInput(f"a stepper needs an FOTF, not {type(tf).__name__}")
        if method not in METHODS:
            raise BadInput(f"unknown method {method!r} (expected one of: {', '.join(METHODS)})")
        if start not in (None, "exact", "none"):
            raise BadInput(f"start must be 'exact' or 'none', not {start!r}")
        self.tf, self.dt, self.method = tf, _check_dt(dt), method
        self.delay_samples = _delay_samples(tf, self.dt)
        if start is None:
            start = "exact" if tf.is_proper else "none"
        if start == "exact" and not tf.is_proper:
            raise BadInput(f"{tf} is improper: its step response is not a function, so start='exact' does not apply")
        self.start = start
        self._capacity = max(16, int(capacity))
        self._rational = tf.without_delay()
        head = _operator(self._rational.den, 1, self.dt, self.method)[0]
        if head == 0.0:
            raise BadInput(f"{tf}: the discretised equation is singular at dt = {self.dt:g}")
        self.reset()

    def _kernel(self, terms: Terms):
        cache: dict = {}

        def kernel(n0: int, n1: int) -> np.ndarray:
            full = cache.get("w")
            if full is None or len(full) < n1:
                full = cache["w"] = _operator(terms, max(n1, 2 * (0 if full is None else len(full))), self.dt, self.method)
            return full[n0:n1]

        return kernel

    def _step_samples(self, n0: int, n1: int) -> np.ndarray:
        from pservo.fractional.timeresp import step_response

        return step_response(self._rational, self.dt * np.arange(n0, n1))

    def reset(self) -> None:
        """Back to the zero state (no input so far)."""
        self.n = 0
        self._conv_y = OnlineConvolution(self._kernel(self._rational.den), self._capacity)
        self._conv_u = OnlineConvolution(self._kernel(self._rational.num), self._capacity)
        self._pending = [0.0] * self.delay_samples
        self._u0 = 0.0
        self._s = np.zeros(0)

    def step(self, u: float) -> float:
        """Feed u_n, return y_n."""
        if self.delay_samples:  # exp(-d h s): the input d samples late, exactly
            self._pending.append(float(u))
            u = self._pending.pop(0)
        n = self.n
        u = float(u)
        exact = 0.0
        if self.start == "exact":
            if n == 0:
                self._u0 = u
            if n >= len(self._s):
                self._s = np.concatenate([self._s, self._step_samples(len(self._s), max(1024, 2 * len(self._s)))])
            exact = self._u0 * float(self._s[n])
            u -= self._u0
        cu, cy = self._conv_u, self._conv_y
        y_cq = (cu.head * u + cu.history() - cy.history()) / cy.head
        cu.push(u)
        cy.push(y_cq)
        self.n = n + 1
        return exact + y_cq

    def run(self, u) -> np.ndarray:
        """All outputs for an input sequence (from the current state)."""
        return np.array([self.step(x) for x in np.asarray(u, dtype=float)])


class ZOHStepper:
    """Exact sampled output of a proper ``tf`` whose input is held between samples.

    ``step(u_n)`` applies u_n on [n dt, (n+1) dt) and returns y((n+1) dt), the
    value before the next input takes effect (for a biproper tf, without the
    next sample's feedthrough).  ``output()`` is the current y(n dt).  The sum
    y((n+1) dt) = sum_k g_(n+1-k) u_k over the whole history is an
    :class:`OnlineConvolution` of the exact pulse response g
    (:func:`pservo.fractional.timeresp.zoh_pulse_response`, whose values carry
    the inversion's checked error, <= 1e-10 and typically 1e-14): O(log^2 n)
    per step, nothing truncated.  A dead time is in g (exact shift)."""

    def __init__(self, tf: FOTF, dt: float, capacity: int = 4096):
        if not isinstance(tf, FOTF):
            raise BadInput(f"a stepper needs an FOTF, not {type(tf).__name__}")
        if not tf.is_proper:
            raise BadInput(f"{tf} is improper: no ZOH response (relative degree {tf.relative_degree:g})")
        if tf.delay < 0:
            raise BadInput(f"{tf} is not causal (negative dead time)")
        self.tf, self.dt = tf, _check_dt(dt)
        self._capacity = max(16, int(capacity))
        self.reset()

    def _kernel(self, n0: int, n1: int) -> np.ndarray:
        from pservo.fractional.timeresp import step_response

        t = self.dt * np.arange(max(n0 - 1, 0), n1)
        s = step_response(self.tf, t)
        g = np.diff(s, prepend=0.0) if n0 == 0 else np.diff(s)
        return g

    def reset(self) -> None:
        self.n = 0
        self._conv = OnlineConvolution(self._kernel, self._capacity)
        self._y = 0.0

    def output(self) -> float:
        return self._y

    def step(self, u: float) -> float:
        self._conv.push(float(u))
        self._y = self._conv.history()
        self.n += 1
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
    The controller keeps the memory of e (no anti-windup).  The three memory
    sums (plant pulse response, controller numerator and denominator) are
    online convolutions (:class:`OnlineConvolution`): a compiled loop for the
    short blocks, FFT for the long ones, O(n log^2 n) in all."""
    r = np.asarray(reference, dtype=float)
    if r.ndim != 1 or not np.all(np.isfinite(r)):
        raise BadInput("reference must be a 1-D array of finite samples")
    if not (isinstance(plant, FOTF) and plant.is_strictly_proper):
        raise BadInput("the plant of a sampled loop must be a strictly proper FOTF")
    if plant.delay < 0:
        raise BadInput(f"the plant {plant} is not causal (negative dead time)")
    if not isinstance(controller, FOTF):
        raise BadInput(f"the controller must be an FOTF, not {type(controller).__name__}")
    if method not in METHODS:
        raise BadInput(f"unknown method {method!r} (expected one of: {', '.join(METHODS)})")
    if not u_min < u_max:
        raise BadInput(f"output limits need u_min < u_max, not {u_min} >= {u_max}")
    dt = _check_dt(dt)
    n = len(r)
    if n == 0:
        return np.zeros(0), np.zeros(0)
    d_ctrl = _delay_samples(controller, dt)
    ctrl = controller.without_delay()
    a = _operator(ctrl.den, n + 1, dt, method)
    b = _operator(ctrl.num, n + 1, dt, method)
    if a[0] == 0.0:
        raise BadInput(f"{controller}: the discretised equation is singular at dt = {dt:g}")
    g = zoh_pulse_response(plant, n + 1, dt)
    y, u = np.zeros(n), np.zeros(n)
    w, v = np.zeros(n), np.zeros(n)
    acc_p, acc_a, acc_b = np.zeros(n + 1), np.zeros(n + 1), np.zeros(n + 1)
    kernel = _loop_kernel()
    spectra: dict = {}  # rfft of the lags 1 .. 2L-1 of each kernel, per block length L
    m = 0
    while m < n:
        m = kernel(m, n, r, y, u, w, v, g, a, b, acc_p, acc_a, acc_b, float(u_min), float(u_max), d_ctrl, LOOP_FFT_BLOCK)
        if m < n:  # step m - 1 closed a long block: its contributions to the next L outputs by FFT
            size = _lowbit(m)
            o1 = min(m + size, n + 1)
            nfft = 4 * size
            for i, (x, kern, acc) in enumerate(((u, g, acc_p), (v, a, acc_a), (w, b, acc_b))):
                key = (i, size)
                if key not in spectra:
                    spectra[key] = np.fft.rfft(kern[1 : min(2 * size, len(kern))], nfft)
                part = np.fft.irfft(np.fft.rfft(x[m - size : m], nfft) * spectra[key], nfft)
                acc[m:o1] += part[size - 1 : size - 1 + (o1 - m)]
    return y, u


#: Blocks of the compiled loop at or above this length are summed by FFT.
LOOP_FFT_BLOCK = 256


_KERNEL = None


def _loop_kernel():
    """The compiled loop of :func:`simulate_loop` (numba, made at first use)."""
    global _KERNEL
    if _KERNEL is None:
        from numba import njit

        @njit(cache=True)
        def kernel(m0, n, r, y, u, w, v, g, a, b, acc_p, acc_a, acc_b, u_min, u_max, d_ctrl, fft_block):
            """Steps m0.. until a block of fft_block or more closes (returns the
            next step) or the end (returns n).  w: the controller's input, the
            error d_ctrl samples late (its dead time); v: its output."""
            for m in range(m0, n):
                y[m] = acc_p[m]
                if m + d_ctrl < n:
                    w[m + d_ctrl] = r[m] - y[m]
                v[m] = (b[0] * w[m] + acc_b[m] - acc_a[m]) / a[0]
                um = v[m]
                if um > u_max:
                    um = u_max
                elif um < u_min:
                    um = u_min
                u[m] = um
                size = (m + 1) & -(m + 1)
                if size >= fft_block:
                    return m + 1
                k0 = m + 1 - size
                o1 = min(m + 1 + size, n + 1)
                for o in range(m + 1, o1):
                    sp, sa, sb = 0.0, 0.0, 0.0
                    for k in range(k0, m + 1):
                        sp += g[o - k] * u[k]
                        sa += a[o - k] * v[k]
                        sb += b[o - k] * w[k]
                    acc_p[o] += sp
                    acc_a[o] += sa
                    acc_b[o] += sb
            return n

        _KERNEL = kernel
    return _KERNEL

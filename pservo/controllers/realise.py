"""Per-sample realisations of the operators s^a (0 < |a| < 2) of a controller.

Each operator becomes an :class:`OperatorDesign` (immutable coefficients,
cached per order, sample time and implementation) and, in a running
controller, an :class:`OperatorState` (its states). All realisations cost a
fixed number of float operations per sample except the Grunwald-Letnikov
form with ``memory = 0`` (full memory, for comparison only).

Methods (``[implementation] method``):

* ``fit`` (default for fopid): a direct discrete design, n real zero/pole
  pairs (the fewest, at most ``order``, whose error on the band is within
  ``tolerance_db`` / ``tolerance_deg``) fitted by least squares to (jw)^a at z = e^{jw ts} over
  [w_low, w_high] (:func:`pservo.fractional.approx.fit_power`), the gain above
  the band capped at ``high_gain_cap`` times |(jw)^a| up to Nyquist. For
  a <= -1 a trapezoidal accumulator (exact Tustin integral) carries the -1.
  Measured at ts = 1 ms on [0.1, 300] rad/s with the defaults (order 8,
  tolerances 0.02 dB / 0.2 deg, cap 4): s^1.134 with 8 states within
  0.016 dB / 0.19 deg, s^-0.011 with 5 states within 0.011 dB / 0.035 deg;
  the paper's whole C_FO(z) within 0.014 dB / 0.19 deg of C_FO(jw), against
  0.29 dB / 17 deg for Oustaloup (order 9; refined 0.19 dB / 13 deg) and
  0.15 dB / 9.8 deg for Grunwald-Letnikov (bench/controller.py). The cap
  trades accuracy for noise: cap 2 gives 0.035 dB / 0.39 deg and 38 % less
  noise gain.
* ``oustaloup`` / ``refined-oustaloup``: the continuous approximation over
  [w_low, w_high] with ``order`` zero/pole pairs (refined: + 2), mapped by
  Tustin prewarped at w_high. The integer part of an order in (1, 2) is a
  Tustin differentiator w_f s / (s + w_f), not prewarped (exact as w -> 0),
  w_f = ``derivative_filter`` or, when that is 0, min(10 w_high, pi / (2 ts)).
  Oustaloup's edge errors (about half the phase at the band edges) make these
  the less accurate choices.
* ``grunwald-letnikov``: y_n = ts^-a sum_{j=0}^{L} w_j x_{n-j},
  w_0 = 1, w_j = w_{j-1} (1 - (a + 1)/j) (Podlubny 1999, ch. 7), first order in
  ts; ``memory`` = L samples (short-memory principle), 0 = full memory (cost
  grows with every sample: shown in the bench to say why it is not used).
* ``tustin`` (pid, its default): trapezoidal integral and Tustin of
  Kd w_f s / (s + w_f) without prewarping (exact as w -> 0),
  w_f = ``derivative_filter`` (default 1000 rad/s: 0.95 dB / 8.8 deg off the
  ideal PID at 300 rad/s, the filter's own 0.92 dB / 8.9 deg in continuous
  time, 3 states). A pid may also use ``fit`` for its derivative (within
  0.05 dB / 0.3 deg on the band).

Realisation: a cascade of first-order sections (the real-root special case
of second-order sections) in the scaled form
y = x + r v, v <- v + c (x - v), with c = 1 - p and r = (p - q)/(1 - p) for
(1 - q z^-1)/(1 - p z^-1): every state is of the size of the signal and the
pole enters as 1 - p, so roots within 1e-5 of z = 1 keep their precision in
single precision too. Each pole is paired with the zero nearest in frequency
and the highest corners run first, so that no rounding is amplified by the
boost that follows (the float C export stays within 5e-5 of double). Plain
Python floats: cheaper than numpy at this size (1.5 us per FOPID update).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from itertools import accumulate, islice, repeat
from operator import mul, sub

import numpy as np

from pservo.controllers.params import Implementation
from pservo.errors import BadInput
from pservo.fractional.fotf import FOTF

# The designs (pservo.fractional.approx: scipy.optimize) are imported where they run:
# a controller built from a stored realisation (pservo.controllers.realisation) never loads them.


@dataclass(frozen=True)
class OperatorDesign:
    """Coefficients of one operator s^a at sample time ts (s)."""

    a: float
    ts: float
    kind: str  #: "sections" or "gl"
    gain: float = 1.0
    r: tuple[float, ...] = ()
    c: tuple[float, ...] = ()
    integrator: bool = False  #: a trapezoidal accumulator follows the sections
    gl_weights: tuple[float, ...] = ()  #: Grunwald-Letnikov weights times ts^-a
    full_memory: bool = False
    #: the rational part, with its measured errors (fresh designs only; not compared: the coefficients are)
    approx: "RationalApprox | None" = field(default=None, compare=False)
    max_mag_db: float | None = None  #: the rational part's max |dB| error against (jw)^a on its band
    max_phase_deg: float | None = None  #: ...and its max |deg| error (None: no rational part, or GL)

    @property
    def states(self) -> int:
        if self.kind == "gl":
            return len(self.gl_weights)
        return len(self.r) + (2 if self.integrator else 0)

    def freqresp(self, w) -> np.ndarray:
        """Frequency response of the discrete operator at z = e^{jw ts}, w in rad/s."""
        w = np.asarray(w, dtype=float)
        zi = np.exp(-1j * w * self.ts)
        if self.kind == "gl":
            if self.full_memory:  # the whole binomial series: ts^-a (1 - z^-1)^a
                return self.ts ** (-self.a) * (1.0 - zi) ** self.a
            return np.polyval(np.asarray(self.gl_weights[::-1]), zi)
        h = np.full(w.shape, self.gain, dtype=complex)
        for r, c in zip(self.r, self.c):
            h = h * (1.0 + r * c * zi / (1.0 - (1.0 - c) * zi))
        if self.integrator:
            h = h * (self.ts / 2.0) * (1.0 + zi) / (1.0 - zi)
        return h


def _sections_from(approx: RationalApprox) -> tuple[tuple[float, ...], tuple[float, ...]]:
    if len(approx.zeros) != len(approx.poles):
        raise ValueError("a section cascade needs as many zeros as poles")
    # Pair each pole with the zero nearest in frequency (both sorted) so that no
    # section has a large gain of its own, and run the highest corners first:
    # rounding made in a section is then not amplified by the boost above the
    # band that follows it (measured: float C within 1e-4 of double).
    e = np.sort(np.asarray(approx.one_minus_zeros, dtype=float))[::-1]
    c = np.sort(np.asarray(approx.one_minus_poles, dtype=float))[::-1]
    return tuple(float(x) for x in (e - c) / c), tuple(float(x) for x in c)


def _rolloff(ts: float, w_f: float, differentiate: bool) -> RationalApprox:
    """Tustin of w_f/(s + w_f), prewarped at w_f (its DC gain is 1 either way),
    or of the differentiator w_f s/(s + w_f) without prewarping.

    The bilinear map with K = w0/tan(w0 ts/2) gives K (1 - z^-1)/(1 + z^-1) ->
    jw K ts/2 as w -> 0: prewarped, the derivative would be K ts/2 low at every
    frequency in the band (0.915 for w_f = 1000 rad/s at 1 ms, pi/4 at
    pi/(2 ts)). With K = 2/ts it tends to jw exactly.
    """
    from pservo.fractional.approx import RationalApprox, tustin

    target = FOTF.s_power(1.0) if differentiate else FOTF.constant(1.0)
    zeros = [0.0] if differentiate else []
    top = min(w_f, 0.9 * math.pi / ts)
    cont = RationalApprox(zeros, [-w_f], w_f, target, top / 100, top, "first-order roll-off")
    return tustin(cont, ts) if differentiate else tustin(cont, ts, top)


def _fewest_states_fit(a: float, ts: float, impl: Implementation) -> RationalApprox:
    """The fit with the fewest states (at most ``order``) within the tolerances,
    searched downwards from ``order`` while the next smaller still meets them."""
    from pservo.fractional.approx import fit_power

    def fit(n):
        return fit_power(a, impl.w_low, impl.w_high, n, ts, high_gain_cap=impl.high_gain_cap)

    def within(f):
        return f.max_mag_db <= impl.tolerance_db and f.max_phase_deg <= impl.tolerance_deg

    best = fit(impl.order)
    if not within(best):
        return best
    for n in range(impl.order - 1, 0, -1):
        smaller = fit(n)
        if not within(smaller):
            break
        best = smaller
    return best


def _combine(parts: list[RationalApprox], ts: float, a: float, w_low: float, w_high: float, method: str) -> RationalApprox:
    from pservo.fractional.approx import RationalApprox

    e = np.concatenate([p.one_minus_zeros for p in parts])
    c = np.concatenate([p.one_minus_poles for p in parts])
    gain = float(np.prod([p.gain for p in parts]))
    return RationalApprox(1.0 - e, 1.0 - c, gain, FOTF.s_power(a), w_low, w_high, method, ts, e, c)


@lru_cache(maxsize=512)
def design_operator(a: float, ts: float, impl: Implementation) -> OperatorDesign:
    """The discrete realisation of s^a (0 < |a| < 2) at sample time ts (s), cached."""
    if not (0 < abs(a) < 2):
        raise BadInput(f"operator order {a} is outside (0, 2) in magnitude")
    method = impl.method
    if method == "grunwald-letnikov":
        length = impl.memory + 1 if impl.memory > 0 else 1
        weights = [1.0]
        for j in range(1, length):
            weights.append(weights[-1] * (1.0 - (a + 1.0) / j))
        scale = ts ** (-a)
        return OperatorDesign(a, ts, "gl", gl_weights=tuple(scale * x for x in weights), full_memory=impl.memory == 0)

    integrator, rest = (True, a + 1.0) if a <= -1 else (False, a)
    parts: list[RationalApprox] = []
    w_f = impl.derivative_filter
    if method == "tustin":
        if abs(rest) not in (0.0, 1.0):
            raise BadInput(f"the tustin (pid) implementation runs orders 1 and -1 only, not {a}")
        if rest == 1.0:
            parts.append(_rolloff(ts, w_f if w_f > 0 else 1000.0, differentiate=True))
    elif rest != 0.0:
        if method == "fit":
            parts.append(_fewest_states_fit(rest, ts, impl))
            if rest > 0 and w_f > 0:
                parts.append(_rolloff(ts, w_f, differentiate=False))
        else:
            from pservo.fractional.approx import oustaloup, refined_oustaloup, tustin

            design = oustaloup if method == "oustaloup" else refined_oustaloup
            frac = rest
            if rest >= 1:
                frac = rest - 1.0
                wd = w_f if w_f > 0 else min(10 * impl.w_high, math.pi / (2 * ts))
                parts.append(_rolloff(ts, wd, differentiate=True))
            elif rest > 0 and w_f > 0:
                parts.append(_rolloff(ts, w_f, differentiate=False))
            if frac != 0.0:
                cont = design(frac, impl.w_low, impl.w_high, impl.order)
                parts.append(tustin(cont, ts, impl.w_high))
    if not parts:
        r, c, gain, approx = (), (), 1.0, None
    else:
        approx = _combine(parts, ts, rest, impl.w_low, min(impl.w_high, 0.99 * math.pi / ts), method)
        r, c = _sections_from(approx)
        gain = approx.gain
    errors = {} if approx is None else {"max_mag_db": float(approx.max_mag_db), "max_phase_deg": float(approx.max_phase_deg)}
    return OperatorDesign(a, ts, "sections", gain, r, c, integrator, approx=approx, **errors)


def _prefix_sums(w: tuple[float, ...]) -> tuple[float, ...]:
    """S_m = sum_{j<=m} w_j (running sums, double)."""
    return tuple(accumulate(w))


class OperatorState:
    """The running states of one operator.

    Sections: ``v`` holds the n section states, then (with an accumulator) the
    accumulator and the previous accumulator input; its identity never changes
    (the controller's fast path binds it). :meth:`advance` runs one sample in
    place. Grunwald-Letnikov: ``hist`` holds past inputs, most recent first;
    :meth:`step` computes without changing anything and :meth:`commit` accepts.
    """

    __slots__ = ("design", "k", "r", "c", "n", "v", "half_ts", "hist", "w", "wsum", "y")

    def __init__(self, design: OperatorDesign, k: float):
        self.design = design
        self.k = k * design.gain if design.kind == "sections" else k
        self.r, self.c = design.r, design.c
        self.n = len(design.r)
        self.half_ts = design.ts * 0.5 if design.integrator else None
        self.w = design.gl_weights
        self.wsum = _prefix_sums(self.w)
        self.v = [0.0] * (self.n + (2 if design.integrator else 0))
        self.reset()

    def reset(self) -> None:
        self.v[:] = [0.0] * len(self.v)
        self.hist = []
        self.y = 0.0

    def advance(self, x: float) -> float:
        """One sample, states updated: the output for input x."""
        if self.design.kind == "gl":
            y = self.step(x)
            self.commit(x)
            return y
        v, r, c = self.v, self.r, self.c
        for i in range(self.n):
            vi = v[i]
            y = x + r[i] * vi
            v[i] = vi + c[i] * (x - vi)
            x = y
        if self.half_ts is not None:  # trapezoidal accumulator: acc + ts/2 (x + x_prev)
            n = self.n
            acc = v[n] + self.half_ts * (x + v[n + 1])
            v[n + 1] = x
            v[n] = x = acc
        return self.k * x

    def step(self, x: float) -> float:
        """The output for input x, nothing changed."""
        if self.design.kind == "gl":
            hist = self.hist
            if self.design.full_memory and len(hist) + 1 > len(self.w):
                self._extend_weights(len(hist) + 1)
            # sum_j w_j x_{n-j} = x_n sum_{j<=m} w_j + sum_{j>=1} w_j (x_{n-j} - x_n):
            # the big weights of ts^-a cancel in the differences, not in the sum
            return self.k * (x * self.wsum[len(hist)] + sum(map(mul, islice(self.w, 1, None), map(sub, hist, repeat(x)))))
        saved = self.v[:]
        y = self.advance(x)
        self.v[:] = saved
        return y

    def commit(self, x: float) -> None:
        """GL: accept input x into the history."""
        self.hist.insert(0, x)
        if not self.design.full_memory and len(self.hist) >= len(self.w):
            self.hist.pop()

    def _extend_weights(self, length: int) -> None:
        a = self.design.a
        w = list(self.w)
        scale = self.design.ts ** (-a)
        raw = w[-1] / scale
        for j in range(len(w), max(length, 2 * len(w))):
            raw *= 1.0 - (a + 1.0) / j
            w.append(scale * raw)
        self.w = tuple(w)
        self.wsum = _prefix_sums(self.w)

    def dc_gain(self) -> float:
        """Steady-state output per unit constant input (inf with an accumulator)."""
        if self.design.integrator:
            return math.inf
        if self.design.kind == "gl":
            return self.k * self.wsum[-1]
        g = self.k
        for r in self.r:
            g *= 1.0 + r
        return g

    def preload_for_output(self, x_in: float, y_target: float) -> None:
        """States for a bumpless start: the next output, for input x_in, is y_target.

        Sections: the steady state of x_in held constant (no transient), plus
        the offset put on the slowest section's state, so that the mismatch
        fades with the longest time constant (1/(ts c_min) s) instead of jumping.
        The output is affine in that state: two probes give it. With an
        accumulator, the accumulator takes the mismatch; Grunwald-Letnikov: a
        constant past input chosen the same way.
        """
        if self.design.integrator or (self.n == 0 and self.design.kind == "sections"):
            self.preload(x_in, y_target)
            return
        if self.design.kind == "gl":
            self.preload(0.0)
            y0 = self.step(x_in)
            self.preload(1.0)
            y1 = self.step(x_in)
            self.preload((y_target - y0) / (y1 - y0) if y1 != y0 else 0.0)
        else:
            j = min(range(self.n), key=lambda i: self.c[i])
            self._chain(x_in, j, x_in)
            y0 = self.step(x_in)
            self._chain(x_in, j, x_in + 1.0)
            y1 = self.step(x_in)
            self._chain(x_in, j, x_in + ((y_target - y0) / (y1 - y0) if y1 != y0 else 0.0))
        self.y = y_target

    def _chain(self, x: float, j: int, vj: float) -> None:
        """Every section at the steady state of its input, except section j at vj."""
        for i in range(self.n):
            self.v[i] = vj if i == j else x
            x = x + self.r[i] * self.v[i]

    def preload(self, x0: float, y0: float | None = None) -> None:
        """States of a constant input x0 held forever; with an accumulator, one
        that makes the next output y0 (bumpless start)."""
        if self.design.kind == "gl":
            self.hist = [x0] * (len(self.w) - 1)
            self.y = self.dc_gain() * x0
            return
        x = x0
        for i in range(self.n):
            self.v[i] = x
            x = x * (1.0 + self.r[i])
        if self.design.integrator:
            target = (y0 if y0 is not None else 0.0) / self.k
            self.v[self.n + 1] = x
            self.v[self.n] = target - self.design.ts * x  # the next step adds ts/2 (x + x)
            self.y = y0 if y0 is not None else 0.0
        else:
            self.y = self.k * x

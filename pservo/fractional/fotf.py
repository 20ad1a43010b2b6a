"""Fractional-order transfer functions: sums of terms b_k s^beta_k over a_k s^alpha_k.

A :class:`FOTF` is an immutable value: numerator and denominator are each a
tuple of ``(coefficient, exponent)`` pairs, exponents real (negative allowed),
sorted by decreasing exponent, like powers merged and exact zeros dropped.
Coefficients are kept as the floats they were given: nothing is rounded to
fractions and no term is dropped for being small (peers that do lose terms
below 5e-4 or the last exponent).

s^a is evaluated on the principal branch, so for s = jw, w > 0,
(jw)^a = w^a exp(j a pi / 2) exactly: this is the exact frequency response.

Dead time: an FOTF may carry a pure delay ``delay`` = T (s), the factor
exp(-T s) (MATLAB's and FOMCON's ``ioDelay``).  Products add delays, a
reciprocal negates it, and a sum is defined only for terms of the same delay
(a sum of different delays is not of this form).  The frequency response
multiplies by exp(-j w T) exactly (the phase -w T is added as a number, not
through a Pade approximation).  A unity-feedback loop around a delay has a
quasi-polynomial characteristic equation D(s) + N(s) exp(-T s) and is not an
FOTF: :meth:`FOTF.feedback` refuses it (time responses of such loops come from
the solver, their stability from the Nyquist criterion in
:mod:`pservo.fractional.margins`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

from pservo.errors import BadInput

Terms = tuple[tuple[float, float], ...]

#: Exponents closer than this are the same power of s (float noise of sums).
EXPONENT_TOL = 1e-12
#: Highest integer power of a sum of terms (the expansion grows like its square).
MAX_INTEGER_POWER = 100


def _normalise(terms: Iterable[tuple[float, float]]) -> Terms:
    merged: list[list[float]] = []
    for coef, expo in sorted(((float(c), float(e)) for c, e in terms), key=lambda t: -t[1]):
        if not (math.isfinite(coef) and math.isfinite(expo)):
            raise BadInput(f"non-finite term {coef}*s^{expo}")
        if abs(expo - round(expo)) <= EXPONENT_TOL:
            expo = float(round(expo))  # s^1.717 * s^0.283 is s^2, an integer order
        if merged and abs(merged[-1][1] - expo) <= EXPONENT_TOL:
            merged[-1][0] += coef
        else:
            merged.append([coef, expo])
    return tuple((c, e) for c, e in merged if c != 0.0)


def _multiply(a: Terms, b: Terms) -> Terms:
    return _normalise((ca * cb, ea + eb) for ca, ea in a for cb, eb in b)


def _add(a: Terms, b: Terms) -> Terms:
    return _normalise(list(a) + list(b))


def _evaluate(terms: Terms, s: np.ndarray) -> np.ndarray:
    out = np.zeros(np.shape(s), dtype=complex)
    for coef, expo in terms:
        if expo == 0.0:
            out = out + coef
        elif float(expo).is_integer():
            out = out + coef * s ** int(expo)
        else:
            out = out + coef * np.power(s, expo)  # principal branch
    return out


@dataclass(frozen=True)
class FOTF:
    """H(s) = sum_k num[k][0] s^num[k][1] / sum_k den[k][0] s^den[k][1]."""

    num: Terms
    den: Terms
    delay: float = 0.0  #: dead time T (s): the factor exp(-T s)

    def __init__(self, num: Iterable[tuple[float, float]], den: Iterable[tuple[float, float]] = ((1.0, 0.0),),
                 delay: float = 0.0):
        n, d = _normalise(num), _normalise(den)
        if not d:
            raise ZeroDivisionError("transfer function with a zero denominator")
        delay = float(delay)
        if not math.isfinite(delay):
            raise BadInput(f"non-finite dead time {delay}")
        object.__setattr__(self, "num", n)
        object.__setattr__(self, "den", d)
        object.__setattr__(self, "delay", delay if n else 0.0)

    @property
    def has_delay(self) -> bool:
        return self.delay != 0.0

    def without_delay(self) -> "FOTF":
        """The same rational (fractional) part, exp(-T s) dropped."""
        return FOTF(self.num, self.den) if self.delay else self

    def with_delay(self, delay: float) -> "FOTF":
        """The same rational part with dead time ``delay`` (s)."""
        return FOTF(self.num, self.den, delay)

    # construction ---------------------------------------------------------
    @classmethod
    def from_lists(cls, b: Sequence[float], beta: Sequence[float], a: Sequence[float], alpha: Sequence[float]) -> "FOTF":
        """From coefficient and exponent lists, as FOTF toolboxes take them."""
        if len(b) != len(beta) or len(a) != len(alpha):
            raise ValueError("each coefficient list needs an exponent list of the same length")
        return cls(zip(b, beta), zip(a, alpha))

    @classmethod
    def constant(cls, k: float) -> "FOTF":
        return cls(((k, 0.0),))

    @classmethod
    def s_power(cls, a: float, k: float = 1.0) -> "FOTF":
        """k s^a."""
        return cls(((k, a),))

    @classmethod
    def dead_time(cls, delay: float) -> "FOTF":
        """exp(-delay s)."""
        return cls(((1.0, 0.0),), delay=delay)

    @classmethod
    def parse(cls, text: str) -> "FOTF":
        """Parse an expression such as ``"2.317/(s*(0.00208*s^1.717+0.02287*s^0.978+1))"``."""
        from pservo.fractional.expr import parse

        return parse(text)

    @classmethod
    def from_control(cls, tf) -> "FOTF":
        """From a SISO continuous-time ``control.TransferFunction`` (integer orders)."""
        if getattr(tf, "ninputs", 1) != 1 or getattr(tf, "noutputs", 1) != 1:
            raise ValueError("only single-input single-output systems convert to an FOTF")
        if getattr(tf, "dt", 0) not in (0, None):
            raise ValueError(f"a discrete-time system (dt = {tf.dt}) is not a transfer function in s")
        num = np.atleast_1d(np.squeeze(tf.num[0][0])).astype(float)
        den = np.atleast_1d(np.squeeze(tf.den[0][0])).astype(float)
        return cls(
            ((c, len(num) - 1 - i) for i, c in enumerate(num)),
            ((c, len(den) - 1 - i) for i, c in enumerate(den)),
        )

    # properties -----------------------------------------------------------
    @property
    def exponents(self) -> tuple[float, ...]:
        return tuple(e for _, e in self.num) + tuple(e for _, e in self.den)

    @property
    def is_integer_order(self) -> bool:
        return all(float(e).is_integer() for e in self.exponents)

    @property
    def is_monomial(self) -> bool:
        """True for k s^a (one term over one term)."""
        return len(self.num) <= 1 and len(self.den) == 1

    def monomial(self) -> tuple[float, float]:
        """(k, a) with self = k s^a; raises if not a monomial."""
        if not self.is_monomial:
            raise ValueError(f"{self} is not a single term k*s^a")
        if not self.num:
            return 0.0, 0.0
        (cn, en), (cd, ed) = self.num[0], self.den[0]
        return cn / cd, en - ed

    @property
    def relative_degree(self) -> float:
        """Highest denominator exponent minus highest numerator exponent."""
        if not self.num:
            return math.inf
        return self.den[0][1] - self.num[0][1]

    @property
    def is_proper(self) -> bool:
        return self.relative_degree >= 0

    @property
    def is_strictly_proper(self) -> bool:
        return self.relative_degree > 0

    def without_negative_powers(self) -> "FOTF":
        """The same function with numerator and denominator multiplied by s^-m,
        m the lowest exponent, so that every exponent is >= 0."""
        lowest = min(self.exponents, default=0.0)
        if lowest >= 0:
            return self
        shift = -lowest
        return FOTF(((c, e + shift) for c, e in self.num), ((c, e + shift) for c, e in self.den), self.delay)

    # evaluation -----------------------------------------------------------
    def __call__(self, s):
        """H(s) at complex s (array or scalar), principal branch of s^a."""
        s_arr = np.asarray(s, dtype=complex)
        with np.errstate(divide="ignore", invalid="ignore"):  # at a pole: inf (or nan for 0/0)
            value = _evaluate(self.num, s_arr) / _evaluate(self.den, s_arr)
            if self.delay:
                value = value * np.exp(-self.delay * s_arr)
        return value if s_arr.ndim else complex(value)

    def freqresp(self, w) -> np.ndarray:
        """Exact H(jw) for angular frequencies w (rad/s, > 0); a dead time T
        multiplies by exp(-j w T) = cos(w T) - j sin(w T)."""
        w = np.asarray(w, dtype=float)
        return np.asarray(self(1j * w))

    def bode(self, w) -> tuple[np.ndarray, np.ndarray]:
        """Magnitude (dB) and unwrapped phase (deg) at w (rad/s, increasing).

        The phase is unwrapped along w and shifted by a multiple of 360 deg to
        lie within 180 deg of the low-frequency asymptote
        (beta_low - alpha_low) * 90 deg (+180 for a negative gain), so that
        1/s^3 reads -270 deg, not +90.

        A dead time adds -w T (rad) to the phase exactly, after the unwrapping of
        the delay-free part (so that no sampling of w can alias it).
        """
        w = np.asarray(w, dtype=float)
        h = self.without_delay().freqresp(w)
        mag = 20 * np.log10(np.abs(h))
        phase = np.degrees(np.unwrap(np.angle(h)))
        if self.num and phase.size:
            (cn, en), (cd, ed) = self.num[-1], self.den[-1]
            asymptote = (en - ed) * 90.0 + (180.0 if cn / cd < 0 else 0.0)
            first = phase.flat[0]
            phase = phase + 360.0 * np.round((asymptote - first) / 360.0)
        if self.delay:
            phase = phase - np.degrees(w * self.delay)
        return mag, phase

    # algebra --------------------------------------------------------------
    @staticmethod
    def _lift(other) -> "FOTF":
        if isinstance(other, FOTF):
            return other
        if isinstance(other, (int, float, np.floating, np.integer)):
            return FOTF.constant(float(other))
        return NotImplemented

    def __add__(self, other):
        o = self._lift(other)
        if o is NotImplemented:
            return o
        if not self.num:
            return o
        if not o.num:
            return self
        if self.delay != o.delay:
            raise BadInput(f"a sum of terms with different dead times ({self.delay:g} s and {o.delay:g} s) "
                             "is not a transfer function with one delay")
        if self.den == o.den:
            return FOTF(_add(self.num, o.num), self.den, self.delay)
        return FOTF(_add(_multiply(self.num, o.den), _multiply(o.num, self.den)), _multiply(self.den, o.den), self.delay)

    __radd__ = __add__

    def __neg__(self):
        return FOTF(((-c, e) for c, e in self.num), self.den, self.delay)

    def __sub__(self, other):
        o = self._lift(other)
        if o is NotImplemented:
            return o
        return self + (-o)

    def __rsub__(self, other):
        return (-self) + other

    def __mul__(self, other):
        o = self._lift(other)
        if o is NotImplemented:
            return o
        return FOTF(_multiply(self.num, o.num), _multiply(self.den, o.den), self.delay + o.delay)

    __rmul__ = __mul__

    def reciprocal(self) -> "FOTF":
        if not self.num:
            raise ZeroDivisionError("reciprocal of a zero transfer function")
        return FOTF(self.den, self.num, -self.delay)

    def __truediv__(self, other):
        o = self._lift(other)
        if o is NotImplemented:
            return o
        return self * o.reciprocal()

    def __rtruediv__(self, other):
        return self.reciprocal() * other

    def __pow__(self, n):
        if self.delay:
            if not float(n).is_integer():
                raise ValueError("a dead time may be raised to an integer power only")
            return self.without_delay() ** n * FOTF.dead_time(self.delay * n)
        if self.is_monomial and isinstance(n, (int, float)):
            k, a = self.monomial()
            if k < 0 and not float(n).is_integer():
                raise ValueError("a real power of a negative gain is not real")
            try:
                kn = (k**n) if k else 0.0
            except OverflowError:
                raise ValueError(f"({k:g}*s^{a:g})^{n:g} overflows the floating-point range") from None
            return FOTF(((kn, a * n),))
        if not float(n).is_integer():
            raise ValueError("only a single term k*s^a may be raised to a non-integer power")
        n = int(n)
        if abs(n) > MAX_INTEGER_POWER:
            raise ValueError(f"a sum of terms raised to the power {n}: at most {MAX_INTEGER_POWER}")
        result = FOTF.constant(1.0)
        for _ in range(abs(n)):
            result = result * self
        return result if n >= 0 else result.reciprocal()

    def feedback(self, other=1.0, sign: int = -1) -> "FOTF":
        """Closed loop self / (1 - sign * self * other); unity negative feedback by default."""
        h = self._lift(other)
        if h is NotImplemented:
            raise TypeError(f"feedback needs an FOTF or a number, not {type(other).__name__}")
        if sign not in (-1, 1):
            raise ValueError(f"feedback sign must be -1 or +1, not {sign!r}")
        if self.delay or h.delay:
            raise BadInput(
                "a feedback loop around a dead time has the characteristic equation D(s) + N(s) exp(-T s), "
                "not a transfer function of this form"
            )
        num = _multiply(self.num, h.den)
        loop = _multiply(self.num, h.num)
        den = _add(_multiply(self.den, h.den), tuple((-sign * c, e) for c, e in loop))
        return FOTF(num, den)

    # conversion -----------------------------------------------------------
    def _poly(self, terms: Terms) -> np.ndarray:
        if not terms:
            return np.zeros(1)
        order = int(round(terms[0][1]))
        coeffs = np.zeros(order + 1)
        for c, e in terms:
            coeffs[order - int(round(e))] += c
        return coeffs

    def to_control(self):
        """A ``control.TransferFunction`` (integer orders only)."""
        import control

        if not self.is_integer_order:
            raise ValueError(f"{self} has non-integer orders; approximate it first (pservo.fractional.approx)")
        if self.delay:
            raise ValueError(f"{self} has a dead time; python-control has no exact delay (use without_delay())")
        h = self.without_negative_powers()
        return control.tf(h._poly(h.num), h._poly(h.den))

    def num_den_polys(self) -> tuple[np.ndarray, np.ndarray]:
        """Numerator and denominator polynomial coefficients, highest power first (integer orders)."""
        if not self.is_integer_order:
            raise ValueError(f"{self} has non-integer orders")
        if self.delay:
            raise ValueError(f"{self} has a dead time: it is not a ratio of polynomials (use without_delay())")
        h = self.without_negative_powers()
        return h._poly(h.num), h._poly(h.den)

    # text -----------------------------------------------------------------
    @staticmethod
    def _terms_text(terms: Terms) -> str:
        if not terms:
            return "0"
        parts = []
        for c, e in terms:
            if e == 0:
                body = repr(abs(c))
            else:
                power = "s" if e == 1 else f"s^{_num_text(e)}"
                body = power if abs(c) == 1 else f"{repr(abs(c))}*{power}"
            parts.append(("-" if c < 0 else "+") + body)
        text = "".join(parts)
        return text[1:] if text.startswith("+") else text

    def __str__(self) -> str:
        text = self._rational_text()
        if not self.delay:
            return text
        factor = f"exp(-{repr(self.delay)}*s)" if self.delay > 0 else f"exp({repr(-self.delay)}*s)"
        if self.num == ((1.0, 0.0),) and self.den == ((1.0, 0.0),):
            return factor
        if self.den == ((1.0, 0.0),) and len(self.num) > 1:
            text = f"({text})"
        return f"{text}*{factor}"

    def _rational_text(self) -> str:
        num = self._terms_text(self.num)
        if self.den == ((1.0, 0.0),):
            return num
        if len(self.num) > 1:  # a single term k*s^a needs no parentheses: * and / associate left
            num = f"({num})"
        return f"{num}/({self._terms_text(self.den)})"

    def __repr__(self) -> str:
        return f"FOTF({str(self)!r})"


def _num_text(x: float) -> str:
    if float(x).is_integer():
        return str(int(x))
    text = repr(float(x))
    return f"({text})" if x < 0 else text

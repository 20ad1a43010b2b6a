"""Parser for transfer-function expressions in s (docs/CONTRACTS.md), never ``eval``.

Grammar (recursive descent; ``^`` binds tighter than unary minus, as in MATLAB)::

    expr     := term (("+" | "-") term)*
    term     := unary (("*" | "/") unary)*
    unary    := ("+" | "-") unary | power
    power    := atom ("^" exponent)?
    exponent := ["+" | "-"] number | "(" ["+" | "-"] number ")"
    atom     := number | "s" | "(" expr ")" | "exp" "(" expr ")"
    number   := digits ["." digits] [("e" | "E") ["+" | "-"] digits]  (or ".5")

``exp(-T*s)`` is a dead time of T seconds (its argument must be k*s, a real
multiple of s: ``exp(-0.05*s)``, ``exp(-s/20)``); it is the only function.

A real exponent is allowed on a single term (``s^1.717``, ``(2*s)^0.5``); any
other sub-expression takes integer exponents only. Errors are
:class:`~pservo.errors.BadInput` naming the position (1-based column).
"""

from __future__ import annotations

import math
import re

from pservo.errors import BadInput
from pservo.fractional.fotf import FOTF

_NUMBER = re.compile(r"(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?")
#: Deepest nesting of parentheses (the parser recurses once per level).
MAX_DEPTH = 100
#: Longest expression (characters): far beyond any transfer function, short of a file's worth.
MAX_EXPRESSION_LENGTH = 10_000
#: Largest |order| of a term (an exponent of s, as written or after expanding): beyond it
#: (jw)^a overflows float64 across the frequency range pservo evaluates; no rig has such orders.
MAX_ORDER = 100
_NAME = re.compile(r"[^\W\d]\w*")


class ExpressionError(BadInput):
    """A malformed expression; the message names the position."""


class _Parser:
    def __init__(self, text: str):
        self.text = text
        self.pos = 0
        self.depth = 0

    # lexing helpers -------------------------------------------------------
    def _skip(self) -> None:
        while self.pos < len(self.text) and self.text[self.pos].isspace():
            self.pos += 1

    def _peek(self) -> str:
        self._skip()
        return self.text[self.pos] if self.pos < len(self.text) else ""

    def _error(self, what: str) -> ExpressionError:
        found = self.text[self.pos] if self.pos < len(self.text) else "end of text"
        found = found if found == "end of text" else repr(found)
        return ExpressionError(f"bad expression {_short(self.text)}: {what} at column {self.pos + 1} (found {found})")

    def _expect(self, char: str) -> None:
        if self._peek() != char:
            raise self._error(f"expected {char!r}")
        self.pos += 1

    def _number(self) -> float:
        self._skip()
        match = _NUMBER.match(self.text, self.pos)
        if not match:
            raise self._error("expected a number")
        value = float(match.group(0))
        if not math.isfinite(value):
            raise self._error("number too large")
        self.pos = match.end()
        return value

    # grammar --------------------------------------------------------------
    def parse(self) -> FOTF:
        if not self.text.strip():
            raise ExpressionError("empty expression")
        result = self._expr()
        if self._peek():
            raise self._error("unexpected character")
        return result

    def _expr(self) -> FOTF:
        value = self._term()
        while self._peek() in ("+", "-"):
            op = self.text[self.pos]
            self.pos += 1
            at = self.pos
            rhs = self._term()
            try:
                value = value + rhs if op == "+" else value - rhs
            except ValueError as exc:  # terms with different dead times
                self.pos = at
                raise self._error(str(exc)) from None
        return value

    def _term(self) -> FOTF:
        value = self._unary()
        while self._peek() in ("*", "/"):
            op = self.text[self.pos]
            self.pos += 1
            at = self.pos
            rhs = self._unary()
            if op == "*":
                value = value * rhs
            else:
                if not rhs.num:
                    self.pos = at
                    raise self._error("division by zero")
                value = value / rhs
        return value

    def _unary(self) -> FOTF:
        char = self._peek()
        negative = False
        while char in ("+", "-"):  # a run of signs, without recursion
            negative ^= char == "-"
            self.pos += 1
            char = self._peek()
        operand = self._power()
        return -operand if negative else operand

    def _power(self) -> FOTF:
        base = self._atom()
        if self._peek() != "^":
            return base
        self.pos += 1
        at = self.pos
        exponent = self._exponent()
        if not float(exponent).is_integer() and not base.is_monomial:
            self.pos = at
            raise self._error("a real exponent needs a single term such as s or (2*s) as its base")
        if abs(exponent) > MAX_ORDER:
            self.pos = at
            raise self._error(f"exponent {exponent:g} is beyond +-{MAX_ORDER}")
        try:
            return base**exponent
        except OverflowError:
            self.pos = at
            raise self._error("number too large (the power overflows)") from None
        except (ValueError, ZeroDivisionError) as exc:
            self.pos = at
            raise self._error(str(exc)) from None

    def _exponent(self) -> float:
        if self._peek() == "(":
            self.pos += 1
            value = self._signed_number()
            self._expect(")")
            return value
        return self._signed_number()

    def _signed_number(self) -> float:
        sign = 1.0
        while self._peek() in ("+", "-"):
            if self.text[self.pos] == "-":
                sign = -sign
            self.pos += 1
        return sign * self._number()

    def _atom(self) -> FOTF:
        char = self._peek()
        name = _NAME.match(self.text, self.pos)
        if name and name.group(0) == "exp":
            return self._exp()
        if name and name.group(0) != "s":
            raise self._error(f"unknown name {name.group(0)!r} (the only variable is s)")
        if char == "s":
            self.pos += 1
            return FOTF.s_power(1.0)
        if char == "(":
            if self.depth >= MAX_DEPTH:
                raise self._error(f"parentheses nested deeper than {MAX_DEPTH}")
            self.pos += 1
            self.depth += 1
            value = self._expr()
            self._expect(")")
            self.depth -= 1
            return value
        if char and (char.isdigit() or char == "."):
            return FOTF.constant(self._number())
        raise self._error("expected a number, s or '('")


    def _dead_time_arg(self, at: int, value: FOTF) -> float:
        if not value.num:
            return 0.0
        if value.has_delay or not value.is_monomial or value.monomial()[1] != 1.0:
            self.pos = at
            raise self._error(f"exp() takes -T*s, a dead time of T seconds, not {value}")
        return -value.monomial()[0]

    def _exp(self) -> FOTF:
        self.pos += 3
        if self._peek() != "(":
            raise self._error("expected '(' after exp")
        if self.depth >= MAX_DEPTH:
            raise self._error(f"parentheses nested deeper than {MAX_DEPTH}")
        self.pos += 1
        self.depth += 1
        at = self.pos
        value = self._expr()
        self._expect(")")
        self.depth -= 1
        return FOTF.dead_time(self._dead_time_arg(at, value))


def parse(text: str) -> FOTF:
    """Parse ``text`` into an :class:`FOTF`; raises :class:`ExpressionError`.

    Also refused: text over :data:`MAX_EXPRESSION_LENGTH` characters, a result with
    a term of order beyond +-:data:`MAX_ORDER`, and numbers that overflow."""
    if not isinstance(text, str):
        raise ExpressionError(f"expression must be text, not {type(text).__name__}")
    if len(text) > MAX_EXPRESSION_LENGTH:
        raise ExpressionError(f"expression of {len(text)} characters, more than {MAX_EXPRESSION_LENGTH}")
    try:
        tf = _Parser(text).parse()
    except OverflowError:
        raise ExpressionError(f"bad expression {_short(text)}: a number too large (overflow)") from None
    except ExpressionError:
        raise
    except BadInput as exc:  # a non-finite term from the algebra: 1e200*1e200
        raise ExpressionError(f"bad expression {_short(text)}: {exc} (overflow)") from None
    orders = [abs(e) for _, e in (*tf.num, *tf.den)]
    if orders and max(orders) > MAX_ORDER:
        raise ExpressionError(f"bad expression {_short(text)}: a term of order {max(orders):g}, beyond +-{MAX_ORDER}")
    return tf


def _short(text: str, limit: int = 80) -> str:
    return repr(text) if len(text) <= limit else repr(text[: limit - 3] + "...")

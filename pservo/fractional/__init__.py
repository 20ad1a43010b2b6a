"""Fractional-order mathematics: pure functions and small value types, no I/O."""

from pservo.fractional.expr import ExpressionError, parse
from pservo.fractional.fotf import FOTF

__all__ = ["FOTF", "parse", "ExpressionError"]

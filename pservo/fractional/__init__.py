"""Fractional-order mathematics: pure functions and small value types, no I/O.

- :mod:`~pservo.fractional.fotf`, :mod:`~pservo.fractional.expr`: the FOTF value
  type (algebra, exact frequency response) and the expression parser;
- :mod:`~pservo.fractional.timeresp`: exact-grade time responses (Laplace
  inversion on a Talbot contour; step, impulse, ramp, ZOH);
- :mod:`~pservo.fractional.solver`: time stepping for loops with
  nonlinearities (convolution quadrature, exact ZOH stepper);
- :mod:`~pservo.fractional.stability`: poles on the principal sheet, BIBO
  stability, Matignon's test;
- :mod:`~pservo.fractional.approx`: rational approximations.
"""

from pservo.fractional.expr import ExpressionError, parse
from pservo.fractional.fotf import FOTF

__all__ = ["FOTF", "parse", "ExpressionError"]

"""The expression parser (pservo.fractional.expr) against hand-written terms."""

import math

import numpy as np
import pytest

from pservo.errors import BadInput
from pservo.fractional import FOTF, ExpressionError, parse

PAPER = {
    "G": "1.0034/((1+2*0.6082*0.045*s+(0.045*s)^2)*(1+0.0542*s))",
    "H": "2.325/(s*(0.000725*s^2+0.02704*s+1))",
    "H_fo": "2.317/(s*(0.00208*s^1.717+0.02287*s^0.978+1))",
    "C_fo": "7.609+29.365*s^-0.011+0.799*s^1.134",
    "C_pid": "6.786 + 0.07022/s + 0.0216*s",
}


def test_paper_fractional_model_terms():
    h = parse(PAPER["H_fo"])
    assert h.num == ((2.317, 0.0),)
    (c1, e1), (c2, e2), (c3, e3) = h.den
    assert (c1, c2, c3) == (0.00208, 0.02287, 1.0)
    assert e1 == pytest.approx(2.717, abs=1e-15)
    assert e2 == pytest.approx(1.978, abs=1e-15)
    assert e3 == 1.0


def test_paper_fopid_keeps_negative_and_last_exponent():
    c = parse(PAPER["C_fo"])
    assert c.den == ((1.0, 0.0),)
    assert c.num == ((0.799, 1.134), (7.609, 0.0), (29.365, -0.011))


def test_paper_third_order_model_matches_polynomial_product():
    g = parse(PAPER["G"])
    den = np.polymul([0.045**2, 2 * 0.6082 * 0.045, 1.0], [0.0542, 1.0])
    assert g.num == ((1.0034, 0.0),)
    assert [e for _, e in g.den] == [3.0, 2.0, 1.0, 0.0]
    np.testing.assert_allclose([c for c, _ in g.den], den, rtol=1e-15)


def test_pid_expression():
    c = parse(PAPER["C_pid"])
    # 6.786 + 0.07022/s + 0.0216 s = (0.0216 s^2 + 6.786 s + 0.07022) / s
    w = np.array([0.1, 1.0, 30.0])
    np.testing.assert_allclose(c.freqresp(w), 6.786 + 0.07022 / (1j * w) + 0.0216j * w, rtol=1e-15)


def test_small_coefficients_are_kept_exactly():
    # a peer rounds coefficients to fractions and loses terms below 5e-4
    h = parse("1/(s^2.5+0.0001*s^1.3+0.0003)")
    assert h.den == ((1.0, 2.5), (0.0001, 1.3), (0.0003, 0.0))
    n = parse("1e-4*s^0.3 + 1")
    assert n.num == ((0.0001, 0.3), (1.0, 0.0))
    assert parse("0.123456789012345*s^0.5").num == ((0.123456789012345, 0.5),)


def test_last_exponent_survives():
    # another peer drops the last exponent of a sum
    h = parse("0.5*s^0.7 + 2*s^0.2")
    assert h.num == ((0.5, 0.7), (2.0, 0.2))
    h = parse("1/(3*s^1.9 + 2*s^0.4)")
    assert h.den == ((3.0, 1.9), (2.0, 0.4))


@pytest.mark.parametrize("text", list(PAPER.values()) + ["1e-4*s^0.3+1", "-s^2", "(2*s)^0.5", "s^-0.5", "1/(s^1.8+1)"])
def test_round_trip_text(text):
    h = parse(text)
    again = parse(str(h))
    assert again == h  # exact: repr(float) round-trips every coefficient


@pytest.mark.parametrize(
    "text,expected",
    [
        ("-s^2", ((-1.0, 2.0),)),  # ^ binds tighter than unary minus
        ("2^2", ((4.0, 0.0),)),
        ("(2*s)^0.5", ((math.sqrt(2.0), 0.5),)),
        ("s^(-0.011)", ((1.0, -0.011),)),
        (".5*s^.25", ((0.5, 0.25),)),
        ("1.5E-3*s", ((0.0015, 1.0),)),
        ("s^0.5+2*s^0.5", ((3.0, 0.5),)),  # like powers merged
        ("s*s^0.5", ((1.0, 1.5),)),
    ],
)
def test_numerator_terms(text, expected):
    h = parse(text)
    assert h.den == ((1.0, 0.0),)
    assert h.num == expected


@pytest.mark.parametrize(
    "text,column",
    [
        ("1/(s^0.5+", 10),
        ("2*x", 3),
        ("s^", 3),
        ("(s+1", 5),
        ("1//s", 3),
        ("s^s", 3),
        ("(s+1)^0.5", 7),
        ("1/0", 3),
        ("3 s", 3),
        ("s^1.5^2", 6),
        ("__import__('os')", 1),
        ("sin(s)", 1),
    ],
)
def test_errors_name_the_column(text, column):
    with pytest.raises(ExpressionError) as info:
        parse(text)
    message = str(info.value)
    assert f"at column {column} " in message
    assert "\n" not in message
    assert isinstance(info.value, BadInput) and info.value.exit_code == 2


@pytest.mark.parametrize("bad", ["", "   ", None, 3.0])
def test_empty_or_not_text(bad):
    with pytest.raises(BadInput):
        parse(bad)


def test_fotf_parse_classmethod_is_the_parser():
    assert FOTF.parse(PAPER["H_fo"]) == parse(PAPER["H_fo"])


def test_nesting_and_sign_runs_do_not_exhaust_the_stack():
    assert parse("(" * 100 + "s" + ")" * 100) == parse("s")
    with pytest.raises(ExpressionError, match="nested deeper than 100"):
        parse("(" * 101 + "s" + ")" * 101)
    assert parse("-" * 5001 + "s") == parse("-s")
    assert parse("-+-s^2") == parse("s^2")
    assert parse("2*-s") == parse("-2*s")

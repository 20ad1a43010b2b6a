"""FOTF values: algebra, exact frequency response, python-control conversion.

References are independent: complex arithmetic written out with cmath in the
test, hand-computed values of (jw)^a = w^a exp(j a pi/2), and python-control's
own frequency response for integer-order systems."""

import cmath
import math

import control
import numpy as np
import pytest

from pservo.errors import BadInput
from pservo.fractional import FOTF, parse

H_FO = "2.317/(s*(0.00208*s^1.717+0.02287*s^0.978+1))"
C_FO = "7.609+29.365*s^-0.011+0.799*s^1.134"
POINTS = [0.3 + 0.2j, 2.0 - 1.5j, -1.0 + 0.5j, 10.0j, 0.01 + 0.0j]


def h_fo_direct(s: complex) -> complex:
    return 2.317 / (s * (0.00208 * s**1.717 + 0.02287 * s**0.978 + 1))


def c_fo_direct(s: complex) -> complex:
    return 7.609 + 29.365 * s**-0.011 + 0.799 * s**1.134


def test_exact_frequency_response_by_hand():
    # (jw)^a = w^a (cos(a pi/2) + j sin(a pi/2)), computed without complex powers
    h = parse(H_FO)
    for w in (0.1, 1.0, 7.0, 50.0, 1000.0):
        p = lambda a: w**a * complex(math.cos(a * math.pi / 2), math.sin(a * math.pi / 2))  # noqa: E731
        expected = 2.317 / (p(1.0) * (0.00208 * p(1.717) + 0.02287 * p(0.978) + 1))
        assert h.freqresp([w])[0] == pytest.approx(expected, rel=1e-14)


def test_half_order_value_at_w4():
    # (4j)^0.5 = sqrt(2) (1 + j), so H(4j) = 1 / (1 + sqrt2 + j sqrt2)
    h = parse("1/(s^0.5+1)")
    r2 = math.sqrt(2.0)
    assert h.freqresp(4.0) == pytest.approx(1 / complex(1 + r2, r2), rel=1e-15)


def test_bode_of_half_order_integrator():
    mag, phase = parse("s^-0.5").bode(np.logspace(-2, 2, 5))
    np.testing.assert_allclose(mag, [20.0, 10.0, 0.0, -10.0, -20.0], atol=1e-12)  # -10 dB per decade
    np.testing.assert_allclose(phase, -45.0, atol=1e-12)


@pytest.mark.parametrize("op", ["+", "-", "*", "/"])
def test_algebra_against_direct_evaluation(op):
    h, c = parse(H_FO), parse(C_FO)
    combined = {"+": h + c, "-": h - c, "*": h * c, "/": h / c}[op]
    for s in POINTS:
        a, b = h_fo_direct(s), c_fo_direct(s)
        expected = {"+": a + b, "-": a - b, "*": a * b, "/": a / b}[op]
        assert combined(s) == pytest.approx(expected, rel=1e-12)


def test_scalars_and_powers():
    h = parse("1/(s^0.5+1)")
    for s in POINTS:
        base = 1 / (s**0.5 + 1)
        assert (2 * h)(s) == pytest.approx(2 * base, rel=1e-14)
        assert (h - 1)(s) == pytest.approx(base - 1, rel=1e-14)
        assert (1 - h)(s) == pytest.approx(1 - base, rel=1e-14)
        assert (3 / h)(s) == pytest.approx(3 / base, rel=1e-14)
        assert (h**2)(s) == pytest.approx(base**2, rel=1e-14)
        assert (h**-1)(s) == pytest.approx(1 / base, rel=1e-14)


def test_feedback_unity_and_general():
    h, c = parse(H_FO), parse(C_FO)
    loop = (h * c).feedback()
    general = h.feedback(c)
    positive = h.feedback(c, sign=+1)
    for s in POINTS:
        ls = h_fo_direct(s) * c_fo_direct(s)
        assert loop(s) == pytest.approx(ls / (1 + ls), rel=1e-12)
        assert general(s) == pytest.approx(h_fo_direct(s) / (1 + ls), rel=1e-12)
        assert positive(s) == pytest.approx(h_fo_direct(s) / (1 - ls), rel=1e-12)


def test_like_powers_merge_and_cancel():
    h = parse("s^0.5") + parse("2*s^0.5")
    assert h.num == ((3.0, 0.5),)
    assert (parse("s^0.3") - parse("s^0.3")).num == ()
    # exponents from different sums that are equal up to float noise merge
    a = FOTF([(1.0, 0.1 + 0.2)]) + FOTF([(1.0, 0.3)])
    assert len(a.num) == 1 and a.num[0][0] == 2.0


def test_principal_branch():
    # on the negative real axis from above, (-1)^0.5 = j (principal branch)
    assert parse("s^0.5")(-1.0 + 0j) == pytest.approx(1j, abs=1e-15)
    assert parse("s^0.5")(cmath.rect(1.0, 3.0)) == pytest.approx(cmath.rect(1.0, 1.5), abs=1e-15)


def test_properties():
    h = parse(H_FO)
    assert h.relative_degree == pytest.approx(2.717)
    assert h.is_strictly_proper and not h.is_integer_order
    c = parse(C_FO)
    assert c.relative_degree == pytest.approx(-1.134) and not c.is_proper
    assert parse("3*s^0.5").monomial() == (3.0, 0.5)
    shifted = c.without_negative_powers()
    assert min(shifted.exponents) == 0.0
    for s in POINTS:
        assert shifted(s) == pytest.approx(c_fo_direct(s), rel=1e-13)


def test_bad_values():
    with pytest.raises(ZeroDivisionError):
        FOTF([(1.0, 0.0)], [])
    with pytest.raises(BadInput):
        FOTF([(math.inf, 1.0)])
    with pytest.raises(ValueError):
        parse("-2*s") ** 0.5
    with pytest.raises(ValueError):
        parse("s+1") ** 0.5
    with pytest.raises(ValueError):
        FOTF.from_lists([1, 2], [0.5], [1], [0])


def test_from_lists():
    h = FOTF.from_lists([2.317], [0.0], [0.00208, 0.02287, 1.0], [2.717, 1.978, 1.0])
    for s in POINTS:
        assert h(s) == pytest.approx(h_fo_direct(s), rel=1e-13)


def test_to_control_matches_control_freqresp():
    w = np.logspace(-2, 3, 41)
    for text in ("2.325/(s*(0.000725*s^2+0.02704*s+1))", "1.0034/((1+2*0.6082*0.045*s+(0.045*s)^2)*(1+0.0542*s))",
                 "6.786 + 0.07022/s + 0.0216*s"):
        h = parse(text)
        sys = h.to_control()
        mag, phase, _ = control.frequency_response(sys, w)
        ours = h.freqresp(w)
        np.testing.assert_allclose(np.abs(ours), mag, rtol=1e-12)
        np.testing.assert_allclose(np.angle(ours), np.angle(np.exp(1j * phase)), atol=1e-12)


def test_from_control_round_trip():
    sys = control.tf([2.0, 1.0], [1.0, 3.0, 2.0, 0.0])
    h = FOTF.from_control(sys)
    assert h.num == ((2.0, 1.0), (1.0, 0.0))
    assert h.den == ((1.0, 3.0), (3.0, 2.0), (2.0, 1.0))
    w = np.array([0.1, 1.0, 10.0])
    np.testing.assert_allclose(h.freqresp(w), sys(1j * w), rtol=1e-13)
    back = h.to_control()
    np.testing.assert_allclose(back(1j * w), sys(1j * w), rtol=1e-13)


def test_to_control_rejects_fractional_orders():
    with pytest.raises(ValueError, match="non-integer"):
        parse(H_FO).to_control()


def test_guards():
    with pytest.raises(TypeError):
        parse("s").feedback("1")
    with pytest.raises(ValueError):
        parse("s").feedback(1.0, sign=2)
    with pytest.raises(ValueError, match="at most 100"):
        parse("s+1") ** 101
    assert (parse("s+1") ** 3).num == ((1.0, 3.0), (3.0, 2.0), (3.0, 1.0), (1.0, 0.0))


def test_from_control_rejects_discrete_and_mimo():
    with pytest.raises(ValueError, match="discrete"):
        FOTF.from_control(control.tf([1.0], [1.0, -0.5], 0.01))
    with pytest.raises(ValueError, match="single-input"):
        FOTF.from_control(control.tf([[[1.0], [2.0]]], [[[1.0, 1.0], [1.0, 2.0]]]))


def test_exponents_that_sum_to_an_integer_are_integers():
    h = parse("s^1.717*s^0.283")
    assert h.num == ((1.0, 2.0),) and h.is_integer_order
    assert parse("1/(s^0.5*s^0.5+1)").to_control().den[0][0].tolist() == [1.0, 1.0]

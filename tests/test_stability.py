"""Poles and stability of FO systems against python-control, closed forms and Matignon."""

import cmath
import math

import control
import numpy as np
import pytest

from pservo.errors import BadInput
from pservo.fractional import parse
from pservo.fractional.stability import (
    count_zeros,
    is_stable,
    matignon,
    poles,
    unstable_pole_count,
    zero_bounds,
)

G = "1.0034/((1+2*0.6082*0.045*s+(0.045*s)^2)*(1+0.0542*s))"
H = "2.325/(s*(0.000725*s^2+0.02704*s+1))"
H_FO = "2.317/(s*(0.00208*s^1.717+0.02287*s^0.978+1))"
PID = "6.786 + 0.07022/s + 0.0216*s"
FOPID = "7.609+29.365*s^-0.011+0.799*s^1.134"


def closed(plant, controller):
    return (parse(plant) * parse(controller)).feedback()


def test_paper_g_under_pid_is_unstable_like_python_control():
    loop = closed(G, PID)
    ref = control.poles(control.feedback(parse(G).to_control() * parse(PID).to_control()))
    ours = poles(loop)
    np.testing.assert_allclose(np.sort_complex(ours), np.sort_complex(ref), rtol=1e-9)
    assert np.sum(ref.real > 0) == 2
    assert unstable_pole_count(loop) == 2
    assert not is_stable(loop)


def test_paper_h_under_pid_is_stable():
    loop = closed(H, PID)
    ref = control.poles(control.feedback(parse(H).to_control() * parse(PID).to_control()))
    assert np.all(ref.real < 0)
    assert is_stable(loop) and unstable_pole_count(loop) == 0


def test_paper_fo_loops_are_stable():
    for controller in (FOPID, PID):
        assert is_stable(closed(H_FO, controller))
        assert unstable_pole_count(closed(H_FO, controller)) == 0
    assert is_stable(closed(H, FOPID))


def test_paper_fo_loop_poles_solve_the_characteristic_equation():
    # 1 + H_FO(p) C_FO(p) = 0, written out with cmath (principal branch)
    def char(s):
        h = 2.317 / (s * (0.00208 * s**1.717 + 0.02287 * s**0.978 + 1))
        return 1 + h * (7.609 + 29.365 * s**-0.011 + 0.799 * s**1.134)

    p = poles(closed(H_FO, FOPID))
    assert len(p) == 4 == count_zeros(closed(H_FO, FOPID).without_negative_powers().den)
    for z in p:
        assert abs(char(complex(z))) < 1e-10
        assert abs(cmath.phase(z)) > math.pi / 2


@pytest.mark.parametrize("a", [0.3, 0.5, 0.8, 1.0, 1.2, 1.5, 1.8, 1.95])
def test_one_over_sa_plus_1_is_stable_below_2(a):
    tf = parse(f"1/(s^{a}+1)")
    assert is_stable(tf)
    assert matignon(tf)
    p = poles(tf)
    if a > 1:  # s^a = -1 on the principal sheet: s = exp(+-j pi / a)
        np.testing.assert_allclose(np.sort_complex(p), np.sort_complex([cmath.exp(1j * math.pi / a), cmath.exp(-1j * math.pi / a)]), atol=1e-12)
    else:
        assert len(p) == (1 if a == 1.0 else 0)


@pytest.mark.parametrize("text,n_unstable", [("1/(s^2.4+1)", 2), ("1/(s^0.5-2)", 1), ("1/(s^3.5+1)", 2), ("1/(s^1.5-1.5*s^0.5+1)", 2)])
def test_unstable_fractional_examples(text, n_unstable):
    tf = parse(text)
    assert not is_stable(tf)
    assert not matignon(tf)
    assert unstable_pole_count(tf) == n_unstable
    assert np.sum(np.abs(np.angle(poles(tf))) < math.pi / 2) == n_unstable


def test_closed_form_poles_of_unstable_examples():
    np.testing.assert_allclose(poles(parse("1/(s^0.5-2)")), [4.0], rtol=1e-12)
    # 1/(s^1.5 - 1.5 s^0.5 + 1): lambda = s^0.5 solves lambda^3 - 1.5 lambda + 1 = 0
    lam = np.roots([1.0, 0.0, -1.5, 1.0])
    expected = [x**2 for x in lam if abs(cmath.phase(x)) < math.pi / 2]  # principal sheet: |arg lambda| < pi/2
    assert len(expected) == 2
    by_imag = lambda z: sorted(z, key=lambda x: x.imag)  # noqa: E731
    np.testing.assert_allclose(by_imag(poles(parse("1/(s^1.5-1.5*s^0.5+1)"))), by_imag(expected), rtol=1e-10)
    # and a stable one: lambda^3 - 0.5 lambda + 1 has its pair at |arg| = 51 deg > 45 deg
    assert is_stable(parse("1/(s^1.5-0.5*s^0.5+1)")) and matignon(parse("1/(s^1.5-0.5*s^0.5+1)"))


def test_marginal_and_origin_cases():
    assert not is_stable(parse("1/(s^2+1)"))  # poles on the imaginary axis
    assert not matignon(parse("1/(s^2+1)"))
    assert not is_stable(parse("1/s"))
    assert not is_stable(parse("1/s^0.5"))
    assert not is_stable(parse(H))  # the open-loop integrator
    assert is_stable(parse("(s+3)/((s+1)*(s+2))"))


def test_argument_principle_counts_match_polynomial_roots():
    den = np.polymul(np.polymul([1, 1], [1, -2]), [1, 2, 5])  # roots -1, 2, -1 +- 2j
    tf = parse("1/(" + "+".join(f"{c}*s^{len(den) - 1 - i}" for i, c in enumerate(den)) + ")")
    assert count_zeros(tf.den, 3.0) == 3  # the real root -1 is outside |arg s| < 3
    assert count_zeros(tf.den, math.pi / 2) == 1
    r_lo, r_hi = zero_bounds(tf.den)
    assert np.all((np.abs(np.roots(den)) > r_lo) & (np.abs(np.roots(den)) < r_hi))


def test_matignon_rejects_non_commensurate_high_degree():
    with pytest.raises(BadInput, match="degree"):
        matignon(closed(H_FO, FOPID))


def test_random_pid_loops_agree_with_python_control():
    rng = np.random.default_rng(5)
    for plant in (G, H):
        p = parse(plant)
        for _ in range(15):
            kp, ki, kd = rng.uniform(0.1, 40), rng.uniform(0, 40), rng.uniform(0, 0.5)
            c = parse(f"{kp} + {ki}/s + {kd}*s")
            ref = control.poles(control.feedback(p.to_control() * c.to_control()))
            assert is_stable((p * c).feedback()) == bool(np.all(ref.real < 0))


def test_common_power_of_s_cancels():
    assert is_stable(parse("s/(s*(s+1))"))  # = 1/(s+1)
    assert is_stable(parse("s^0.5/(s^1.5+s^0.5)"))  # = 1/(s+1)
    assert not is_stable(parse("1/(s^0.5*(s+1))"))


def test_matignon_on_integer_loops_is_the_half_plane_test():
    assert not matignon(closed(G, PID))
    assert matignon(closed(H, PID))
    # commensurate FO loop: 1/(s^1.5+1) under a PI^0.5 (exponents multiples of 0.5)
    assert matignon(parse("1/(s^1.5+1)").feedback(parse("2+s^-0.5"))) == is_stable(parse("1/(s^1.5+1)").feedback(parse("2+s^-0.5")))

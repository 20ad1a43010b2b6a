"""Time responses (Laplace inversion) against independent references:
Mittag-Leffler series and the erfc closed form in mpmath, mpmath's own de Hoog
inversion for the paper's loop, and python-control for integer orders."""

import math

import control
import mpmath as mp
import numpy as np
import pytest

from pservo.errors import BadInput
from pservo.fractional import parse
from pservo.fractional.timeresp import (
    impulse_response,
    ramp_response,
    response,
    step_response,
    zoh_pulse_response,
    zoh_response,
)

T_GRID = np.arange(5001) * 1e-3  # [0, 5] s, dt = 1 ms, first sample t = 0


def ml_series(a, b, z_of_t, ts, scale_of_t=lambda t: 1):
    """scale(t) * E_{a,b}(z(t)) by its power series sum z^k / Gamma(a k + b), mp.dps = 50."""
    with mp.workdps(50):
        a, b = mp.mpf(a), mp.mpf(b)
        zmax = max(abs(z_of_t(mp.mpf(t))) for t in ts)
        coef, k = [], 0
        while True:
            c = 1 / mp.gamma(a * k + b)
            coef.append(c)
            if k > 5 and abs(c) * zmax**k < mp.mpf(10) ** -35:
                break
            k += 1
        coef.reverse()
        out = []
        for t in ts:
            t = mp.mpf(t)
            z, acc = z_of_t(t), mp.mpf(0)
            for c in coef:
                acc = acc * z + c
            out.append(float(scale_of_t(t) * acc))
    return np.array(out)


def step_one_over_sa_plus_1(a, ts):
    """1 - E_a(-t^a): step response of 1/(s^a + 1)."""
    return 1 - ml_series(a, 1, lambda t: -(t**a), ts)


# reference points: every 10th sample of the grid and the first 50 (the steep start)
REF_IDX = np.union1d(np.arange(0, 5001, 10), np.arange(50))


@pytest.mark.parametrize("a", [0.3, 0.5, 0.8, 1.2, 1.5, 1.8])
def test_step_of_one_over_sa_plus_1_meets_1e_7(a):
    y = step_response(parse(f"1/(s^{a}+1)"), T_GRID)
    ref = step_one_over_sa_plus_1(a, T_GRID[REF_IDX])
    err = np.max(np.abs(y[REF_IDX] - ref))
    assert err <= 1e-7  # the required accuracy
    assert err <= 1e-11  # what the method reaches (module docstring)
    assert y[0] == 0.0


def test_half_order_against_erfc_closed_form():
    # 1/(s^0.5+1): y(t) = 1 - exp(t) erfc(sqrt t), every sample of the grid
    ts = T_GRID[::4]
    with mp.workdps(40):
        ref = np.array([float(1 - mp.exp(t) * mp.erfc(mp.sqrt(t))) for t in ts])
    y = step_response(parse("1/(s^0.5+1)"), ts)
    assert np.max(np.abs(y - ref)) <= 1e-11


def paper_loop_laplace(s):
    """Step transform of H_FO C_FO / (1 + H_FO C_FO), written out in mpmath."""
    h = mp.mpf("2.317") / (s * (mp.mpf("0.00208") * s ** mp.mpf("1.717") + mp.mpf("0.02287") * s ** mp.mpf("0.978") + 1))
    c = mp.mpf("7.609") + mp.mpf("29.365") * s ** mp.mpf("-0.011") + mp.mpf("0.799") * s ** mp.mpf("1.134")
    return h * c / (1 + h * c) / s


def test_paper_fo_loop_step_meets_1e_6():
    h = parse("2.317/(s*(0.00208*s^1.717+0.02287*s^0.978+1))")
    c = parse("7.609+29.365*s^-0.011+0.799*s^1.134")
    t = np.arange(1401) * 1e-3  # [0, 1.4] s
    y = step_response((h * c).feedback(), t)
    idx = np.array([1, 3, 10, 20, 35, 50, 70, 100, 150, 220, 300, 450, 700, 1000, 1400])
    with mp.workdps(25):
        ref = np.array([float(mp.invertlaplace(paper_loop_laplace, t[i], method="dehoog")) for i in idx])
    err = np.max(np.abs(y[idx] - ref))
    assert err <= 1e-6  # required
    assert err <= 1e-11  # reached
    assert y[0] == 0.0  # strictly proper loop
    assert np.max(y) > 1.1  # the loop overshoots (lightly damped poles)


@pytest.mark.parametrize(
    "text",
    [
        "2.325/(s*(0.000725*s^2+0.02704*s+1))*(6.786 + 0.07022/s + 0.0216*s)",
        "1/(s^2+0.2*s+100)",
        "(s+2)/(s+1)",
        "1/((s+1)*(s+3))",
    ],
)
def test_integer_order_against_python_control(text):
    tf = parse(text)
    if "6.786" in text:
        tf = tf.feedback()
    sys = tf.to_control()
    t = np.linspace(0.0, 3.0, 601)
    _, ref_step = control.step_response(sys, t)
    np.testing.assert_allclose(step_response(tf, t), ref_step, atol=1e-9)
    if tf.is_strictly_proper:
        _, ref_imp = control.impulse_response(sys, t)
        np.testing.assert_allclose(impulse_response(tf, t)[1:], ref_imp[1:], atol=1e-8 * np.max(np.abs(ref_imp)))
    _, ref_ramp = control.forced_response(sys, t, t)
    np.testing.assert_allclose(ramp_response(tf, t), ref_ramp, atol=1e-8)


def test_unstable_integer_loop_paper_g_under_pid():
    g = parse("1.0034/((1+2*0.6082*0.045*s+(0.045*s)^2)*(1+0.0542*s))")
    pid = parse("6.786 + 0.07022/s + 0.0216*s")
    loop = (g * pid).feedback()
    t = np.linspace(0, 1.0, 201)
    _, ref = control.step_response(loop.to_control(), t)
    y = step_response(loop, t)
    np.testing.assert_allclose(y, ref, rtol=1e-9, atol=1e-9)
    assert np.max(np.abs(y)) > 5  # growing oscillation


def test_analytic_power_laws():
    t = np.array([0.0, 0.01, 0.5, 1.0, 4.0])
    # step of s^-0.5 (half integrator): t^0.5 / Gamma(1.5)
    np.testing.assert_allclose(step_response(parse("s^-0.5"), t), t**0.5 / math.gamma(1.5), rtol=1e-12, atol=1e-15)
    # ramp of s^-0.5: t^1.5 / Gamma(2.5)
    np.testing.assert_allclose(ramp_response(parse("s^-0.5"), t), t**1.5 / math.gamma(2.5), rtol=1e-12, atol=1e-15)
    # impulse of s^-0.5: t^-0.5 / Gamma(0.5), singular at 0
    y = impulse_response(parse("s^-0.5"), t)
    assert y[0] == math.inf
    np.testing.assert_allclose(y[1:], t[1:] ** -0.5 / math.gamma(0.5), rtol=1e-12)
    # step of the improper s^0.5 is the integrable t^-0.5 / Gamma(0.5)
    np.testing.assert_allclose(step_response(parse("s^0.5"), t[1:]), t[1:] ** -0.5 / math.gamma(0.5), rtol=1e-12)


def test_biproper_initial_value_and_exponential():
    t = np.array([0.0, 0.1, 1.0, 5.0])
    y = step_response(parse("(s+2)/(s+1)"), t)
    np.testing.assert_allclose(y, 2 - np.exp(-t), rtol=1e-12)
    assert y[0] == 1.0  # initial-value theorem: H(inf)
    np.testing.assert_allclose(impulse_response(parse("1/(s+1)"), t), np.exp(-t), rtol=1e-12)


def test_unstable_fractional_pole_on_positive_axis():
    # 1/(s^0.5 - 2): pole at s = 4; step response t^0.5 E_{0.5,1.5}(2 t^0.5)
    t = np.linspace(0.0, 2.0, 41)
    ref = ml_series(0.5, 1.5, lambda x: 2 * x**0.5, t, lambda x: x**0.5)
    y = step_response(parse("1/(s^0.5-2)"), t)
    np.testing.assert_allclose(y, ref, rtol=1e-11, atol=1e-13)


def test_unstable_fractional_poles_in_right_half_plane():
    # 1/(s^2.4 + 1): poles at exp(+-j pi/2.4), Re > 0; step = t^2.4 E_{2.4,3.4}(-t^2.4)
    t = np.linspace(0.0, 5.0, 51)
    ref = ml_series(2.4, 3.4, lambda x: -(x**2.4), t, lambda x: x**2.4)
    y = step_response(parse("1/(s^2.4+1)"), t)
    np.testing.assert_allclose(y, ref, rtol=1e-10, atol=1e-11)


def test_zoh_against_control_discretisation():
    tf = parse("2.325/(s*(0.000725*s^2+0.02704*s+1))")
    dt = 1e-3
    rng = np.random.default_rng(7)
    u = rng.uniform(-1, 1, 1500)
    sysd = control.c2d(tf.to_control(), dt, method="zoh")
    _, ref = control.forced_response(sysd, np.arange(len(u)) * dt, u)
    np.testing.assert_allclose(zoh_response(tf, u, dt), ref, atol=1e-10)


def test_zoh_fractional_against_delayed_mittag_leffler_steps():
    # u alternates +1, -1 every 5 samples; y(k dt) = sum_j u_j (S((k-j) dt) - S((k-j-1) dt))
    a, dt, n = 0.7, 0.01, 300
    u = np.where((np.arange(n) // 5) % 2 == 0, 1.0, -1.0)
    s_ref = step_one_over_sa_plus_1(a, dt * np.arange(n))
    g = np.diff(s_ref, prepend=0.0)
    ref = np.array([np.dot(u[: k + 1], g[k::-1]) for k in range(n)])
    y = zoh_response(parse(f"1/(s^{a}+1)"), u, dt)
    np.testing.assert_allclose(y, ref, atol=1e-11)
    np.testing.assert_allclose(zoh_pulse_response(parse(f"1/(s^{a}+1)"), n, dt), g, atol=1e-12)


def test_zoh_constant_input_is_the_step():
    tf = parse("2.317/(s*(0.00208*s^1.717+0.02287*s^0.978+1))")
    dt = 2e-3
    y = zoh_response(tf, np.full(700, 0.5), dt)
    np.testing.assert_allclose(y, 0.5 * step_response(tf, dt * np.arange(700)), atol=1e-13)


def test_scalar_and_negative_times():
    tf = parse("1/(s^0.5+1)")
    assert step_response(tf, 1.0).shape == ()
    assert float(step_response(tf, 1.0)) == pytest.approx(1 - math.exp(1) * math.erfc(1), abs=1e-12)
    assert step_response(tf, -1.0) == 0.0
    assert response(tf, [0.0, 1.0], "step")[0] == 0.0


@pytest.mark.parametrize(
    "call",
    [
        lambda: response(parse("1/(s+1)"), [1.0], "sine"),
        lambda: impulse_response(parse("(s+2)/(s+1)"), [1.0]),  # Dirac at 0
        lambda: step_response(parse("7.609+29.365*s^-0.011+0.799*s^1.134"), [1.0]),
        lambda: step_response(parse("1/(s+1)"), np.ones((2, 2))),
        lambda: step_response(parse("1/(s+1)"), [np.nan]),
        lambda: step_response("1/(s+1)", [1.0]),
        lambda: zoh_response(parse("s^0.5"), [1.0, 2.0], 1e-3),
        lambda: zoh_response(parse("1/(s+1)"), [1.0, 2.0], 0.0),
        lambda: zoh_response(parse("1/(s+1)"), [1.0, math.inf], 1e-3),
        lambda: zoh_response(parse("1/(s+1)"), np.ones((2, 2)), 1e-3),
    ],
)
def test_bad_input(call):
    with pytest.raises(BadInput):
        call()


def test_lightly_damped_fo_loop_against_direct_bromwich_integral():
    # a random FOPID on H_FO whose loop has poles at -0.0416 +- 40.53j (damping 0.001).
    # Reference: the Bromwich integral on the line Re s = 0.5 as a Fourier cosine
    # integral, y(t) = (2 e^(0.5 t) / pi) int_0^inf Re F(0.5 + j w) cos(w t) dw
    # (QUADPACK QAWF, scipy.integrate.quad). mpmath's de Hoog and Talbot (40 digits)
    # agree at 2 s but return 0.99976 at 6 s: their contours miss the ringing.
    from scipy.integrate import quad

    kp, ki, kd, lam, mu = 22.630041949376718, 16.144299396578347, 0.32973171649909216, 1.1826430551426066, 0.4547922439374675
    h = parse("2.317/(s*(0.00208*s^1.717+0.02287*s^0.978+1))")
    loop = (h * parse(f"{kp}+{ki}*s^-{lam}+{kd}*s^{mu}")).feedback()

    def laplace(s):
        hs = 2.317 / (s * (0.00208 * s**1.717 + 0.02287 * s**0.978 + 1))
        cs = kp + ki * s ** (-lam) + kd * s**mu
        return hs * cs / (1 + hs * cs) / s

    t = np.array([0.3, 2.0, 6.0])
    ref = []
    for x in t:
        val, _ = quad(lambda w: laplace(0.5 + 1j * w).real, 0, np.inf, weight="cos", wvar=x, limlst=200, limit=400)
        ref.append(2 * math.exp(0.5 * x) / math.pi * val)
    np.testing.assert_allclose(step_response(loop, t), ref, atol=1e-7)
    assert ref[2] > 1.4  # still ringing at 6 s


@pytest.mark.parametrize(
    "text,closed_form",
    [
        ("1/(s+1)^3", lambda t: 1 - np.exp(-t) * (1 + t + t**2 / 2)),
        ("1/(s^2+1)^2", lambda t: 1 - np.cos(t) - t * np.sin(t) / 2),  # double poles at +-j
        ("1/(s-1)^2", lambda t: 1 + np.exp(t) * (t - 1)),  # unstable double pole
        ("1/((s+1)^2*(s+3))", lambda t: 1 / 3 - np.exp(-t) * (0.25 + 0.5 * t) - np.exp(-3 * t) / 12),
    ],
)
def test_repeated_poles_closed_forms(text, closed_form):
    # numpy.roots splits a multiple root into a cluster ~eps^(1/m) wide; the
    # cluster is merged into one pole of order m with its Laurent coefficients
    t = np.linspace(0.0, 10.0, 101)
    ref = closed_form(t)
    np.testing.assert_allclose(step_response(parse(text), t), ref, rtol=1e-12, atol=1e-12 * np.max(np.abs(ref)))


def test_repeated_fractional_poles_against_mpmath():
    # (s^2.4 + 1)^2: double poles at exp(+-j pi/2.4) in the right half-plane
    t = np.array([0.5, 1.0, 3.0])
    with mp.workdps(30):
        ref = [float(mp.invertlaplace(lambda s: 1 / (s * (s ** mp.mpf("2.4") + 1) ** 2), x, method="dehoog")) for x in t]
    np.testing.assert_allclose(step_response(parse("1/(s^2.4+1)^2"), t), ref, rtol=1e-11, atol=1e-13)


@pytest.mark.parametrize("lam", [1e-30, 1e-3, 1.0, 30.0])
def test_poles_near_the_origin_are_left_to_the_contour(lam):
    # 1/(s^1.5 + lam): pole at |s| = lam^(2/3) with a residue ~1/lam; step response
    # t^1.5 E_{1.5,2.5}(-lam t^1.5). Subtracting a tiny pole's huge residue would cancel.
    t = np.linspace(0.0, 5.0, 26)
    ref = ml_series(1.5, 2.5, lambda x: -lam * x**1.5, t, lambda x: x**1.5)
    y = step_response(parse(f"1/(s^1.5+{lam!r})"), t)
    np.testing.assert_allclose(y, ref, rtol=1e-11, atol=1e-13)

"""Rational approximations of s^a: errors checked against independent evaluations
(scipy.signal zpk/sos/bilinear routines, a dense state-space solve) and the
published Oustaloup N = 5 figures for s^0.5 over [1e-2, 1e2] rad/s."""

import math

import numpy as np
import pytest
import scipy.signal as sig

from pservo.errors import BadInput
from pservo.fractional.approx import fit_power, oustaloup, refined_oustaloup, tustin

W_BAND = np.logspace(-2, 2, 801)


def exact_errors(h, w, a):
    """Magnitude (dB) and phase (deg) error of h against (jw)^a, computed here."""
    ratio = h / (w**a * np.exp(1j * a * math.pi / 2))
    return np.abs(20 * np.log10(np.abs(ratio))).max(), np.abs(np.degrees(np.angle(ratio))).max()


def scipy_cont(approx, w):
    return sig.freqs_zpk(approx.zeros, approx.poles, approx.gain, worN=w)[1]


def scipy_disc(approx, w):
    return sig.freqz_zpk(approx.zeros, approx.poles, approx.gain, worN=w * approx.ts)[1]


def test_oustaloup_n5_reproduces_the_published_edge_errors():
    o = oustaloup(0.5, 1e-2, 1e2, 11)
    mag, phase = exact_errors(scipy_cont(o, W_BAND), W_BAND, 0.5)
    assert mag == pytest.approx(1.46, abs=0.01)
    assert phase == pytest.approx(22.5, abs=0.05)
    # the object's own figures agree with the independent evaluation
    assert o.max_mag_db == pytest.approx(mag, abs=1e-3)
    assert o.max_phase_deg == pytest.approx(phase, abs=1e-2)


def test_oustaloup_is_exact_at_the_geometric_centre():
    # symmetric corners about w = 1 for odd n: |H(j1)| = 1 and the phase is a*90 deg
    o = oustaloup(0.3, 1e-2, 1e2, 7)
    h = scipy_cont(o, np.array([1.0]))[0]
    assert abs(h) == pytest.approx(1.0, rel=1e-12)


def toolbox_refined(a, wb, wh, n, w, b=10.0, d=9.0):
    """The refined Oustaloup filter as two MATLAB toolboxes publish it (gain
    (d wh / b)^a), written out here from the formula, for comparison."""
    k = np.arange(1, n + 1)
    wz, wp = wb * (wh / wb) ** ((k - 0.5 - 0.5 * a) / n), wb * (wh / wb) ** ((k - 0.5 + 0.5 * a) / n)
    s = 1j * w
    h = (d * wh / b) ** a * (d * s**2 + b * wh * s) / (d * (1 - a) * s**2 + b * wh * s + d * a)
    for z, p in zip(wz, wp):
        h = h * (s + z) / (s + p)
    return h


@pytest.mark.parametrize("a", [0.5, -0.5, 0.2, 0.8])
def test_refined_oustaloup_error_is_centred(a):
    r = refined_oustaloup(a, 1e-2, 1e2, 11)
    assert np.all(r.poles < 0)  # stable, no pole at the origin either
    w = np.logspace(-2, 2, 401)  # w[200] = 1 rad/s, the geometric centre
    m = 20 * np.log10(np.abs(scipy_cont(r, w)) / w ** a)
    assert abs(m[200]) < 1e-9
    # the middle two decades are flat about zero, not offset
    middle = m[100:301]
    assert np.max(np.abs(middle)) < 0.1
    if a > 0:
        tb = 20 * np.log10(np.abs(toolbox_refined(a, 1e-2, 1e2, 11, w)) / w**a)
        # the same curve, shifted by a constant: the toolboxes' gain offset (d/b)^a
        assert np.ptp(tb - m) < 1e-9
        assert np.mean(tb - m) == pytest.approx(20 * a * math.log10(0.9), abs=2e-3)


def test_toolbox_refined_gain_offset_is_reproduced_and_removed():
    w0 = np.array([1.0])  # geometric centre of [1e-2, 1e2]
    tb = 20 * np.log10(np.abs(toolbox_refined(0.5, 1e-2, 1e2, 11, w0)[0]))
    assert tb == pytest.approx(-0.46, abs=0.01)
    ours = refined_oustaloup(0.5, 1e-2, 1e2, 11)
    assert abs(ours.errors(w0)[0][0]) < 1e-9


def test_fit_meets_the_goal_for_s05_with_11_states():
    f = fit_power(0.5, 1e-2, 1e2, 11)
    assert f.order <= 11
    mag, phase = exact_errors(scipy_cont(f, W_BAND), W_BAND, 0.5)
    assert mag <= 0.05
    assert phase <= 0.5
    assert np.all(f.poles < 0) and np.all(f.zeros < 0)


def test_discrete_fit_of_the_papers_derivative_order():
    ts = 1e-3
    f = fit_power(1.134, 0.1, 300.0, 8, ts)
    w = np.logspace(-1, math.log10(300), 500)
    mag, phase = exact_errors(scipy_disc(f, w), w, 1.134)
    assert mag <= 0.05 and phase <= 0.3
    assert np.all(np.abs(f.poles) < 1) and np.all(np.abs(f.zeros) <= 1)
    # above the band the gain stays within the cap of |(jw)^a| (up to Nyquist)
    wh = np.linspace(300, 0.999 * math.pi / ts, 200)
    assert np.all(np.abs(scipy_disc(f, wh)) <= 4.0 * 1.05 * wh**1.134)


def test_sos_and_state_space_match_the_zpk():
    f = fit_power(0.5, 1e-2, 1e2, 9)
    w = np.logspace(-2, 2, 50)
    h = scipy_cont(f, w)
    hs = np.ones_like(h)
    for row in f.sos():
        hs = hs * np.polyval(row[:3], 1j * w) / np.polyval(row[3:], 1j * w)
    assert np.max(np.abs(hs / h - 1)) < 1e-10
    A, B, C, D = f.statespace()
    hss = np.array([(C @ np.linalg.solve(1j * x * np.eye(len(A)) - A, B) + D)[0, 0] for x in w])
    assert np.max(np.abs(hss / h - 1)) < 1e-9
    fd = fit_power(-0.3, 0.1, 300.0, 6, 1e-3)
    wd = np.logspace(-1, 2.4, 50)
    hd = sig.sosfreqz(fd.sos(), worN=wd * 1e-3)[1]
    # polynomial rows carry roots as q = 1 - (1 - q): ~1e-9 of relative noise at low w
    assert np.max(np.abs(hd / fd.freqresp(wd) - 1)) < 1e-7


def test_tustin_matches_scipy_bilinear_with_prewarping():
    o = oustaloup(0.5, 1e-3, 1e4, 15)
    ts, w0 = 1e-3, 300.0
    d = tustin(o, ts, w0, band=(0.1, 300.0))
    fs_equiv = w0 / (2 * math.tan(w0 * ts / 2))
    zz, pz, kz = sig.bilinear_zpk(o.zeros, o.poles, o.gain, fs_equiv)
    w = np.logspace(-1, 3, 60)
    ref = sig.freqz_zpk(zz, pz, kz, worN=w * ts)[1]
    assert np.max(np.abs(d.freqresp(w) / ref - 1)) < 1e-10
    # exact at the prewarping frequency
    assert d.freqresp(np.array([w0]))[0] == pytest.approx(o.freqresp(np.array([w0]))[0], rel=1e-10)


@pytest.mark.parametrize(
    "call",
    [
        lambda: oustaloup(1.2, 1e-2, 1e2, 5),
        lambda: oustaloup(0.5, 1e2, 1e-2, 5),
        lambda: oustaloup(0.5, 1e-2, 1e2, 0),
        lambda: fit_power(0.5, 0.1, 4000.0, 5, 1e-3),
        lambda: fit_power(0.5, 0.1, 300.0, 5, -1e-3),
        lambda: fit_power(2.5, 0.1, 300.0, 5, 1e-3),
    ],
)
def test_bad_input_is_refused(call):
    with pytest.raises(BadInput):
        call()


def test_vector_fitting_recovers_an_integer_order_system():
    from pservo.fractional import parse
    from pservo.fractional.approx import approximate_system

    h = parse("2.325/(s*(0.000725*s^2+0.02704*s+1))")
    a = approximate_system(h, 0.1, 1000.0, 3)
    expected = np.r_[np.roots([0.000725, 0.02704, 1.0]), 0.0]
    got = np.sort_complex(a.poles)
    assert np.allclose(got, np.sort_complex(expected), atol=1e-8)
    assert a.max_mag_db < 1e-8


def test_vector_fitting_of_the_papers_fo_plant():
    from pservo.fractional import parse
    from pservo.fractional.approx import approximate_system

    h = parse("2.317/(s*(0.00208*s^1.717+0.02287*s^0.978+1))")
    a = approximate_system(h, 0.1, 1000.0, 10)
    A, B, C, D = a.statespace()
    assert A.shape == (10, 10)
    assert np.all(np.linalg.eigvals(A).real <= 1e-9)
    w = np.logspace(-1, 3, 200)
    # independent: the real state space solved per frequency against the exact
    # FO response written out here
    hss = np.array([(C @ np.linalg.solve(1j * x * np.eye(len(A)) - A, B) + D)[0, 0] for x in w])
    jw = 1j * w
    exact = 2.317 / (jw * (0.00208 * jw**1.717 + 0.02287 * jw**0.978 + 1))
    ratio = hss / exact
    assert np.max(np.abs(20 * np.log10(np.abs(ratio)))) <= 0.01
    assert np.max(np.abs(np.degrees(np.angle(ratio)))) <= 0.05


def test_vector_fitting_refuses_improper_systems():
    from pservo.fractional import parse
    from pservo.fractional.approx import approximate_system

    with pytest.raises(BadInput):
        approximate_system(parse("s^1.5+1"), 0.1, 100.0, 6)


def test_discrete_state_space_matches_scipy_zpk():
    f = fit_power(1.134, 0.1, 300.0, 8, 1e-3)
    A, B, C, D = f.statespace()
    w = np.logspace(-1, 3, 40)
    z = np.exp(1j * w * 1e-3)
    hss = np.array([(C @ np.linalg.solve(zk * np.eye(len(A)) - A, B) + D)[0, 0] for zk in z])
    assert np.max(np.abs(hss / scipy_disc(f, w) - 1)) < 1e-6

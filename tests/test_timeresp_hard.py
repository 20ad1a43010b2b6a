"""Time responses where the plain contour method failed silently (issue 11):
repeated fractional poles of order above 1, clustered poles, and poles near the
contour.  Each is held to 1e-10 against an independent reference computed here
in mpmath at 60 digits: the series of the (Prabhakar) Mittag-Leffler functions

    L^-1{ s^-1 (s^a + lam)^-g }(t) = t^(a g) E^g_(a, a g + 1)(-lam t^a),
    E^g_(a,b)(z) = sum_k (g)_k z^k / (k! Gamma(a k + b)).
"""

import mpmath as mp
import numpy as np
import pytest

from pservo.errors import RunFailed
from pservo.fractional import parse
from pservo.fractional import timeresp
from pservo.fractional.timeresp import step_response

T = np.linspace(0, 5, 5001)  # the grid of `pservo response --t-end 5 --dt 1e-3`
PICK = np.r_[np.arange(1, 5001, 211), np.arange(1385, 1415, 7), 5000]


def prabhakar_step(a, g, lam, t):
    out = []
    with mp.workdps(60):
        a, lam = mp.mpf(a), mp.mpf(lam)
        for tt in t:
            tt = mp.mpf(float(tt))
            z, total, k, poch = -lam * tt**a, mp.mpf(0), 0, mp.mpf(1)
            while True:
                term = poch * z**k / (mp.factorial(k) * mp.gamma(a * k + a * g + 1))
                total += term
                if k > 10 and abs(term) < mp.mpf(10) ** -40 * max(1, abs(total)):
                    break
                poch *= g + k
                k += 1
            out.append(float(tt ** (a * g) * total))
    return np.array(out)


def cluster_step(a, lam2, t):
    """Step response of 1/((s^a+1)(s^a+lam2)) = [1/(s^a+1) - 1/(s^a+lam2)] / (lam2 - 1),
    summed as one series (no cancellation at 60 digits)."""
    out = []
    with mp.workdps(60):
        a, lam2 = mp.mpf(a), mp.mpf(lam2)  # lam2 exactly the float the parser made
        e = lam2 - 1
        for tt in t:
            z, total, k = mp.mpf(float(tt)) ** a, mp.mpf(0), 0
            while True:
                term = (-z) ** k * (1 - lam2**k) / e / mp.gamma(a * k + a + 1)
                total += term
                if k > 10 and abs(term) < mp.mpf(10) ** -40:
                    break
                k += 1
            out.append(float(z * total))
    return np.array(out)


@pytest.mark.parametrize("a, g", [(1.5, 2), (1.8, 2), (1.9, 2), (1.5, 3), (1.9, 3), (1.2, 3)])
def test_repeated_fractional_poles(a, g):
    # before: 1/(s^1.5+1)^2 was 2.4e8 off with exit 0; the others were refused
    y = step_response(parse(f"1/(s^{a}+1)^{g}"), T)
    assert np.max(np.abs(y[PICK] - prabhakar_step(a, g, 1.0, T[PICK]))) < 1e-10


@pytest.mark.parametrize("e", [1e-3, 1e-4, 1e-5])
def test_clustered_fractional_poles(e):
    # before: 1.0e-5, 1.5e-2 and 1.05 off
    lam2 = 1.0 + e
    y = step_response(parse(f"1/((s^1.5+1)*(s^1.5+{lam2!r}))"), T)
    assert np.max(np.abs(y[PICK] - cluster_step(1.5, lam2, T[PICK]))) < 1e-10


@pytest.mark.parametrize("a", [0.5, 1.5])
@pytest.mark.parametrize("t_max", [1.0, 1.2, 1.39])
def test_unstable_pole_near_the_contour(a, t_max):
    # 1/(s^a - 1): pole at s = 1, |p| t_max in [1, 1.39]; before: up to 6.6e-8
    t = np.linspace(0, t_max, 1001)
    pick = np.r_[np.arange(1, 1001, 97), 1000]
    y = step_response(parse(f"1/(s^{a}-1)"), t)
    ref = prabhakar_step(a, 1, -1.0, t[pick])
    assert np.max(np.abs(y[pick] - ref) / np.maximum(1.0, np.abs(ref))) < 1e-10


def test_the_estimate_is_checked(monkeypatch):
    """With a tolerance below rounding no method can meet it: the response is
    refused (one line), never returned."""
    monkeypatch.setattr(timeresp, "TOLERANCE", 1e-18)
    monkeypatch.setattr(timeresp, "TARGET", 1e-18)
    with pytest.raises(RunFailed, match="cannot be computed to 1e-18"):
        step_response(parse("1/(s^1.5+1)^2"), T[:50])


def test_the_estimate_tracks_the_error():
    """The estimate of each value bounds the actual error (within a factor 10)
    where the contour alone is poor: the poles left to the contour."""
    inv = timeresp._Inverter(parse("1/(s^1.9+1)^2"), 1, "step")
    t = T[PICK]
    inv.clusters = []  # nothing subtracted: the contour alone, degraded near |p| t ~ 1
    y, est = inv._evaluate(t, 1.0)
    err = np.abs(y - prabhakar_step(1.9, 2, 1.0, t))
    assert np.max(err) > 1e-8  # the case is hard for the plain contour
    assert np.all(err <= 10 * est + 1e-13)


def test_cli_prints_the_bounded_response(tmp_path):
    from click.testing import CliRunner

    from pservo.cli.main import cli

    result = CliRunner().invoke(cli, ["response", "1/(s^1.5+1)^2", "--t-end", "5", "--dt", "1e-3", "--format", "csv"])
    assert result.exit_code == 0, result.output
    rows = np.array([[float(x) for x in line.split(",")] for line in result.output.strip().splitlines()[1:]])
    ref = prabhakar_step(1.5, 2, 1.0, rows[[1000, 5000], 0])
    assert np.max(np.abs(rows[[1000, 5000], 1] - ref)) < 1e-10

"""Loop margins and the Nyquist verdict (pservo.fractional.margins): integer
loops against python-control's stability_margins, dead-time loops against
closed forms, fractional loops against a dense evaluation of the exact
frequency response and against the poles of the closed loop."""

import json
import math

import control
import mpmath as mp
import numpy as np
import pytest
from click.testing import CliRunner

from pservo.fractional import parse
from pservo.fractional.margins import margins, nyquist_count
from pservo.fractional.stability import is_stable

H = "2.325/(s*(0.000725*s^2+0.02704*s+1))"
H_FO = "2.317/(s*(0.00208*s^1.717+0.02287*s^0.978+1))"
C_FO = "(7.609+29.365*s^-0.011+0.799*s^1.134)"


@pytest.mark.parametrize(
    "text",
    [
        f"6.786*{H}",
        f"(6.786+0.07022/s+0.0216*s)*{H}",
        "10/((s+1)*(s+2)*(s+3))",
        "4/(s*(s+1)*(s+2))",
        "100*(s+1)/(s^3+2*s^2+50*s+3)",
        "30/((s+1)*(s+2)*(s+3))",  # unstable closed loop: GM < 1
    ],
)
def test_integer_loops_match_python_control(text):
    loop = parse(text)
    m = margins(loop)
    gm, pm, sm, wpc, wgc, wms = control.stability_margins(loop.to_control())

    def close(a, b):
        return (math.isinf(a) and math.isinf(b)) or (math.isnan(a) and math.isnan(b)) or abs(a - b) <= 1e-9 * max(1.0, abs(b))

    assert close(m.gain_margin, gm) and close(m.phase_crossover, wpc)
    assert close(m.phase_margin_deg, pm) and close(m.gain_crossover, wgc)
    assert close(1.0 / m.ms, sm) and close(m.ms_frequency, wms)
    assert m.stable == is_stable(loop.feedback())


@pytest.mark.parametrize("k, t_d", [(2.0, 0.5), (3.0, 0.5), (3.2, 0.5), (10.0, 0.05), (31.0, 0.05), (32.0, 0.05)])
def test_delayed_integrator_closed_forms(k, t_d):
    # L = k exp(-T s)/s: w_gc = k, PM = 90 deg - k T; w_pc = pi/(2T), GM = pi/(2 k T);
    # stable iff k T < pi/2 (else a pair of closed-loop poles in Re s > 0)
    m = margins(parse(f"{k}*exp(-{t_d}*s)/s"))
    assert m.gain_crossover == pytest.approx(k, rel=1e-12)
    assert m.phase_margin_deg == pytest.approx(90.0 - math.degrees(k * t_d), abs=1e-9)
    assert m.phase_crossover == pytest.approx(math.pi / (2 * t_d), rel=1e-12)
    assert m.gain_margin == pytest.approx(math.pi / (2 * k * t_d), rel=1e-12)
    assert m.closed_loop_rhp_poles == (0 if k * t_d < math.pi / 2 else 2)


def _rhp_root(loop_text_mp, guess):
    with mp.workdps(30):
        root = mp.findroot(lambda s: 1 + loop_text_mp(s), mp.mpc(guess))
        return complex(root), float(abs(1 + loop_text_mp(root)))


def test_no_false_stable_with_delay_first_order():
    # L = k exp(-T s)/(s+1), T = 0.5: critical gain at tan(w) ... solve -atan(w) - w T = -pi
    t_d = 0.5
    from scipy.optimize import brentq

    w180 = brentq(lambda w: math.atan(w) + w * t_d - math.pi, 0.1, 20)
    k_crit = math.sqrt(1 + w180**2)
    assert nyquist_count(parse(f"{0.98 * k_crit}*exp(-{t_d}*s)/(s+1)"))[0] == 0
    z, _ = nyquist_count(parse(f"{1.02 * k_crit}*exp(-{t_d}*s)/(s+1)"))
    assert z == 2
    # an independent witness: a root of 1 + L in Re s > 0 (mpmath, 30 digits)
    k = 1.02 * k_crit
    root, res = _rhp_root(lambda s: k * mp.exp(-t_d * s) / (s + 1), 0.01 + 1j * w180)
    assert root.real > 0 and res < 1e-20


def test_fractional_loop_against_dense_evaluation_and_poles():
    loop = parse(f"{C_FO}*{H_FO}")
    m = margins(loop)
    w = np.logspace(0, 3, 1_000_001)
    h = loop.freqresp(w)
    dist = np.abs(1 + h)
    i = int(np.argmin(dist))
    assert m.ms == pytest.approx(1 / dist[i], rel=1e-9)
    assert m.ms_frequency == pytest.approx(w[i], rel=1e-5)
    lm = np.log(np.abs(h))
    j = int(np.nonzero(np.sign(lm[:-1]) != np.sign(lm[1:]))[0][0])
    w_gc = math.exp(np.interp(0.0, [lm[j + 1], lm[j]], [math.log(w[j + 1]), math.log(w[j])]))
    assert m.gain_crossover == pytest.approx(w_gc, rel=1e-9)
    pm = np.remainder(np.degrees(np.angle(loop.freqresp([m.gain_crossover])[0])), 360) - 180
    assert m.phase_margin_deg == pytest.approx(pm, abs=1e-9)
    assert m.stable == is_stable(loop.feedback()) is True


@pytest.mark.parametrize("k", [0.5, 2.0, 8.0, 30.0])
def test_fractional_nyquist_agrees_with_the_closed_loop_poles(k):
    loop = parse(f"{k}/(s^1.5*(s+1))")
    z, p = nyquist_count(loop)
    assert p == 0
    assert (z == 0) == is_stable(loop.feedback())


def test_delay_of_the_paper_loop_turns_it_unstable():
    stable = margins(parse(f"{C_FO}*{H_FO}*exp(-0.01*s)"))
    unstable = margins(parse(f"{C_FO}*{H_FO}*exp(-0.05*s)"))
    assert stable.stable and stable.phase_margin_deg == pytest.approx(
        49.521685543014 - math.degrees(0.01 * stable.gain_crossover), abs=1e-6
    )
    assert not unstable.stable and unstable.closed_loop_rhp_poles >= 2


def _cli(*args):
    from pservo.cli.main import cli

    return CliRunner().invoke(cli, list(args))


def test_cli_margins_formats_and_errors(tmp_path):
    result = _cli("margins", "4/(s*(s+1)*(s+2))", "--format", "json")
    assert result.exit_code == 0, result.output
    data = json.loads(result.output)
    assert data["gain_margin"] == pytest.approx(1.5, rel=1e-12)
    assert data["closed_loop_stable"] is True
    csv = _cli("margins", "2*exp(-0.9*s)/s", "--format", "csv")
    header, row = csv.output.strip().splitlines()[:2]
    values = dict(zip(header.split(","), row.split(",")))
    assert values["closed_loop_stable"] == "false" and float(values["gain_margin"]) == pytest.approx(math.pi / 3.6)
    bad = _cli("margins", "s^2/(s+1)")
    assert bad.exit_code == 2 and "improper" in bad.output
    png = tmp_path / "ny.png"
    ny = _cli("nyquist", "H_fo", "--controller", "fopid", "--format", "csv", "--points", "50", "--plot", str(png))
    assert ny.exit_code == 0, ny.output
    rows = ny.output.strip().splitlines()
    assert rows[0] == "w,re,im" and len(rows) >= 51
    assert png.stat().st_size > 1000
    resp = _cli("response", "exp(-0.1*s)/s", "--controller", "pid")
    assert resp.exit_code == 2 and "dead time" in resp.output

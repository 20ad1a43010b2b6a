"""pservo response / pservo bode through click's CliRunner: formats, numbers
against closed forms and python-control, bad input as one line and exit 2."""

import json
import math

import control
import numpy as np
import pytest
from click.testing import CliRunner

from pservo.cli.main import cli


def run(*args):
    result = CliRunner().invoke(cli, list(args))
    return result


def parse_csv(text):
    lines = text.strip().splitlines()
    header = lines[0].split(",")
    data = np.array([[float(x) for x in line.split(",")] for line in lines[1:]])
    return header, data


def test_response_csv_of_half_order_lag_matches_erfc():
    result = run("response", "1/(s^0.5+1)", "--t-end", "5", "--dt", "1e-3", "--format", "csv")
    assert result.exit_code == 0, result.output
    header, data = parse_csv(result.stdout)
    assert header == ["t", "y"]
    assert data.shape == (5001, 2)
    np.testing.assert_allclose(data[:, 0], np.arange(5001) * 1e-3, atol=1e-15)
    for i in (0, 1, 100, 2500, 5000):
        t = data[i, 0]
        assert data[i, 1] == pytest.approx(1 - math.exp(t) * math.erfc(math.sqrt(t)), abs=1e-11)


def test_response_of_loop_with_controller_against_python_control():
    result = run("response", "H", "--controller", "pid", "--t-end", "0.5", "--dt", "0.01", "--format", "json")
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["input"] == "step" and len(data["t"]) == 51
    h = control.tf([2.325], [0.000725, 0.02704, 1, 0])
    pid = control.tf([0.0216, 6.786, 0.07022], [1, 0])
    _, ref = control.step_response(control.feedback(h * pid), np.array(data["t"]))
    np.testing.assert_allclose(data["y"], ref, atol=1e-9)


def test_response_ramp_and_impulse():
    result = run("response", "1/s^0.5", "--input", "ramp", "--t-end", "1", "--dt", "0.5", "--format", "csv")
    _, data = parse_csv(result.stdout)
    np.testing.assert_allclose(data[:, 1], data[:, 0] ** 1.5 / math.gamma(2.5), rtol=1e-11)
    result = run("response", "1/(s^0.5+1)", "--input", "impulse", "--t-end", "1", "--dt", "0.5", "--format", "json")
    data = json.loads(result.stdout)
    assert data["y"][0] is None  # singular at 0+: inf is not JSON, so null
    assert data["y"][2] == pytest.approx(1 / math.sqrt(math.pi) - math.e * math.erfc(1), rel=1e-11)


def test_response_table_and_unstable_note():
    result = run("response", "G", "--controller", "pid", "--t-end", "1")
    assert result.exit_code == 0
    assert "not stable" in result.stderr
    assert "21 of 1001 rows" in result.stdout


def test_response_plot(tmp_path):
    out = tmp_path / "step.png"
    result = run("response", "H_fo", "--controller", "fopid", "--t-end", "1.4", "--plot", str(out), "--format", "csv")
    assert result.exit_code == 0, result.output
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bode_csv_of_model_is_exact():
    result = run("bode", "H_fo", "--w-min", "1", "--w-max", "100", "--points", "3", "--format", "csv")
    assert result.exit_code == 0, result.output
    header, data = parse_csv(result.stdout)
    assert header == ["w", "mag_db", "phase_deg"]
    np.testing.assert_allclose(data[:, 0], [1.0, 10.0, 100.0], rtol=1e-14)
    # hand-computed H_FO(j w), (jw)^a = w^a exp(j a pi/2)
    for w, mag, phase in data:
        p = lambda a: w**a * complex(math.cos(a * math.pi / 2), math.sin(a * math.pi / 2))  # noqa: E731
        h = 2.317 / (p(1.0) * (0.00208 * p(1.717) + 0.02287 * p(0.978) + 1))
        assert mag == pytest.approx(20 * math.log10(abs(h)), abs=1e-12)
        assert phase == pytest.approx(math.degrees(math.atan2(h.imag, h.real)) - (360 if h.imag > 0 else 0), abs=1e-10)


def test_bode_of_integer_model_matches_control():
    result = run("bode", "H", "--points", "50", "--format", "json")
    data = json.loads(result.stdout)
    mag, phase, _ = control.frequency_response(control.tf([2.325], [0.000725, 0.02704, 1, 0]), np.array(data["w"]))
    np.testing.assert_allclose(data["mag_db"], 20 * np.log10(mag), atol=1e-11)
    wrapped = lambda deg: np.angle(np.exp(1j * np.radians(deg)))  # noqa: E731  (control does not unwrap)
    np.testing.assert_allclose(wrapped(np.array(data["phase_deg"])), wrapped(np.degrees(phase)), atol=1e-11)
    assert np.all(np.diff(data["phase_deg"]) < 0)  # unwrapped: falls from -90 to -270 deg
    assert -270.0 < data["phase_deg"][-1] < -265.0  # -267.9 deg at 1000 rad/s
    assert data["phase_deg"][0] == pytest.approx(-90.0, abs=0.2)


def test_bode_controller_with_implementation():
    result = run("bode", "fopid", "--ts", "1e-3", "--w-min", "0.1", "--w-max", "300", "--points", "30", "--format", "csv")
    assert result.exit_code == 0, result.output
    header, data = parse_csv(result.stdout)
    assert header == ["w", "mag_db", "phase_deg", "mag_db_impl", "phase_deg_impl"]
    # exact C_FO(jw) at w = 0.1 by hand
    w = data[0, 0]
    c = 7.609 + 29.365 * w**-0.011 * complex(math.cos(-0.011 * math.pi / 2), math.sin(-0.011 * math.pi / 2)) + 0.799 * w**1.134 * complex(
        math.cos(1.134 * math.pi / 2), math.sin(1.134 * math.pi / 2))
    assert data[0, 1] == pytest.approx(20 * math.log10(abs(c)), abs=1e-12)
    # the shipped implementation is a fit within a fraction of a dB / degree over its band
    assert np.max(np.abs(data[:, 3] - data[:, 1])) < 0.1
    assert np.max(np.abs(data[:, 4] - data[:, 2])) < 1.0


def test_bode_plot(tmp_path):
    out = tmp_path / "bode.png"
    result = run("bode", "pid", "--ts", "1e-3", "--plot", str(out), "--format", "json")
    assert result.exit_code == 0, result.output
    assert out.read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize(
    "args,words",
    [
        (["response", "1/(s^0.5+"], "column 10"),
        (["response", "2*x"], "unknown name"),
        (["response", "H", "--t-end", "0"], "--t-end"),
        (["response", "H", "--t-end", "-1"], "--t-end"),
        (["response", "H", "--dt", "0"], "--dt"),
        (["response", "H", "--dt", "2", "--t-end", "1"], "longer than"),
        (["response", "H", "--dt", "nan"], "--dt"),
        (["response", "H", "--format", "xml"], "xml"),
        (["response", "H", "--input", "sine"], "sine"),
        (["response", "(s+2)/(s+1)", "--input", "impulse"], "Dirac"),
        (["response", "H", "--controller", "2*q"], "unknown name"),
        (["response", "H", "--plot", "out.jpg"], ".png"),
        (["bode", "H", "--w-min", "10", "--w-max", "1"], "--w-min"),
        (["bode", "H", "--w-min", "0"], "--w-min"),
        (["bode", "H", "--points", "1"], "--points"),
        (["bode", "H", "--format", "yaml"], "yaml"),
        (["bode", "H", "--ts", "1e-3"], "controllers"),
        (["bode", "pid", "--ts", "0"], "--ts"),
        (["bode", "missing.toml"], "not found"),
    ],
)
def test_bad_input_is_one_line_exit_2(args, words):
    result = run(*args)
    assert result.exit_code == 2, result.output
    assert words in result.stderr
    assert "Traceback" not in result.output
    if "pservo: error:" in result.stderr:
        assert len(result.stderr.strip().splitlines()) == 1


def test_help():
    for cmd in ("response", "bode"):
        result = run(cmd, "--help")
        assert result.exit_code == 0 and "--format" in result.stdout


def test_files_as_specs():
    from pservo.paths import calibration

    model, controller = str(calibration("laski/H_fo.toml")), str(calibration("laski/fopid.toml"))
    by_file = run("response", model, "--controller", controller, "--t-end", "0.2", "--dt", "0.01", "--format", "json")
    by_name = run("response", "H_fo", "--controller", "7.609+29.365*s^-0.011+0.799*s^1.134", "--t-end", "0.2",
                  "--dt", "0.01", "--format", "json")
    assert by_file.exit_code == 0, by_file.output
    np.testing.assert_allclose(json.loads(by_file.stdout)["y"], json.loads(by_name.stdout)["y"], atol=1e-13)
    bode_file = run("bode", controller, "--points", "4", "--format", "json")
    assert json.loads(bode_file.stdout)["system"].startswith("0.799*s^1.134")
    refused = run("bode", model, "--ts", "1e-3")
    assert refused.exit_code == 2 and "controllers" in refused.stderr

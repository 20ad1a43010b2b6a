"""The exported C99 controller, compiled with the system C compiler, against
the Python controller on 10,000 samples of a deterministic error signal."""

import math
import shutil
import subprocess

import numpy as np
import pytest

from pservo.controllers import ControllerParams, Implementation, SumOfPowersController, load_controller
from pservo.controllers.export_c import export_c, generate_c
from pservo.errors import BadInput

CC = shutil.which("cc") or shutil.which("gcc")
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler (cc or gcc) on PATH: the C export cannot be compiled here")

DRIVER = r"""
#include <stdio.h>
#include "NAME.h"
int main(void)
{
    NAME_state s;
    double r, m, m0, out0;
    int bumpless;
    NAME_init(&s);
    if (scanf("%d %lf %lf", &bumpless, &m0, &out0) != 3) return 1;
    if (bumpless) NAME_reset_bumpless(&s, (NAME_real)m0, (NAME_real)out0);
    while (scanf("%lf %lf", &r, &m) == 2) {
        NAME_real u = NAME_step(&s, (NAME_real)r, (NAME_real)m);
        printf("%.17g\n", (double)u);
    }
    return 0;
}
"""


def signals(n=10_000, seed=3):
    """Reference: steps and a sine; measurement: a lagged, noisy copy (seeded). Large
    enough errors to saturate the output now and then (anti-windup exercised)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 1e-3
    ref = 0.3 + 0.1 * np.sin(2 * math.pi * 0.5 * t) + 0.8 * (np.floor(t / 2.5) % 2)
    meas = np.empty(n)
    y = 0.3
    for k in range(n):
        y += 0.005 * (ref[k] - y) + rng.normal(0, 2e-5)
        meas[k] = y
    return ref, meas


def compile_and_run(tmp_path, ctrl, precision, ref, meas, name="ctrl", bumpless=None):
    export_c(ctrl, tmp_path, name=name, precision=precision)
    (tmp_path / "main.c").write_text(DRIVER.replace("NAME", name))
    exe = tmp_path / "run"
    built = subprocess.run(
        [CC, "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic", "-ffp-contract=off",
         str(tmp_path / "main.c"), str(tmp_path / f"{name}.c"), "-o", str(exe)],
        capture_output=True, text=True,
    )
    assert built.returncode == 0, built.stderr
    head = f"1 {bumpless[0]!r} {bumpless[1]!r}\n" if bumpless else "0 0 0\n"
    data = head + "\n".join(f"{float(r)!r} {float(m)!r}" for r, m in zip(ref, meas))
    out = subprocess.run([str(exe)], input=data, check=True, capture_output=True, text=True).stdout
    return np.array([float(x) for x in out.split()])


def python_run(ctrl, ref, meas, bumpless=None):
    if bumpless:
        ctrl.reset(measurement=bumpless[0], output=bumpless[1])
    else:
        ctrl.reset()
    return np.array([ctrl.update(float(r), float(m)) for r, m in zip(ref, meas)])


CASES = {
    "fopid": lambda: load_controller("fopid"),
    "pid": lambda: load_controller("pid"),
    "terms-on-measurement": lambda: SumOfPowersController(
        ControllerParams(type="terms", terms=((3.0, 0.0), (2.0, -0.5), (0.5, -1.2), (0.05, 0.7)), derivative_on="measurement")
    ),
    "gl": lambda: SumOfPowersController(
        ControllerParams(type="fopid", kp=7.609, ki=29.365, lam=0.011, kd=0.799, mu=1.134,
                         implementation=Implementation(method="grunwald-letnikov", memory=300))
    ),
    "p": lambda: load_controller("4"),
    "pd-fractional": lambda: load_controller("2+0.05*s^0.6"),
    "refined-oustaloup": lambda: SumOfPowersController(
        ControllerParams(type="fopid", kp=7.609, ki=29.365, lam=0.011, kd=0.799, mu=1.134,
                         implementation=Implementation(method="refined-oustaloup", order=7))
    ),
}


@needs_cc
@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("precision, tol", [("double", 1e-9), ("float", 1e-4)])
def test_c_matches_python(tmp_path, case, precision, tol):
    ctrl = CASES[case]()
    ref, meas = signals()
    if precision == "float":
        # a float controller sees float inputs: give Python the same (rounded) samples,
        # so that the comparison measures the arithmetic, not the input rounding
        # (the fopid's gain near Nyquist, ~3e4 V/m, turns 6e-8 m of rounding into 2 mV)
        ref, meas = ref.astype(np.float32).astype(float), meas.astype(np.float32).astype(float)
    u_py = python_run(ctrl, ref, meas)
    u_c = compile_and_run(tmp_path, ctrl, precision, ref, meas)
    assert len(u_c) == len(u_py) == 10_000
    saturated = np.mean(np.abs(u_py) >= 5.0)
    assert case in ("terms-on-measurement", "p", "pd-fractional") or saturated > 0.001  # the limits were reached
    # max relative difference, relative to the signal's size (|u| crosses zero)
    rel = np.max(np.abs(u_c - u_py)) / np.max(np.abs(u_py))
    assert rel <= tol


@needs_cc
@pytest.mark.parametrize("case", sorted(CASES))
def test_c_bumpless_start_matches_python(tmp_path, case):
    ctrl = CASES[case]()
    ref, meas = signals(2000)
    start = (float(meas[0]), 1.3)
    u_py = python_run(ctrl, ref, meas, start)
    u_c = compile_and_run(tmp_path, ctrl, "double", ref, meas, bumpless=start)
    if ctrl._int_terms:
        assert u_py[0] == pytest.approx(1.3, abs=1e-12)  # the first command is the given one
    assert np.max(np.abs(u_c - u_py)) / np.max(np.abs(u_py)) <= 1e-9


def test_c_header_names_the_interface():
    header, source = generate_c(load_controller("fopid"), "servo1", "float")
    for symbol in ("typedef float servo1_real;", "servo1_state", "servo1_init", "servo1_reset", "servo1_step",
                   "servo1_reset_bumpless"):
        assert symbol in header
    assert "#include <" not in source  # dependency-free


def test_export_refuses_bad_names_and_full_memory(tmp_path):
    with pytest.raises(BadInput):
        generate_c(load_controller("fopid"), "1bad")
    with pytest.raises(BadInput):
        generate_c(load_controller("fopid"), "ok", "long double")
    full = SumOfPowersController(
        ControllerParams(type="fopid", kp=1.0, kd=0.1, mu=0.5, implementation=Implementation(method="grunwald-letnikov", memory=0))
    )
    with pytest.raises(BadInput):
        generate_c(full)


def test_cli_export_controller(tmp_path):
    from click.testing import CliRunner

    from pservo.cli.main import cli

    runner = CliRunner()
    result = runner.invoke(cli, ["export-controller", "fopid", "--format", "c", "-o", str(tmp_path), "--precision", "float"])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "pservo_ctrl.h").is_file() and (tmp_path / "pservo_ctrl.c").is_file()
    assert "typedef float pservo_ctrl_real;" in (tmp_path / "pservo_ctrl.h").read_text()
    bad = runner.invoke(cli, ["export-controller", str(tmp_path / "missing.toml"), "-o", str(tmp_path)])
    assert bad.exit_code == 2

"""Issue 10's hostile inputs, one by one (the fuzz test, test_fuzz.py, generates
more): each is one line ``pservo: error: ...`` on stderr, exit 2, nothing created;
or, where the input is fine, it works. Plus the check module they go through
(pservo.store.schema) against hand-computed cases."""

from __future__ import annotations

import subprocess
import sys
import warnings
from pathlib import Path

import pytest
from click.testing import CliRunner

from pservo.cli.main import cli
from pservo.errors import BadInput
from pservo.store.schema import InputWarning, Num, Nums, Text, check_table, is_dir, is_file

ROOT = Path(__file__).resolve().parents[1]
RIG_SIM = (ROOT / "calibrations/laski/rig-sim.toml").read_text()
RIG_CAN = (ROOT / "calibrations/laski/rig-can-dbc.toml").read_text()
#: an expression of 263 characters without a "/": too long to be a file name
LONG = "(" + "+".join(["s"] * 130) + "+1)^-1"


def _invoke(tmp_path, *args):
    runs = tmp_path / "runs"
    result = CliRunner().invoke(cli, ["--runs", str(runs), *map(str, args)], prog_name="pservo")
    return result, runs


def _refused(tmp_path, *args, match: str = ""):
    result, runs = _invoke(tmp_path, *args)
    lines = result.stderr.strip().splitlines()
    assert result.exit_code == 2, (result.exit_code, result.stderr)
    assert len(lines) == 1 and lines[0].startswith("pservo: error: "), lines
    assert "internal error" not in lines[0] and "Traceback" not in result.output
    assert match in lines[0], lines[0]
    assert not runs.exists() or not any(runs.iterdir()), "a refused command left files behind"
    return lines[0]


def _rig(tmp_path, text: str) -> Path:
    path = tmp_path / "rig.toml"
    path.write_text(text)
    return path


def _replace(text: str, old: str, new: str) -> str:
    assert old in text
    return text.replace(old, new)


# expressions ---------------------------------------------------------------------
def test_an_expression_longer_than_a_file_name_is_read_as_an_expression(tmp_path):
    assert len(LONG) > 255 and "/" not in LONG
    result, runs = _invoke(tmp_path, "response", LONG, "--format", "csv", "--t-end", "1", "--dt", "0.5")
    assert result.exit_code == 0, result.stderr
    # 1/(130 s + 1): y(t) = 1 - exp(-t/130)
    rows = [list(map(float, line.split(","))) for line in result.stdout.strip().splitlines()[1:]]
    import math

    assert [t for t, _ in rows] == [0.0, 0.5, 1.0]
    for t, y in rows:
        assert y == pytest.approx(1 - math.exp(-t / 130), rel=1e-9, abs=1e-15)
    for command in (["bode", LONG, "--points", "3"],
                    ["--device", "model:H", "track", "--ref", "step", "--duration", "0.05", "--controller", LONG]):
        result, _ = _invoke(tmp_path, *command)
        assert "File name too long" not in result.stderr and "internal error" not in result.stderr


@pytest.mark.parametrize(
    "args, match",
    [
        (["response", "(1e200*s)^2"], "overflows"),
        (["response", "s^-1e308"], "beyond +-100"),
        (["response", "s^1e308"], "beyond +-100"),
        (["bode", "s^1e308"], "beyond +-100"),
        (["bode", "(s^60)*(s^60)"], "order 120"),
        (["bode", "1e300*s^100"], "not finite"),
        (["bode", "0"], "is 0: its gain in dB is -inf"),
        (["bode", "s-s"], "is 0: its gain in dB is -inf"),
        (["response", ""], "empty model"),
        (["bode", ""], "empty model"),
        (["response", "s" * 10_001], "more than 10000"),
        (["--device", "model:1/s^1e308", "track", "--ref", "step"], "beyond +-100"),
    ],
)
def test_bad_expressions_are_one_line(tmp_path, args, match):
    _refused(tmp_path, *args, match=match)


# options ---------------------------------------------------------------------------
@pytest.mark.parametrize("seed", ["99999999999999999999999", str(2**63), "-1"])
def test_a_seed_beyond_int64_is_refused_before_anything(tmp_path, seed):
    _refused(tmp_path, "--seed", seed, "--device", "model:H", "track", "--ref", "step", match="--seed")


def test_the_largest_seed_works(tmp_path):
    from pservo.store.runfile import open_run

    result, runs = _invoke(tmp_path, "--seed", str(2**63 - 1), "--device", "model:H", "-q", "track", "--ref", "step",
                           "--duration", "0.05")
    assert result.exit_code == 0, result.stderr
    assert open_run(Path(result.stdout.strip())).attrs["seed"] == 2**63 - 1


@pytest.mark.parametrize(
    "args, match",
    [
        (["identify", "dft", "--period", "3600", "--m", "1000"], "53.7 GiB"),
        (["track", "--ref", "sine", "--ts", "1e-5", "--duration", "3600"], "360,000,001 samples (2.68 GiB"),
        (["track", "--ref", "sine", "--ts", "nan"], "ts = nan is not a finite number"),
        (["track", "--ref", "sine", "--offset", "nan"], "offset_m = nan"),
        (["track", "--ref", "sine", "--amplitude", "1e308"], "amplitude_m = 1e+308 m is out of range"),
        (["identify", "dft", "--amplitude", "nan"], "amplitude_m = nan"),
    ],
)
def test_requests_beyond_the_machine_are_refused_with_the_numbers(tmp_path, args, match):
    _refused(tmp_path, "--device", "model:H", *args, match=match)


def _protocol(tmp_path, name: str, old: str, new: str) -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(_replace((ROOT / f"protocols/{name}.toml").read_text(), old, new))
    return path


@pytest.mark.parametrize(
    "name, old, new, match",
    [
        ("warmup", "dwell_s = [0.6, 1.2]", "dwell_s = [0.6, 1e6]", "dwell_s[1] = 1e+06 s is out of range"),
        ("warmup", "speed_m_s = 0.5 ", "speed_m_s = 1e-300 ", "speed_m_s = 1e-300 m/s is out of range"),
        ("identify-step", "levels_m = [0.25, 0.35, 0.25, 0.15, 0.25, 0.35, 0.45, 0.35, 0.25, 0.15, 0.25, 0.35, 0.25]",
         "levels_m = [" + ", ".join(["0.25", "0.35"] * 50_000) + "]", "would last 150000 s"),
        ("identify-dft", "period_s = 1.0 ", "period_s = 3600.0 ", "7,207,200,000 samples (53.7 GiB"),
        ("track", "duration_s = 14.0\n\n[step]", "duration_s = inf\n\n[step]", "duration_s = inf is not a finite number"),
        ("track", 'controller = "fopid"', "controller = 5", "controller must be"),
    ],
)
def test_protocol_files_that_would_allocate_too_much_or_disable_a_check(tmp_path, name, old, new, match):
    path = _protocol(tmp_path, name, old, new)
    command = {"warmup": ["warmup"], "identify-step": ["identify", "step"], "identify-dft": ["identify", "dft", "--m", "1000"],
               "track": ["track", "--ref", "sine"]}[name]
    line = _refused(tmp_path, "--device", "model:H", *command, "--protocol", path)
    assert match in line


def test_the_size_check_counts_before_generating():
    from pservo.protocols.plans import MAX_REFERENCE_SAMPLES, check_size

    assert MAX_REFERENCE_SAMPLES * 8 == 2 * 2**30  # the stated bound: 2 GiB of float64
    assert check_size(86_400_001, "24 h at 1 ms", 1e-3) == 86_400_001  # 0.64 GiB: allowed
    with pytest.raises(BadInput, match=r"7,207,200,000 samples \(53.7 GiB"):
        check_size(2002 * 3_600_000, "dft", 1e-3, max_s=None)
    with pytest.raises(BadInput, match="longer than the 86400 s"):
        check_size(86_400_002, "track", 1e-3)


# rig files ---------------------------------------------------------------------------
_SIM = ("sim",)  # a [sim] parameter: read by the sim device only
RIG_CASES = [
    ("watchdog_s = 0.05", "watchdog_s = nan", "watchdog_s = nan is not a finite number (need 0 < watchdog_s <= 1 s)"),
    ("watchdog_s = 0.05", "watchdog_s = inf", "watchdog_s = inf"),
    ("watchdog_s = 0.05", "watchdog_s = 0", "watchdog_s = 0 s is out of range"),
    ("watchdog_s = 0.05", "watchdog_s = -1", "watchdog_s = -1 s is out of range"),
    ("max_error_m = 0.25", "max_error_m = 0.5", "must be below the soft-limit span 0.5 m"),
    ("max_error_m = 0.25", "max_error_m = 0.25\nstuck_vs = nan", "stuck_vs = nan"),
    ("max_error_m = 0.25", "max_error_m = 0.25\nstuck_vs = 1e9", "stuck_vs = 1e+09 V s is out of range"),
    ("max_error_m = 0.25", "max_error_m = 0.25\nstuck_deadband_v = 1.0", "stuck_deadband_v = 1 V is out of range"),
    ("position_max_m = 0.55", "position_max_m = 1e300", "position_max_m = 1e+300 m is out of range"),
    ("position_max_m = 0.55", "position_max_m = 99999999999999999999999", "position_max_m = 99999999999999999999999"),
    ("position_max_m = 0.55", "position_max_m = true", "position_max_m must be a number"),
    ("centre_v = 5.0", "centre_v = nan", "centre_v = nan"),
    ('[device]\nkind = "sim"\nname = "laski-sim"', "device = 5", "[device] must be a table"),
    ("[valve]\ncentre_v = 5.0\nmin_v = 0.0\nmax_v = 10.0\n", "", "[valve] must be a table"),  # valve = 5 on top
    ("substep_s = 1e-4 ", "substep_s = 1e-12 ", "substep_s = 1e-12 s is out of range", *_SIM),
    ("substep_s = 1e-4 ", "substep_s = nan ", "substep_s = nan", *_SIM),
    ("mass_kg = 2.9 ", "mass_kg = 1e300 ", "mass_kg = 1e+300 kg is out of range", *_SIM),
    ("noise_m = 0.0", "noise_m = 1e300", "noise_m = 1e+300 m is out of range"),
    ("[model]", "[modle]", "unknown key(s) modle"),
]


@pytest.mark.parametrize("case", RIG_CASES, ids=[c[1][:30] or "valve = 5" for c in RIG_CASES])
def test_rig_numbers_are_finite_and_in_range(tmp_path, case):
    old, new, match, device = (*case, "model:H")[:4]
    text = _replace(RIG_SIM, old, new)
    path = _rig(tmp_path, text if new else "valve = 5\n" + text)
    line = _refused(tmp_path, "--rig", path, "--device", device, "track", "--ref", "step", match=match)
    assert "rig file" in line


def test_the_sim_device_refuses_a_sub_step_that_would_stall_every_sample(tmp_path):
    path = _rig(tmp_path, _replace(RIG_SIM, "substep_s = 1e-4 ", "substep_s = 1e-12 "))
    _refused(tmp_path, "--rig", path, "track", "--ref", "step", match="substep_s = 1e-12 s is out of range")


@pytest.mark.parametrize("table", ["limits", "valve"])
def test_a_sim_rig_without_a_table_warns_with_the_defaults(tmp_path, table):
    from pservo.store.rigfile import SafetyLimits, load_rig

    start = RIG_SIM.index(f"[{table}]")
    end = RIG_SIM.index("\n[", start + 1)
    path = _rig(tmp_path, RIG_SIM[:start] + RIG_SIM[end + 1:])
    with pytest.warns(InputWarning, match=rf"has no \[{table}\] table: using the defaults .*"):
        rig = load_rig(path)
    if table == "limits":
        assert rig.limits == SafetyLimits()
    result, _ = _invoke(tmp_path, "--rig", path, "--device", "model:H", "-q", "track", "--ref", "step", "--duration", "0.05")
    assert result.exit_code == 0, result.stderr
    warning = [line for line in result.stderr.splitlines() if line.startswith("pservo: warning: ")]
    assert len(warning) == 1 and f"no [{table}] table" in warning[0]
    assert ("watchdog_s = 0.05" if table == "limits" else "centre_v = 5, min_v = 0, max_v = 10") in warning[0]


@pytest.mark.parametrize("cut", ["[limits]", "[valve]", "watchdog_s = 0.05\n", "position_min_m = 0.05\n"])
def test_a_can_rig_without_its_limits_is_refused(tmp_path, cut):
    from pservo.store.rigfile import load_rig

    if cut.startswith("["):
        start = RIG_CAN.index(cut)
        text = RIG_CAN[:start] + RIG_CAN[RIG_CAN.index("\n[", start + 1) + 1:]
    else:
        text = _replace(RIG_CAN, cut, "")
    path = _rig(tmp_path, text)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(BadInput, match="a CAN rig"):
            load_rig(path)
    _refused(tmp_path, "--rig", path, "--device", "can", "track", "--ref", "step", match="a CAN rig")


def test_the_shipped_rigs_load_without_warnings():
    from pservo.store.rigfile import load_rig

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for path in sorted((ROOT / "calibrations/laski").glob("rig-*.toml")):
            load_rig(path)


# controller files --------------------------------------------------------------------
@pytest.mark.parametrize(
    "old, new, match",
    [
        ("kp = 7.609", "kp = 1e300", "kp = 1e+300 V/m is out of range"),
        ("ts = 0.001", "ts = 1e-12", "ts = 1e-12 s is out of range"),
        ("u_max = 5.0", "u_max = 1e300", "u_max = 1e+300 V is out of range"),
        ("w_high = 300.0", "w_high = 1e300", "w_high = 1e+300 rad/s is out of range"),
        ("memory = 1000", "memory = 99999999999999999999999", "memory = 99999999999999999999999 is out of range"),
        ("loop_t_end = 1.4", "loop_t_end = nan", "loop_t_end"),
    ],
)
def test_controller_numbers_are_in_range(tmp_path, old, new, match):
    path = tmp_path / "c.toml"
    path.write_text(_replace((ROOT / "calibrations/laski/fopid.toml").read_text(), old, new))
    _refused(tmp_path, "bode", path, "--points", "5", match=match)


# the check module ----------------------------------------------------------------------
def test_num_ranges_units_and_types():
    spec = Num("s", 0.0, 1.0, low_open=True)
    assert spec.check(1, "w", "f") == 1.0 and spec.check(0.5, "w", "f") == 0.5
    for bad, text in [(0, "w = 0 s is out of range (need 0 < w <= 1 s)"), (1.5, "out of range"),
                      (float("nan"), "not a finite number"), (True, "must be a number"), ("1", "must be a number"),
                      (10**400, "is out of range"), (None, "must be a number")]:
        with pytest.raises(BadInput, match=f"^f: .*{text}".replace("(", r"\(").replace(")", r"\)")):
            spec.check(bad, "w", "f")
    assert Num("", 1, 10, integer=True).check(3.0, "n", "f") == 3
    with pytest.raises(BadInput, match="not a whole number"):
        Num("", 1, 10, integer=True).check(2.5, "n", "f")
    assert Nums(Num("m", 0, 1), length=2).check([0, 1], "r", "f") == [0.0, 1.0]
    with pytest.raises(BadInput, match=r"r\[1\] = nan"):
        Nums(Num("m", 0, 1)).check([0.5, float("nan")], "r", "f")


def test_check_table_unknown_missing_and_defaults():
    fields = {"a": Num("m"), "b": Num("s", required=False, default=2.0), "c": Text(required=False)}
    assert check_table({"a": 1}, fields, "t") == {"a": 1.0, "b": 2.0}
    with pytest.raises(BadInput, match=r"unknown key\(s\) z \(valid: a, b, c\)"):
        check_table({"a": 1, "z": 0}, fields, "t")
    with pytest.raises(BadInput, match=r"missing key\(s\) a"):
        check_table({}, fields, "t")
    with pytest.raises(BadInput, match="t must be a table"):
        check_table(5, fields, "t")


def test_path_tests_never_raise_for_text_that_cannot_be_a_path(tmp_path):
    assert not is_file("s" * 300) and not is_dir("s" * 300) and not is_file("a\0b")
    assert is_dir(tmp_path) and not is_file(tmp_path)


def test_the_check_module_imports_nothing_of_pservo_but_errors():
    import ast

    tree = ast.parse((ROOT / "pservo/store/schema.py").read_text())
    names = {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.module}
    names |= {alias.name for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names}
    assert {n for n in names if n.startswith("pservo")} == {"pservo.errors"}


# the real entry point, a few ---------------------------------------------------------------
@pytest.mark.parametrize(
    "args, code",
    [
        (["--seed", "99999999999999999999999", "--device", "model:H", "track", "--ref", "step"], 2),
        (["--rig", "RIG", "--device", "model:H", "response", "(1e200*s)^2"], 2),
    ],
)
def test_the_console_entry_point(tmp_path, args, code):
    rig = _rig(tmp_path, _replace(RIG_SIM, "watchdog_s = 0.05", "watchdog_s = nan"))
    args = [str(rig) if a == "RIG" else a for a in args]
    proc = subprocess.run([sys.executable, "-m", "pservo", "--runs", str(tmp_path / "runs"), *args],
                          capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == code, proc.stderr
    assert "Traceback" not in proc.stderr and "Warning" not in proc.stderr
    if code == 2:
        assert len(proc.stderr.strip().splitlines()) == 1 and proc.stderr.startswith("pservo: error: ")
        assert not (tmp_path / "runs").exists()

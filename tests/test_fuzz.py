"""Hostile input, generated (hypothesis): expressions, rig, protocol and controller
files and the acquisition commands' options.

The contract (docs/CONTRACTS.md, issue 10): every input either works or is refused with
exit 2 and ONE line ``pservo: error: ...`` on stderr; never a traceback, an
"internal error" or a Python warning (RuntimeWarning from a NaN); nothing left
behind when refused; a run that starts leaves a readable run file with its status.
In the library: a result or :class:`~pservo.errors.BadInput`, nothing else.

Budget: the normal suite runs a fixed, derandomized set of examples (a few
hundred, seconds). ``PSERVO_FUZZ_EXAMPLES=N`` gives every in-process test N
examples and every command-line test N // 10 (at least its normal count);
``PSERVO_FUZZ_REPORT=FILE`` writes the outcome table (JSON) there, and
``-s`` prints it.
"""

from __future__ import annotations

import copy
import datetime
import json
import math
import os
import sys
import warnings
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import pytest
import tomli_w
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pservo.cli.main import cli
from pservo.errors import BadInput
from pservo.store.schema import InputWarning

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = int(os.environ.get("PSERVO_FUZZ_EXAMPLES", "0") or 0)
#: a command-line example whose plan is longer than this is planned (library) but not run
MAX_RUN_SAMPLES = 20_000


def _settings(normal: int, cli: bool = False):
    n = max(normal, EXAMPLES // 10) if (EXAMPLES and cli) else (max(normal, EXAMPLES) if EXAMPLES else normal)
    return settings(max_examples=n, derandomize=True, deadline=None, database=None, print_blob=False,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much,
                                           HealthCheck.function_scoped_fixture, HealthCheck.data_too_large])


# the closing table ------------------------------------------------------------
TABLE: dict[str, Counter] = defaultdict(Counter)
OUTCOMES = ("works", "clean error", "crash", "data lost", "not run (long)")


def _record(category: str, outcome: str) -> None:
    assert outcome in OUTCOMES
    TABLE[category][outcome] += 1
    if outcome != "not run (long)":
        TABLE[category]["tried"] += 1


@pytest.fixture(scope="module", autouse=True)
def _report_table():
    yield
    rows = {cat: dict(TABLE[cat]) for cat in sorted(TABLE)}
    target = os.environ.get("PSERVO_FUZZ_REPORT")
    if target:
        Path(target).write_text(json.dumps(rows, indent=1))
    print("\ncategory | tried | works | clean errors | crashes | data lost | not run (long)")
    for cat, c in rows.items():
        print(f"{cat} | {c.get('tried', 0)} | {c.get('works', 0)} | {c.get('clean error', 0)} | "
              f"{c.get('crash', 0)} | {c.get('data lost', 0)} | {c.get('not run (long)', 0)}")


# checking one call ------------------------------------------------------------
def _python_warnings(caught) -> list[str]:
    return [f"{w.category.__name__}: {w.message}" for w in caught if not issubclass(w.category, InputWarning)]


def library_call(category: str, fn):
    """``fn()`` must return or raise BadInput with a one-line message, and warn nothing
    but InputWarning. Returns (ok, value)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            value = fn()
        except BadInput as exc:
            message = str(exc)
            if "\n" in message or not message.strip():
                _record(category, "crash")
                pytest.fail(f"BadInput message is not one line: {message!r}")
            outcome, ok, value = "clean error", False, exc
        except Exception as exc:
            _record(category, "crash")
            raise AssertionError(f"{type(exc).__name__} instead of BadInput: {exc}") from exc
        else:
            outcome, ok = "works", True
    extra = _python_warnings(caught)
    if extra:
        _record(category, "crash")
        pytest.fail(f"Python warnings: {extra}")
    _record(category, outcome)
    return ok, value


def run_cli(category: str, args: list[str], runs: Path, *, finite_csv: bool = False):
    """Run ``pservo --runs RUNS ARGS`` in-process and check the contract; returns the result."""
    from pservo.store.runfile import open_run

    before = set(runs.rglob("*")) if runs.exists() else set()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = CliRunner().invoke(cli, ["--runs", str(runs), *args], prog_name="pservo")
    stderr = result.stderr
    lines = [line for line in stderr.strip().splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith("pservo: error: ")]
    new = sorted(set(runs.rglob("*")) - before) if runs.exists() else []
    problems = []
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        problems.append(f"exception {type(result.exception).__name__}: {result.exception}")
    if "Traceback" in stderr or "Traceback" in result.stdout or "internal error" in stderr:
        problems.append("traceback or internal error")
    problems += [f"python warning {w}" for w in _python_warnings(caught)]
    lost = False
    if result.exit_code == 2:
        others = [line for line in lines if not line.startswith("pservo: warning: ")]
        if len(errors) != 1 or len(others) != 1:
            problems.append(f"exit 2 without exactly one error line: {lines}")
        if new:
            problems.append(f"files left behind: {[p.name for p in new]}")
    elif result.exit_code in (0, 1):
        if result.exit_code == 1 and (not errors or "internal error" in errors[-1]):
            problems.append(f"exit 1 without a clean error line: {lines[-3:]}")
        for path in (p for p in new if p.suffix == ".h5"):
            try:
                record = open_run(path)
                if record.status not in ("complete", "failed", "aborted"):
                    lost = True
                    problems.append(f"run file {path.name} has status {record.status!r}")
            except BadInput as exc:
                lost = True
                problems.append(f"run file unreadable: {exc}")
        if finite_csv and result.exit_code == 0:
            # from the second row on: at t = 0 a response may be singular (s^0.5: inf, printed as such)
            rows = [line.split(",") for line in result.stdout.strip().splitlines()[2:]]
            values = [float(x) for row in rows for x in row]
            if not values or not all(math.isfinite(v) for v in values):
                problems.append("output is not finite (nan/inf printed)")
    else:
        problems.append(f"exit status {result.exit_code}")
    if problems:
        _record(category, "data lost" if lost else "crash")
        pytest.fail(f"pservo {' '.join(args)[:300]}: {problems}; stderr: {stderr[-500:]!r}")
    _record(category, "works" if result.exit_code in (0, 1) else "clean error")
    for path in new:  # keep the folder small for the next example
        if path.is_file():
            path.unlink()
    return result


# strategies ---------------------------------------------------------------------
HOSTILE = [
    float("nan"), float("inf"), float("-inf"), 0, -1, 0.0, -0.0, 1e308, -1e308, 5e-324, 1e-12,
    2**63, 2**70, -(2**70), 10**400, True, False, "", "abc", "1e-3", [], [1, 2], [float("nan")], {}, {"a": 1},
    datetime.date(2020, 1, 1), datetime.time(12, 0),
]
hostile_values = st.one_of(
    st.sampled_from(HOSTILE),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(2**80), max_value=2**80),
    st.text(max_size=12),
    st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=4),
)


def _scaled(value):
    """Numbers near a shipped value (inside and outside its range)."""
    return st.sampled_from([-1.0, 0.0, 1e-9, 0.5, 0.9, 0.999, 1.0, 1.001, 1.1, 2.0, 10.0, 1e3, 1e9]).map(
        lambda f: type(value)(value * f) if isinstance(value, float) or f.is_integer() or f > 1 else value * f)


@st.composite
def mutated(draw, base: str, extra_tables=()):
    """The shipped file ``base`` (parsed) with 1..2 hostile edits: a value replaced or
    scaled, a key or table removed, an unknown key or table added, a table turned into
    a value. (By name, so that hypothesis's repr of the strategy stays short.)"""
    data = copy.deepcopy(_base(base))
    for _ in range(draw(st.integers(1, 2))):
        tables = [()] + [(k,) for k, v in data.items() if isinstance(v, dict)]
        tables += [(k, k2) for k, v in data.items() if isinstance(v, dict) for k2, v2 in v.items() if isinstance(v2, dict)]
        where = draw(st.sampled_from(tables))
        node = data
        for key in where:
            node = node[key]
        keys = sorted(node)
        action = draw(st.sampled_from(["value", "value", "scaled", "scaled", "delete", "unknown", "table"]))
        if action in ("value", "scaled", "delete") and keys:
            key = draw(st.sampled_from(keys))
            if action == "delete":
                del node[key]
            elif action == "scaled" and isinstance(node[key], (int, float)) and not isinstance(node[key], bool):
                node[key] = draw(_scaled(node[key]))
            else:
                node[key] = draw(hostile_values)
        elif action == "unknown":
            node[draw(st.sampled_from(["typo", "Watchdog_s", "kind ", "x" * 300]))] = draw(hostile_values)
        else:
            name = draw(st.sampled_from([*extra_tables, "limits", "valve", "device", "sim", "moves"]))
            node[name] = draw(st.one_of(hostile_values, st.just({})))
    return data


def _write(path: Path, data: dict) -> Path:
    path.write_bytes(tomli_w.dumps(data).encode())
    return path


_BASES: dict = {}


def _base(rel: str) -> dict:
    if rel not in _BASES:
        with open(ROOT / rel, "rb") as fh:
            _BASES[rel] = tomllib.load(fh)
    return _BASES[rel]


# expressions ----------------------------------------------------------------------
_number_text = st.one_of(
    st.sampled_from(["0", "1", "2.5", ".5", "1e308", "1e-308", "1e200", "1e400", "9" * 400, "0.0", "3e-320"]),
    st.floats(min_value=0, allow_nan=False, allow_infinity=False).map(repr),
)
_exponent_text = st.one_of(
    st.sampled_from(["2", "0.5", "-1", "1e308", "-1e308", "(-2)", "100", "101", "1.717", "(1e-320)", "-0"]),
    st.integers(-200, 200).map(str),
    st.floats(-300, 300, allow_nan=False).map(lambda x: f"({x!r})"),
)


def _extend(children):
    return st.one_of(
        st.tuples(children, st.sampled_from(["+", "-", "*", "/"]), children).map("".join),
        children.map(lambda c: f"({c})"),
        st.tuples(children, _exponent_text).map(lambda t: f"{t[0]}^{t[1]}"),
        children.map(lambda c: f"-{c}"),
    )


EXPRESSIONS = st.one_of(
    st.recursive(st.one_of(_number_text, st.just("s")), _extend, max_leaves=10),
    st.text(alphabet="s0123456789.eE+-*/^() \txy\u00e9", max_size=40),
    st.integers(100, 300).map(lambda n: "+".join(["s"] * n)),
    st.integers(1, 120).map(lambda n: "(" * n + "s" + ")" * n),
)


@_settings(400)
@given(text=EXPRESSIONS)
def test_fuzz_expressions_parse_or_refuse(text):
    from pservo.fractional import parse

    ok, tf = library_call("expressions (parse)", lambda: parse(text))
    if ok:  # a parsed system has finite terms of bounded order
        terms = (*tf.num, *tf.den)
        assert all(math.isfinite(c) and math.isfinite(e) and abs(e) <= 100 for c, e in terms)


@_settings(25, cli=True)
@given(text=EXPRESSIONS, command=st.sampled_from(["bode", "response"]))
def test_fuzz_expressions_on_the_command_line(tmp_path, text, command):
    args = [command, text, "--format", "csv"]
    args += ["--points", "20"] if command == "bode" else ["--t-end", "0.2", "--dt", "0.02"]
    run_cli(f"expressions ({command})", args, tmp_path / "runs", finite_csv=True)


# rig files -------------------------------------------------------------------------
RIG = "calibrations/laski/rig-sim.toml"
CAN_RIG = "calibrations/laski/rig-can-dbc.toml"


@_settings(100)
@given(data=mutated(RIG, extra_tables=("model", "can")), device=st.sampled_from(["sim", "model:H"]))
def test_fuzz_rig_files_load_or_refuse(tmp_path, data, device):
    from pservo.devices import open_device

    path = _write(tmp_path / "rig.toml", data)

    def load():
        dev = open_device(device, path, seed=1)
        try:
            dev.advance(1e-3)  # the physics with these parameters, one sample
            return dev.read()
        finally:
            dev.close()

    ok, sample = library_call("rig files (open device)", load)
    if ok:
        assert math.isfinite(sample.position)


@_settings(60)
@given(data=mutated(CAN_RIG))
def test_fuzz_can_rig_limits_are_never_guessed(tmp_path, data):
    from pservo.devices.can.config import parse_can_section
    from pservo.store.rigfile import load_rig

    path = _write(tmp_path / "rig.toml", data)

    def load():
        rig = load_rig(path)
        if rig.kind == "can":  # and its [can] section (paths relative to the shipped file's folder)
            parse_can_section(rig.raw, ROOT / CAN_RIG)
        return rig

    ok, rig = library_call("rig files (CAN, load)", load)
    if ok and rig.kind == "can":  # a CAN rig that loads gave every limit itself
        for key in ("position_min_m", "position_max_m", "watchdog_s", "max_error_m"):
            assert key in data["limits"] and getattr(rig.limits, key) == data["limits"][key]


@_settings(12, cli=True)
@given(data=mutated(RIG, extra_tables=("model",)))
def test_fuzz_rig_files_on_the_command_line(tmp_path, data):
    path = _write(tmp_path / "rig.toml", data)
    run_cli("rig files (track)", ["--rig", str(path), "--device", "model:H", "--seed", "1",
                                  "track", "--ref", "step", "--duration", "0.05"], tmp_path / "runs")


# protocol files ----------------------------------------------------------------------
PROTOCOLS = {kind: f"protocols/{kind}.toml" for kind in ("warmup", "identify-step", "identify-dft", "track")}


def _plan(kind: str, path: Path, ref: str):
    from pservo.protocols import dft_plan, load_protocol, step_plan, track_plan, warmup_plan
    from pservo.runner.safety import check_plan
    from pservo.store.rigfile import SafetyLimits

    proto = load_protocol(path, kind)
    plan = {"warmup": lambda: warmup_plan(proto, 1), "identify-step": lambda: step_plan(proto),
            "identify-dft": lambda: dft_plan(proto), "track": lambda: track_plan(proto, ref)}[kind]()
    full = plan.with_approach(0.3)
    check_plan(full.reference, SafetyLimits())
    return full


_COMMANDS = {"warmup": ["warmup"], "identify-step": ["identify", "step"], "identify-dft": ["identify", "dft"],
             "track": ["track"]}
protocol_cases = st.sampled_from(sorted(PROTOCOLS)).flatmap(
    lambda kind: st.tuples(st.just(kind), mutated(PROTOCOLS[kind], extra_tables=("approach", "sine", "steps")),
                           st.sampled_from(["sine", "step", "ramp", "multistep"])))


@_settings(120)
@given(case=protocol_cases)
def test_fuzz_protocol_files_plan_or_refuse(tmp_path, case):
    kind, data, ref = case
    path = _write(tmp_path / f"{kind}.toml", data)
    ok, plan = library_call("protocol files (plan)", lambda: _plan(kind, path, ref))
    if ok:
        assert np.isfinite(plan.reference).all() and plan.n <= 2**28


@_settings(12, cli=True)
@given(case=protocol_cases)
def test_fuzz_protocol_files_on_the_command_line(tmp_path, case):
    kind, data, ref = case
    path = _write(tmp_path / f"{kind}.toml", data)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            n = _plan(kind, path, ref).n
    except Exception:
        n = 0  # refused (or broken): the command line must say so in one line
    if n > MAX_RUN_SAMPLES:
        _record("protocol files (run)", "not run (long)")
        return
    args = ["--device", "model:H", "--seed", "1", *_COMMANDS[kind], "--protocol", str(path)]
    run_cli("protocol files (run)", args + (["--ref", ref] if kind == "track" else []), tmp_path / "runs")


# controller files ----------------------------------------------------------------------
CONTROLLERS = ["calibrations/laski/fopid.toml", "calibrations/laski/pid.toml"]


@_settings(150)
@given(data=st.sampled_from(CONTROLLERS).flatmap(lambda base: mutated(base, extra_tables=("implementation",))))
def test_fuzz_controller_files_load_or_refuse(tmp_path, data):
    from pservo.controllers.params import load_controller_params

    path = _write(tmp_path / "c.toml", data)
    ok, params = library_call("controller files (load)", lambda: load_controller_params(path))
    if ok:
        assert all(math.isfinite(k) and math.isfinite(a) for k, a in params.power_terms())


@_settings(12, cli=True)
@given(data=st.sampled_from(CONTROLLERS).flatmap(lambda base: mutated(base, extra_tables=("implementation",))))
def test_fuzz_controller_files_on_the_command_line(tmp_path, data):
    path = _write(tmp_path / "c.toml", data)
    run_cli("controller files (bode)", ["bode", str(path), "--points", "10", "--format", "csv"], tmp_path / "runs",
            finite_csv=True)


# command-line options --------------------------------------------------------------------
_option_text = st.one_of(
    st.sampled_from(["nan", "inf", "-inf", "-1", "0", "1e308", "1e-300", "99999999999999999999999", "abc", "",
                     "0x10", "1_000", " 1", "--help"]),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.floats(0.001, 2.0).map(lambda x: f"{x:.4g}"),
    st.integers(-5, 2000).map(str),
)
_OPTIONS = {
    "track": ["--amplitude", "--offset", "--frequency", "--duration", "--ts", "--controller"],
    "warmup": ["--moves", "--ts"],
    "identify step": ["--ts"],
    "identify dft": ["--amplitude", "--period", "--m", "--ts"],
}


#: values each option takes (runs that work, short ones)
_VALID = {
    "--amplitude": st.floats(0.005, 0.1).map(lambda x: f"{x:.3g}"),
    "--offset": st.floats(0.2, 0.4).map(lambda x: f"{x:.3g}"),
    "--frequency": st.floats(0.1, 5.0).map(lambda x: f"{x:.3g}"),
    "--duration": st.floats(0.01, 0.5).map(lambda x: f"{x:.3g}"),
    "--ts": st.sampled_from(["0.001", "0.002", "0.005", "0.01", "1e-3"]),
    "--controller": st.sampled_from(["4", "pid", "fopid", "4+0.5*s^-0.5", "2*s^2", "1/(s+1)", "pid.toml", "s^3"]),
    "--moves": st.integers(1, 3).map(str),
    "--period": st.sampled_from(["0.02", "0.04", "0.1", "0.2", "0.03"]),
    "--m": st.integers(1, 2).map(str),
}


@st.composite
def option_cases(draw):
    command = draw(st.sampled_from(sorted(_OPTIONS)))
    names = draw(st.lists(st.sampled_from(_OPTIONS[command]), min_size=1, max_size=3, unique=True))
    options = {name: draw(_VALID[name] if draw(st.integers(0, 4)) else _option_text) for name in names}
    if command in ("warmup", "identify dft") and draw(st.booleans()):  # short enough to run
        options.setdefault("--moves" if command == "warmup" else "--period", draw(_VALID["--moves" if command == "warmup" else "--period"]))
        if command == "identify dft":
            options.setdefault("--m", "1")
    valid_seed = st.integers(0, 2**63 - 1).map(str)
    seed = draw(st.sampled_from([None, valid_seed, valid_seed, _option_text]))
    seed = seed if seed is None else draw(seed)
    ref = draw(st.sampled_from(["sine", "step", "ramp", "multistep"]))
    return command, options, seed, ref


def _planned_samples(command: str, options: dict, ref: str) -> int:
    """The plan's length if every option is a number the library takes; 0 if not."""
    from pservo.protocols import dft_plan, load_protocol, step_plan, track_plan, warmup_plan

    try:
        values = {k.strip("-"): float(v) for k, v in options.items() if k != "--controller"}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if command == "track":
                plan = track_plan(load_protocol(None, "track"), ref, controller=options.get("--controller"),
                                  **{k: values.get(k) for k in ("amplitude", "offset", "frequency", "duration", "ts")})
            elif command == "warmup":
                moves = values.get("moves")
                plan = warmup_plan(load_protocol(None, "warmup"), 1, ts=values.get("ts"),
                                   moves=None if moves is None else int(moves) if moves.is_integer() else moves)
            elif command == "identify step":
                plan = step_plan(load_protocol(None, "identify-step"), ts=values.get("ts"))
            else:
                m = values.get("m")
                plan = dft_plan(load_protocol(None, "identify-dft"), ts=values.get("ts"), amplitude=values.get("amplitude"),
                                period=values.get("period"), m=None if m is None else int(m) if m.is_integer() else m)
        return plan.with_approach(0.3).n
    except Exception:
        return 0


@_settings(30, cli=True)
@given(case=option_cases())
def test_fuzz_command_line_options(tmp_path, case):
    command, options, seed, ref = case
    if _planned_samples(command, options, ref) > MAX_RUN_SAMPLES:
        _record("command-line options", "not run (long)")
        return
    args = ["--device", "model:H"] + ([f"--seed={seed}"] if seed is not None else [])
    args += command.split() + (["--ref", ref] if command == "track" else [])
    for name, value in options.items():
        args.append(f"{name}={value}")
    run_cli("command-line options", args, tmp_path / "runs")


_MODEL_OPTIONS = {
    "response": {"--t-end": st.sampled_from(["0.1", "1", "2"]), "--dt": st.sampled_from(["0.01", "0.05", "0.001"]),
                 "--input": st.sampled_from(["step", "ramp", "impulse"]),
                 "--controller": st.sampled_from(["pid", "fopid", "4", "s^0.5", "1/(s+1)"])},
    "bode": {"--w-min": st.sampled_from(["0.01", "1", "100"]), "--w-max": st.sampled_from(["10", "1000", "1e5"]),
             "--points": st.sampled_from(["2", "10", "50"]), "--ts": st.sampled_from(["0.001", "0.01", "1e-4"])},
}


@st.composite
def model_tool_cases(draw):
    command = draw(st.sampled_from(sorted(_MODEL_OPTIONS)))
    system = draw(st.sampled_from(["H", "G", "H_fo", "1/(s+1)", "fopid", "pid", "2.3/(s*(0.0007*s^2+0.027*s+1))"]))
    names = draw(st.lists(st.sampled_from(sorted(_MODEL_OPTIONS[command])), min_size=1, max_size=3, unique=True))
    options = {name: draw(_MODEL_OPTIONS[command][name] if draw(st.integers(0, 2)) else _option_text) for name in names}
    return command, system, options


@_settings(12, cli=True)
@given(case=model_tool_cases())
def test_fuzz_model_tool_options(tmp_path, case):
    command, system, options = case
    try:  # a long response (many samples) is not run here: the command's own bound is 10 million
        samples = float(options.get("--t-end", "2")) / float(options.get("--dt", "0.001"))
        points = float(options.get("--points", "200"))
    except (ValueError, ZeroDivisionError):
        samples = points = 0.0
    if (math.isfinite(samples) and 1e5 < samples <= 1e7) or (math.isfinite(points) and 1e4 < points <= 1e6):
        _record("model tools (bode, response)", "not run (long)")
        return
    args = [command, system, "--format", "csv", *(f"{name}={value}" for name, value in options.items())]
    run_cli("model tools (bode, response)", args, tmp_path / "runs", finite_csv=True)

"""Test tiers (CONTRIBUTING.md): markers put on each test by what its code does.

``subprocess``, ``realtime`` and ``can_process`` are found from the source of
the test function and of the module's own helper functions it calls (a test
that calls ``_start()``, which calls ``subprocess.Popen``, is a subprocess
test), so a new test is classified without anyone remembering to mark it.
``slow`` is the list below, from ``pytest --durations`` (each took more than
about 3 s on the 2-core CI machine under load), plus any explicit
``@pytest.mark.slow``. ``make test-fast`` deselects all four.
"""

from __future__ import annotations

import inspect
import re
import types

import pytest

#: marker -> pattern in a function's source that makes a test of that kind
KIND_PATTERNS = {
    "subprocess": re.compile(r"\bsubprocess\.|\bPopen\b|\bsys\.executable\b|\bEmulatorProcess\b"),
    "realtime": re.compile(r"--realtime|realtime\s*=\s*True|\bWallClock"),
    "can_process": re.compile(r"udp_multicast|\bEmulatorProcess\b"),
}

#: node ids (or their prefixes) of tests that take more than a few seconds
SLOW = (
    "tests/test_demo.py",
    "tests/test_packaging.py",
    "tests/test_can_device.py::test_a_client_that_finds_another_master_sends_nothing_more",
    "tests/test_fit.py::test_a_fit_that_overflows_fails_without_a_model_file_or_warnings",
    "tests/test_fit.py::test_samples_outside_the_analysed_window_are_not_judged",
    "tests/test_fit.py::test_tf3_",
    "tests/test_stuck_sensor.py::test_tracking_runs_do_not_trip_it",
    "tests/test_stuck_sensor.py::test_warmup_and_identification_do_not_trip_it",
    "tests/test_redesign.py::test_bad_loop_settings_are_one_line_errors",
    "tests/test_timeresp.py::test_paper_fo_loop_step_meets_1e_6",
    "tests/test_tune.py::test_cli_tune_writes_controller_and_map",
)


def _source(obj) -> str:
    try:
        return inspect.getsource(obj)
    except (OSError, TypeError):
        return ""


def _kinds(func, module: types.ModuleType, seen: set) -> set[str]:
    """The kinds of ``func``: its own source's, and those of the module-level
    functions of ``module`` that it names (followed transitively)."""
    if func in seen:
        return set()
    seen.add(func)
    source = _source(func)
    kinds = {name for name, pattern in KIND_PATTERNS.items() if pattern.search(source)}
    code = getattr(func, "__code__", None)
    names = set(code.co_names) if code is not None else set()
    for name in names:
        helper = getattr(module, name, None)
        if isinstance(helper, types.FunctionType) and helper.__module__ == module.__name__:
            kinds |= _kinds(helper, module, seen)
    return kinds


def pytest_collection_modifyitems(config, items):
    cache: dict = {}
    for item in items:
        func = getattr(item, "function", None)
        if func is None:
            continue
        key = (item.module, func)
        if key not in cache:
            kinds = _kinds(func, item.module, set())
            # fixtures of the module that the test requests count as its helpers too
            for name in getattr(item, "fixturenames", ()):
                fixture = getattr(item.module, name, None)
                wrapped = getattr(fixture, "__wrapped__", None) or getattr(fixture, "__pytest_wrapped__", None)
                target = getattr(wrapped, "obj", wrapped)
                if isinstance(target, types.FunctionType):
                    kinds |= _kinds(target, item.module, set())
            cache[key] = kinds
        for kind in cache[key]:
            item.add_marker(getattr(pytest.mark, kind))
        if item.nodeid.startswith(SLOW):
            item.add_marker(pytest.mark.slow)


@pytest.fixture(autouse=True)
def _private_realisation_cache(tmp_path_factory, monkeypatch):
    """Controllers designed at load in a test (and in the CLI processes it starts)
    are cached in a folder of the test session, never in the user's ~/.cache."""
    monkeypatch.setenv("PSERVO_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "realisations"))

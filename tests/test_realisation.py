"""Stored realisations (issue 12): designed once, kept exactly, loaded without optimising."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tomllib
import warnings
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from pservo.controllers import SHIPPED_CONTROLLERS, ControllerParams, load_controller
from pservo.controllers import realisation as rz
from pservo.controllers.realisation import RealisationNote, design, design_hash, from_table, to_table
from pservo.errors import BadInput
from pservo.paths import calibration

SHIPPED = sorted(SHIPPED_CONTROLLERS)


def shipped(name: str) -> tuple[ControllerParams, dict, Path]:
    path = calibration(SHIPPED_CONTROLLERS[name])
    data = tomllib.loads(path.read_text())
    return ControllerParams.from_dict(data, str(path)), data, path


def run_errors(controller, n: int = 400) -> list[float]:
    """The controller's outputs on a fixed, seeded error sequence (bumpless start included)."""
    rng = np.random.default_rng(3)
    ref = np.cumsum(rng.normal(0.0, 1e-3, n))
    controller.reset(0.0, 0.1)
    return [controller.update(float(r), 0.0) for r in ref]


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_realisation_equals_a_fresh_design(name):
    params, data, path = shipped(name)
    stored = from_table(data["realisation"], params, str(path))
    assert stored is not None, f"{path}: its [realisation] is stale: run pservo design {path} -o {path}"
    fresh = design(params)
    assert stored.hash == fresh.hash == design_hash(params)
    assert stored.ts == fresh.ts == params.ts
    assert stored.gain_trim == pytest.approx(fresh.gain_trim, rel=1e-12, abs=0)
    assert len(stored.operators) == len(fresh.operators)
    for s, f in zip(stored.operators, fresh.operators):
        assert (s.a, s.kind, s.integrator) == (f.a, f.kind, f.integrator)
        assert s.gain == pytest.approx(f.gain, rel=1e-12, abs=0)
        assert np.allclose(s.r, f.r, rtol=1e-12, atol=1e-15) and np.allclose(s.c, f.c, rtol=1e-12, atol=0)
    assert stored.max_mag_db == pytest.approx(fresh.max_mag_db, rel=1e-9)
    assert stored.max_phase_deg == pytest.approx(fresh.max_phase_deg, rel=1e-9)


def _forbid_optimising(monkeypatch):
    """Every way a design optimises raises; the in-process design caches are emptied."""
    import scipy.optimize

    import pservo.controllers.redesign as redesign
    import pservo.fractional.approx as approx
    from pservo.controllers.realise import design_operator

    def refuse(*args, **kwargs):
        raise AssertionError("a stored controller was optimised at load")

    for module in (scipy.optimize, approx):
        for name in ("least_squares", "minimize_scalar", "minimize", "least_squares"):
            if hasattr(module, name):
                monkeypatch.setattr(module, name, refuse)
    monkeypatch.setattr(approx, "fit_power", refuse)
    monkeypatch.setattr(redesign, "_redesign", refuse)
    monkeypatch.setattr(rz, "design", refuse)
    design_operator.cache_clear()
    redesign._loop_match.cache_clear()


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_controllers_load_with_the_optimisers_patched_to_raise(name, monkeypatch):
    designed = run_errors(load_controller(name, cache=False))  # the reference, before the patch
    _forbid_optimising(monkeypatch)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no note either: nothing was designed
        ctrl = load_controller(name)
    assert ctrl.realisation.source == "stored"
    assert run_errors(ctrl) == designed  # the same filter, bit for bit


def test_shipped_controllers_load_where_scipy_optimize_cannot_even_be_imported():
    code = (
        "import sys\n"
        "sys.modules['scipy.optimize'] = None  # import scipy.optimize -> ImportError\n"
        "sys.modules['scipy.signal'] = None\n"
        "from pservo.controllers import load_controller\n"
        f"for name in {SHIPPED!r}:\n"
        "    c = load_controller(name)\n"
        "    assert c.realisation.source == 'stored', name\n"
        "    c.reset(); c.update(0.01, 0.0)\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('scipy', 'numba', 'matplotlib', 'control')))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "['scipy.optimize', 'scipy.signal']"  # only the two blocked entries


def test_toml_round_trip_is_bit_exact():
    params, data, path = shipped("fopid")
    real = from_table(data["realisation"], params, "fopid")
    text = tomli_w.dumps({"realisation": to_table(real)})
    back = from_table(tomllib.loads(text)["realisation"], params, "again")
    assert back.operators == real.operators and back.gain_trim == real.gain_trim
    awkward = [0.1 + 0.2, 1 / 3, 5e-324, 2.2250738585072014e-308, 1.7976931348623157e308, -0.0, 9.639332345967037e-05]
    assert tomllib.loads(tomli_w.dumps({"x": awkward}))["x"] == awkward
    assert all(math.copysign(1, a) == math.copysign(1, b) for a, b in
               zip(tomllib.loads(tomli_w.dumps({"x": awkward}))["x"], awkward))


def test_the_hash_covers_what_the_design_depends_on_and_nothing_else():
    params, _, _ = shipped("fopid")
    h = design_hash(params)
    assert h.startswith("sha256:") and len(h) == 7 + 64
    # not designed from: the output limits and the description
    assert design_hash(params.replace(u_min=-0.35, u_max=0.35, description="x")) == h
    from dataclasses import replace

    impl = params.implementation
    for changed in (
        params.replace(kp=7.61), params.replace(mu=1.135), params.replace(ts=5e-4),
        params.replace(derivative_on="measurement", implementation=replace(impl, loop_plant="")),
        params.replace(implementation=replace(impl, w_high=310.0)),
        params.replace(implementation=replace(impl, loop_plant="2.3/(s*(0.02*s+1))")),
    ):
        assert design_hash(changed) != h
    # the pid and pid-study differ only in their limits: one design
    assert design_hash(shipped("pid")[0]) == design_hash(shipped("pid-study")[0])


def test_the_design_version_enters_the_hash(monkeypatch):
    params, data, _ = shipped("fopid")
    monkeypatch.setattr(rz, "DESIGN_VERSION", rz.DESIGN_VERSION + 1)
    assert design_hash(params) != data["realisation"]["hash"]
    assert from_table(data["realisation"], params, "fopid") is None  # stale: designed afresh


def _edited_fopid(tmp_path: Path, old: str, new: str) -> Path:
    text = calibration("laski/fopid-study.toml").read_text()
    assert old in text
    path = tmp_path / "edited.toml"
    path.write_text(text.replace(old, new, 1))
    return path


def test_a_stale_realisation_is_designed_once_said_so_and_cached(tmp_path):
    path = _edited_fopid(tmp_path, "kp = 7.609", "kp = 7.5")
    with pytest.warns(RealisationNote) as notes:
        first = load_controller(str(path))
    assert first.realisation.source == "designed"
    note = notes[0].message
    assert note.reason == "stale" and "other parameters" in str(note)
    assert note.cache_path is not None and note.cache_path.exists()
    assert f"pservo design {path} -o {path}" in note.hint
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        second = load_controller(str(path))  # from the cache: no design, no note
    assert second.realisation.source == "cached"
    assert second.realisation.operators == first.realisation.operators
    assert run_errors(second) == run_errors(first)


def test_an_expression_or_another_ts_is_designed_with_a_note():
    with pytest.warns(RealisationNote) as notes:
        c = load_controller("7.609+29.365*s^-0.011+0.799*s^1.134", cache=False)
    assert notes[0].message.reason == "missing" and c.realisation.source == "designed"
    assert "-o controller.toml" in notes[0].message.hint
    with pytest.warns(RealisationNote) as notes:
        c = load_controller("fopid-study", ts=5e-4, cache=False)
    assert notes[0].message.reason == "stale" and c.ts == 5e-4
    assert "pservo design fopid-study --ts 0.0005 -o fopid-study-0.0005s.toml" in notes[0].message.hint


def test_a_closed_form_design_needs_no_note():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert load_controller("4", cache=False).realisation.source == "designed"
        assert load_controller("pid", ts=5e-4, cache=False).ts == 5e-4  # stale, but tustin is closed-form


def test_a_damaged_cache_entry_is_designed_again(tmp_path):
    path = _edited_fopid(tmp_path, "kd = 0.799", "kd = 0.8")
    with pytest.warns(RealisationNote) as notes:
        load_controller(str(path))
    notes[0].message.cache_path.write_text("[realisation]\nversion = 1\nhash = 'nonsense'\n")
    with pytest.warns(RealisationNote):
        again = load_controller(str(path))
    assert again.realisation.source == "designed"


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda t: t["operators"][0]["c"].__setitem__(0, math.nan), "finite"),
        (lambda t: t["operators"][0]["c"].__setitem__(0, 2.5), "in (0, 2)"),
        (lambda t: t["operators"][1]["r"].pop(), "list of 8 numbers"),
        (lambda t: t["operators"].pop(), "2 operator(s)"),
        (lambda t: t.__setitem__("colour", "red"), "unknown [realisation] key(s) colour"),
        (lambda t: t.__setitem__("gain_trim", 0.9), "gain_trim must be 1"),
        (lambda t: t["operators"][0].__setitem__("a", -0.012), "s^-0.011"),
        (lambda t: t.__setitem__("ts", 0.002), "not the controller's"),
        (lambda t: t["operators"][0].__setitem__("integrator", True), "has no accumulator"),
    ],
)
def test_a_malformed_realisation_is_bad_input(edit, message):
    params, data, path = shipped("fopid-study")
    table = json.loads(json.dumps(data["realisation"]))
    edit(table)
    with pytest.raises(BadInput, match=r"\[realisation\]|operator") as exc:
        from_table(table, params, "controller file x.toml")
    assert message in str(exc.value) and "pservo design" in str(exc.value)


def test_the_run_file_records_the_realisation_it_ran(tmp_path):
    from pservo.runner import run_track
    from pservo.store.runfile import open_run

    result = run_track("step", "fopid", duration=0.05, device="model:H", runs_dir=tmp_path, seed=1)
    ran = open_run(result.path).attrs["controller"]["realisation"]
    params, data, _ = shipped("fopid")
    assert ran["hash"] == data["realisation"]["hash"] and ran["source"] == "stored"
    assert ran["version"] == rz.DESIGN_VERSION
    assert ran["operators"][1]["c"] == data["realisation"]["operators"][1]["c"]


def test_files_pservo_writes_carry_their_realisation(tmp_path):
    from pservo.controllers import save_controller_file

    params = ControllerParams(type="fopid", kp=2.0, ki=1.5, kd=0.1, lam=0.6, mu=0.8)
    path = tmp_path / "tuned.toml"
    save_controller_file(path, params)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        back = load_controller(str(path))
    assert back.params == params and back.realisation.source == "stored"
    assert back.realisation.operators == design(params).operators


def test_validation_imports_none_of_the_design_code():
    code = (
        "import sys\n"
        "from pservo.controllers.params import ControllerParams\n"
        "ControllerParams.from_dict({'type': 'fopid', 'kp': 1.0, 'ki': 1.0, 'kd': 0.1, 'lam': 0.5, 'mu': 0.5,\n"
        "    'implementation': {'loop_plant': '1/(s*(0.1*s+1))'}}).check()\n"
        "print(sorted(m for m in ('pservo.controllers.redesign', 'pservo.controllers.realise',\n"
        "    'pservo.controllers.sumofpowers', 'pservo.fractional.approx', 'scipy') if m in sys.modules))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"
    # and params.py names none of them, at any level (no import cycle through the design code)
    import ast

    import pservo.controllers.params as params_module

    tree = ast.parse(Path(params_module.__file__).read_text())
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert not {m for m in imported if m and m.startswith("pservo.controllers")}, imported


@pytest.mark.parametrize(
    "line, message",
    [
        ("kp = inf", "controller kp must be a finite number"),
        ("kp = nan", "controller kp must be a finite number"),
        ("kp = 1e13", "controller kp must be in [-1e+12, 1e+12]"),
        ("ts = 1e-6", "sample time ts (s) must be in [1e-05, 0.1]"),
        ("ts = 0.5", "sample time ts (s) must be in [1e-05, 0.1]"),
        ("u_max = -inf", "controller u_max must be a finite number"),
    ],
)
def test_controller_file_numbers_must_be_finite_and_in_range(tmp_path, line, message):
    key = line.split(" = ")[0]
    text = "\n".join(l for l in calibration("laski/fopid-study.toml").read_text().splitlines()
                     if not l.startswith(f"{key} = "))
    path = tmp_path / "c.toml"
    path.write_text(line + "\n" + text)
    with pytest.raises(BadInput, match=r"^controller file .*c\.toml: ") as exc:
        load_controller(str(path))
    assert message in str(exc.value)

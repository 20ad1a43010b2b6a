"""The device factory (open_device) and the rig files' [sim] and [model] sections."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pservo.devices import DEVICE_NAMES, Device, open_device
from pservo.devices.model import ModelDevice
from pservo.devices.sim import SimDevice
from pservo.errors import BadInput
from pservo.paths import calibration

RIG_TEXT = """
[device]
kind = "sim"
[limits]
position_min_m = 0.1
position_max_m = 0.5
[sim]
{sim}
"""


def _rig(tmp_path: Path, sim: str) -> Path:
    path = tmp_path / "rig.toml"
    path.write_text(RIG_TEXT.format(sim=sim))
    return path


def test_sim_is_the_shipped_laski_rig():
    dev = open_device("sim", seed=3)
    assert isinstance(dev, SimDevice) and isinstance(dev, Device)
    assert dev.virtual_clock and dev.kind == "sim"
    assert dev.params.name == "laski" and dev.params.mass_kg == 2.9
    assert dev.rig.limits.position_min_m == 0.05 and dev.rig.limits.position_max_m == 0.55
    assert dev.read().position == pytest.approx(0.3, abs=2e-5)
    d = json.loads(json.dumps(dev.describe()))
    assert d["kind"] == "sim" and d["seed"] == 3 and d["parameter_set"] == "laski"
    assert d["parameters"]["opening_gain"] == 4.2


def test_datasheet_rig_file():
    dev = open_device("sim", calibration("laski/rig-sim-datasheet.toml"), seed=0)
    assert dev.params.name == "datasheet" and dev.params.mass_kg == 0.8 and dev.params.opening_gain == 0.0


def test_sim_section_overrides_and_options(tmp_path):
    dev = open_device("sim", _rig(tmp_path, "mass_kg = 3.5\ninitial_position_m = 0.2\ncold_state = 0"), seed=0)
    assert dev.params.mass_kg == 3.5 and dev.state.x == 0.2 and dev.state.w == 0.0
    assert dev.rig.limits.position_min_m == 0.1


@pytest.mark.parametrize(
    "sim, message",
    [
        ("mass = 3", "unknown sim parameter"),
        ('parameter_set = "festo"', "unknown parameter_set"),
        ("mass_kg = -1", "mass_kg = -1 kg is out of range"),
        ('mass_kg = "heavy"', "must be a number"),
        ("initial_position_m = 0.9", "within the stroke"),
        ("cold_state = 2", "cold_state"),
        ("substep_s = 0.01", "unstable"),
        ("critical_ratio = 0.999", "critical_ratio"),
    ],
)
def test_bad_sim_sections_are_bad_input(tmp_path, sim, message):
    with pytest.raises(BadInput, match=message):
        open_device("sim", _rig(tmp_path, sim), seed=0)


def test_model_device_from_names_files_and_expressions(tmp_path):
    for spec in ("model:H", "model:H_fo", "model:2.325/(s*(0.000725*s^2+0.02704*s+1))", f"model:{calibration('laski/H.toml')}"):
        dev = open_device(spec, seed=1)
        assert isinstance(dev, ModelDevice) and dev.virtual_clock
        assert dev.read().position == 0.3 and dev.quantisation_m is None
        assert dev.rig is not None
    with pytest.raises(BadInput, match="needs a model"):
        open_device("model:", seed=0)
    path = tmp_path / "rig.toml"
    path.write_text('[device]\nkind = "sim"\n[model]\nquantisation_m = 1e-5\ninitial_position_m = 0.25\n')
    dev = open_device("model:H", path, seed=0)
    assert dev.quantisation_m == 1e-5 and dev.initial_position_m == 0.25
    path.write_text('[device]\nkind = "sim"\n[model]\nquantum = 1e-5\n')
    with pytest.raises(BadInput, match="unknown key"):
        open_device("model:H", path, seed=0)


def test_unknown_devices_are_bad_input_naming_the_valid_ones():
    for spec in ("simulator", "Sim", "", "model"):
        with pytest.raises(BadInput) as info:
            open_device(spec)
        for name in DEVICE_NAMES:
            assert name in str(info.value)


def test_missing_rig_file_is_bad_input(tmp_path):
    with pytest.raises(BadInput, match="not found"):
        open_device("sim", tmp_path / "nope.toml")


def test_sim_refuses_a_can_rig(tmp_path):
    path = tmp_path / "can.toml"
    path.write_text('[device]\nkind = "can"\n[valve]\ncentre_v = 5.0\nmin_v = 0.0\nmax_v = 10.0\n'
                    '[limits]\nposition_min_m = 0.05\nposition_max_m = 0.55\nwatchdog_s = 0.05\nmax_error_m = 0.25\n')
    with pytest.raises(BadInput, match="not a simulated one"):
        open_device("sim", path)


def test_unseeded_devices_draw_and_record_a_seed():
    a, b = open_device("sim"), open_device("sim")
    assert isinstance(a.seed, int) and a.seed != b.seed
    assert a.describe()["seed"] == a.seed


def test_realtime_paces_the_virtual_clock():
    import time

    dev = open_device("model:H", seed=0, realtime=True)
    start = time.perf_counter()
    for _ in range(50):
        dev.advance(1e-3)
    assert time.perf_counter() - start >= 0.049 - 1e-3  # never ahead of the wall clock


def test_realtime_sim_is_paced_and_virtual_clock_sim_is_not():
    import time

    dev = open_device("sim", seed=0, realtime=True)
    start = time.perf_counter()
    for _ in range(30):
        dev.advance(1e-3)
    assert time.perf_counter() - start >= 0.029 - 1e-3
    assert dev.read().t == pytest.approx(0.030)


def test_nan_and_out_of_range_commands_are_clamped_by_the_device_base():
    dev = open_device("sim", seed=0)
    assert dev.command(float("nan")) == 5.0
    assert dev.command(12.0) == 10.0 and dev.command(-3.0) == 0.0
    with pytest.raises(BadInput, match="positive time step"):
        dev.advance(-1e-3)


def test_a_closed_loop_model_is_not_a_plant():
    # G(s) maps the set point (m) to the position: the model device refuses it
    with pytest.raises(BadInput, match=r"reference \(m\).*valve volts"):
        open_device("model:G")


@pytest.mark.parametrize("rig_name, set_name", [("laski/rig-sim.toml", "laski"), ("laski/rig-sim-datasheet.toml", "datasheet")])
def test_shipped_rig_files_list_every_parameter_of_their_set(rig_name, set_name):
    from dataclasses import fields

    from pservo.devices.sim.params import DEVICE_KEYS, SimParams
    from pservo.store.rigfile import load_rig

    section = load_rig(calibration(rig_name)).section("sim")
    names = {f.name for f in fields(SimParams)} - {"name"}
    assert set(section) == names | DEVICE_KEYS
    dev = open_device("sim", calibration(rig_name), seed=0)
    assert dev.params.name == set_name and dev.params.overrides() == {}
    assert dev.describe()["overrides"] == {}


def test_overrides_are_recorded(tmp_path):
    dev = open_device("sim", _rig(tmp_path, "mass_kg = 3.5"), seed=0)
    assert dev.describe()["overrides"] == {"mass_kg": 3.5}


@pytest.mark.parametrize("spec", ["sim", "model:H"])
@pytest.mark.parametrize("seed", [-1, 1.5, "7"])
def test_bad_seeds_are_bad_input(spec, seed):
    with pytest.raises(BadInput, match="seed"):
        open_device(spec, seed=seed)


def test_soft_limits_the_sensor_can_never_read_are_refused(tmp_path):
    # -1 m on a 0..0.6 m stroke: that limit could never stop a run (issue 10)
    text = (calibration("laski/rig-sim.toml").read_text()
            .replace("position_min_m = 0.05", "position_min_m = -1.0"))
    rig = tmp_path / "rig.toml"
    rig.write_text(text)
    with pytest.raises(BadInput, match=r"position_min_m = -1 m lies outside the readings of the stroke \(0\.\.0\.6 m\)"):
        open_device("sim", rig)

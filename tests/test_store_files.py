"""Model and rig files: read, check, write; bad files are one-line BadInput."""

import pytest

from pservo.errors import BadInput
from pservo.store.modelfile import Model, load_model_file, resolve_model, save_model_file
from pservo.store.rigfile import load_rig, resolve_rig


def test_shipped_models_are_the_papers():
    h = resolve_model("H").tf
    # H(s) = 2.325 / (s (0.000725 s^2 + 0.02704 s + 1)): at w = 10 rad/s, by hand
    w = 10.0
    expected = 2.325 / (1j * w * (0.000725 * (1j * w) ** 2 + 0.02704 * 1j * w + 1))
    assert h.freqresp([w])[0] == pytest.approx(expected, rel=1e-12)
    hfo = resolve_model("H_fo")
    assert hfo.parameters["q1"] == 1.717
    assert resolve_model("G").fit["fit_percent"] == 93.05


def test_expression_spec_and_round_trip(tmp_path):
    model = resolve_model("1/(s^0.5+1)")
    path = tmp_path / "m.toml"
    save_model_file(path, Model(tf=model.tf, expression=model.expression, fit={"J": 1e-9, "method": "fo"}))
    back = load_model_file(path)
    assert back.tf == model.tf
    assert back.fit["J"] == 1e-9


@pytest.mark.parametrize(
    "text, words",
    [
        ("expression = 3", "no 'expression'"),
        ("expression = '1/(s+'", "column"),
        ("this is not toml", "malformed"),
    ],
)
def test_bad_model_files(tmp_path, text, words):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(BadInput, match=words):
        load_model_file(path)


def test_missing_model_file():
    with pytest.raises(BadInput, match="not found"):
        resolve_model("nowhere/model.toml")


def test_default_sim_rig():
    rig = resolve_rig(None, "sim")
    assert rig.kind == "sim"
    assert rig.valve.centre_v == 5.0
    assert rig.limits.contains(0.1) and rig.limits.contains(0.5)
    assert not rig.limits.contains(0.59)


@pytest.mark.parametrize(
    "text, words",
    [
        ("[device]\nkind = 'usb'", "kind must be"),
        ("[device]\nkind = 'sim'\n[valve]\ncentre_v = 'five'", "must be a number"),
        ("[device]\nkind = 'sim'\n[valve]\ncentre_v = 11.0", "min_v < centre_v < max_v"),
        ("[device]\nkind = 'sim'\n[limits]\nposition_min_m = 0.5\nposition_max_m = 0.1", "position_min_m < position_max_m"),
        ("[device]\nkind = 'sim'\n[limits]\nspeed = 1.0", "unknown key"),
    ],
)
def test_bad_rig_files(tmp_path, text, words):
    path = tmp_path / "rig.toml"
    path.write_text(text)
    with pytest.raises(BadInput, match=words):
        load_rig(path)

"""Protocols: shipped files load, plans have the documented shapes, the DFT
record holds whole periods (checked against the square wave's Fourier series),
and malformed files or options are BadInput."""

import json
import math

import numpy as np
import pytest

from pservo.errors import BadInput
from pservo.protocols import dft_plan, load_protocol, shipped_protocols, step_plan, track_plan, warmup_plan

TS = 1e-3


def test_shipped_protocols():
    assert {"warmup", "identify-step", "identify-dft", "track"} <= set(shipped_protocols())


def test_warmup_moves_are_seeded_random_and_inside_the_usable_range():
    proto = load_protocol("warmup", "warmup")
    a, b, c = warmup_plan(proto, 11), warmup_plan(proto, 11), warmup_plan(proto, 12)
    np.testing.assert_array_equal(a.reference, b.reference)
    assert a.reference.size != c.reference.size or not np.array_equal(a.reference, c.reference)
    moves = a.description["moves"]
    assert len(moves) == 40 and len(a.marks) == 40
    targets = np.array([m["target_m"] for m in moves])
    assert targets.min() >= 0.1 and targets.max() <= 0.5
    assert np.all(np.abs(np.diff(np.r_[a.start_m, targets])) >= 0.05)
    # ramps at 0.5 m/s: never more than speed * ts per sample
    assert np.max(np.abs(np.diff(a.reference))) <= 0.5 * TS * (1 + 1e-9)
    for m in moves:  # each move ends on its target (the dwell)
        assert a.reference[m["stop"] - 1] == m["target_m"]
    assert warmup_plan(proto, 1, moves=3).description["moves_count"] == 3
    with pytest.raises(BadInput, match="--moves"):
        warmup_plan(proto, 1, moves=0)


def test_step_plan_marks_every_step_where_the_reference_changes():
    plan = step_plan(load_protocol(None, "identify-step"))
    changes = np.flatnonzero(np.diff(plan.reference)) + 1
    assert [k for k, code, _ in plan.marks if code == "step"] == list(changes)
    for (k, _, text), (t, a, b) in zip(plan.marks, plan.attrs["steps"]):
        step = json.loads(text)
        assert t == pytest.approx(k * TS)
        assert abs(step["amplitude_m"]) == pytest.approx(0.1) and step["to_m"] == b and step["from_m"] == a
    full = plan.with_approach(0.3)
    shift = full.n - plan.n
    assert full.attrs["steps"][0][0] == pytest.approx(plan.attrs["steps"][0][0] + shift * TS)
    np.testing.assert_array_equal(full.reference[shift:], plan.reference)


def test_dft_record_is_whole_periods_with_only_odd_harmonics():
    plan = dft_plan(load_protocol(None, "identify-dft"), amplitude=0.04, period=0.5, m=3).with_approach(0.31)
    d = plan.attrs["dft"]
    i0, i1 = d["record_samples"]
    n_per, big_m, amp = d["samples_per_period"], d["M"], d["amplitude_m"]
    assert n_per == 500 and big_m == 3 and i1 - i0 == 2 * big_m * n_per
    assert plan.test == (i0, i1)
    x = plan.reference[i0:i1] - d["offset_m"]
    spectrum = np.fft.rfft(x) / x.size
    nonzero = np.flatnonzero(np.abs(spectrum) > 1e-12)
    harmonics = nonzero / (2 * big_m)
    assert np.all(harmonics == np.round(harmonics)) and np.all(harmonics % 2 == 1)
    # single-sided amplitude of the sampled square wave: 4A / (N sin(pi h / N)),
    # which tends to the Fourier series' 4A / (pi h) (derivation in the test notes below)
    for h in (1, 3, 5, 51):
        got = 2 * abs(spectrum[h * 2 * big_m])
        assert got == pytest.approx(4 * amp / (n_per * math.sin(math.pi * h / n_per)), rel=1e-9)
        assert got == pytest.approx(4 * amp / (math.pi * h), rel=(math.pi * h / n_per) ** 2)
    # Notes: one period is A for n < N/2 and -A after; with w = exp(-2 pi i h / N) and
    # h odd (w^(N/2) = -1) its DFT sum is 2A (1 - w^(N/2)) / (1 - w) = 4A / (1 - w), |1 - w| = 2 sin(pi h / N).


@pytest.mark.parametrize("period, message", [(0.0015, "whole number"), (0.003, "even number")])
def test_dft_period_must_be_an_even_number_of_samples(period, message):
    with pytest.raises(BadInput, match=message):
        dft_plan(load_protocol(None, "identify-dft"), period=period)


def test_track_defaults_are_the_papers_durations():
    proto = load_protocol(None, "track")
    for ref, duration in (("sine", 14), ("step", 1.4), ("ramp", 1.4), ("multistep", 14)):
        plan = track_plan(proto, ref)
        assert plan.n == round(duration / TS) + 1 and plan.test == (0, plan.n)
        assert plan.window_s[1] == pytest.approx(duration)
        assert plan.controller == "fopid"


def test_track_signals_and_overrides():
    proto = load_protocol(None, "track")
    sine = track_plan(proto, "sine", amplitude=0.05, offset=0.25, frequency=2.0, duration=1.0, ts=5e-4)
    t = np.arange(sine.n) * 5e-4
    np.testing.assert_allclose(sine.reference, 0.25 + 0.05 * np.sin(2 * math.pi * 2.0 * t), atol=1e-15)
    step = track_plan(proto, "step", amplitude=-0.05, offset=0.3)
    assert step.start_m == 0.3 and np.all(step.reference == 0.25)
    ramp = track_plan(proto, "ramp", amplitude=0.1, offset=0.2, duration=2.0)
    assert ramp.reference[0] == 0.2 and ramp.reference[-1] == pytest.approx(0.3)
    ms = track_plan(proto, "multistep", duration=1.0)
    levels = proto.table("multistep")["levels"]
    assert len(np.unique(np.flatnonzero(np.diff(ms.reference)))) <= len(levels) - 1
    table = proto.table("multistep")
    assert ms.reference[0] == pytest.approx(table["offset_m"] + table["amplitude_m"] * levels[0])
    assert track_plan(proto, "sine", controller="pid").controller == "pid"


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(ref="square"), "unknown reference"),
        (dict(ref="step", frequency=1.0), "does not apply"),
        (dict(ref="sine", duration=-1.0), "out of range .need 0 < duration_s"),
        (dict(ref="sine", frequency=600.0), "above the Nyquist frequency"),
        (dict(ref="sine", amplitude=math.nan), "finite"),
        (dict(ref="sine", ts=0.0), "ts"),
        (dict(ref="sine", ts=1e-4, duration=1e-4), "under two samples"),
    ],
)
def test_track_bad_options(kwargs, message):
    ref = kwargs.pop("ref")
    with pytest.raises(BadInput, match=message):
        track_plan(load_protocol(None, "track"), ref, **kwargs)


@pytest.mark.parametrize(
    "text, message",
    [
        ("kind = 'track'\nts = 0.001\n", "controller"),
        ("kind = 'warmup'\nts = 0.001\ncontroller = '4'\n[approach]\nspeed_m_s = 0.2\nsettle_s = 0.5\n", "this command needs"),
        ("kind = 'track'\nts = 0.001\ncontroller = '4'\n[approach]\nspeed_m_s = 0.2\nsettle_s = 0.5\n[sine]\noffset_m = 0.3\n",
         "missing key"),
        ("kind = 'track'\nts = 0.001\ncontroller = '4'\nspeed = 3\n", "unknown key"),
        ("kind = 'track'\nts = 0.001\ncontroller = '4'\n[approach]\nspeed_m_s = 'fast'\nsettle_s = 0.5\n", "must be a number"),
        ("kind = 'track\n", "malformed"),
        ("ts = 0.001\ncontroller = '4'\n", "missing key kind .this command needs kind = 'track'"),
    ],
)
def test_malformed_protocol_files(tmp_path, text, message):
    path = tmp_path / "p.toml"
    path.write_text(text)
    with pytest.raises(BadInput, match=message):
        load_protocol(path, "track")


def test_unknown_protocol_name_and_missing_file(tmp_path):
    with pytest.raises(BadInput, match="unknown protocol 'nope'"):
        load_protocol("nope", "track")
    with pytest.raises(BadInput, match="not found"):
        load_protocol(tmp_path / "absent.toml", "track")


def test_approach_ramps_then_settles():
    plan = track_plan(load_protocol(None, "track"), "sine")
    full = plan.with_approach(0.2)
    lead = full.n - plan.n
    assert full.phases[0].name == "approach" and full.phases[0].stop == lead
    assert full.reference[0] > 0.2 and np.max(np.abs(np.diff(full.reference[:lead]))) <= 0.2 * TS * (1 + 1e-9)
    settle = round(plan.approach["settle_s"] / TS)
    assert np.all(full.reference[lead - settle : lead] == plan.start_m)
    assert full.description["test_window_samples"] == [lead, full.n]


def test_an_empty_level_list_says_one_number(tmp_path):
    from pservo.paths import protocols_dir

    text = (protocols_dir() / "track.toml").read_text()
    start = text.index("levels = [")
    path = tmp_path / "p.toml"
    path.write_text(text[:start] + "levels = []" + text[text.index("]", start) + 1 :])
    with pytest.raises(BadInput, match=r"levels needs at least 1 number$"):
        track_plan(load_protocol(path, "track"), "multistep")

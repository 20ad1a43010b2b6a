"""The demo in its fast configuration: every stage ran, and its outcomes are the
paper's where they must be (FOPID far better than PID on the sine of the
simulation study, the fits close to the records)."""

import json

import pytest


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    from pservo.runner.demo import run_demo

    out = tmp_path_factory.mktemp("demo")
    stages = []
    result = run_demo(out, seed=11, fast=True, on_stage=lambda i, n, text: stages.append((i, n, text)))
    return out, result, stages


def test_every_stage_ran_and_reported(demo):
    out, result, stages = demo
    assert [i for i, _, _ in stages] == list(range(stages[0][1]))  # progress all the way, in order
    assert not result.failed, result.failed
    assert len(result.runs) == 3 + 8 + 16
    rows = json.loads((out / "report.json").read_text())
    assert all(r["status"] == "complete" for r in rows)
    assert {r["kind"] for r in rows} == {"warmup", "identify-step", "identify-dft", "track"}
    for name in ("tf3", "int", "fo"):
        assert (out / "models" / f"{name}.toml").exists()
    for name in ("pid-tuned", "fopid-tuned"):
        assert (out / "controllers" / f"{name}.toml").exists()
    pngs = list((out / "figures").glob("*.png"))
    assert len(pngs) >= 8 + 2 + 1  # rig track runs, step fit, Bode, ISE map
    assert "winner" in result.summary_markdown and (out / "report.md").exists()


def test_fits_match_the_simulated_rig(demo):
    _, result, _ = demo
    assert result.fits["tf3"].fit_percent > 90
    assert result.fits["fo"].fit_percent > 90
    # The rig's loop gain: H(s) ~ K/s with K near the paper's 2.3 m/s/V (docs/physics.md)
    assert 1.5 < result.fits["int"].parameters["K"] < 3.0


def test_simulation_study_has_the_papers_structure(demo):
    _, result, _ = demo
    for plant in ("H", "H_fo"):
        sine = result.sim_ise[("sine", plant, "pid")] / result.sim_ise[("sine", plant, "fopid")]
        assert 20 < sine < 35  # the paper: 28
        step = result.sim_ise[("step", plant, "pid")] / result.sim_ise[("step", plant, "fopid")]
        assert 0.7 < step < 1.5  # the paper: 1.0
    # the tuned FOPID beats the tuned PID on the rig's sine and ramp
    assert result.rig_ise[("sine", "fopid")] < result.rig_ise[("sine", "pid")]
    assert result.rig_ise[("ramp", "fopid")] < result.rig_ise[("ramp", "pid")]


def test_bring_back_returns_a_stranded_piston_inside_the_limits():
    from pservo.devices import open_device
    from pservo.runner.demo import _bring_back

    dev = open_device("sim", None, 3)
    try:
        dev.command(dev.valve.centre_v + 1.0)  # drive it to the end: outside the 0.55 m soft limit
        for _ in range(1500):
            dev.advance(1e-3)
        assert dev.read().position > 0.55
        _bring_back(dev)
        assert abs(dev.read().position - 0.3) < 0.005  # stick-slip leaves millimetres
        assert dev.last_command_v == dev.valve.centre_v
    finally:
        dev.close()

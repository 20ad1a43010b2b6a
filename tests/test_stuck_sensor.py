"""Stuck (frozen) position sensor: the detector's criterion on synthetic
readings, a freeze under tracking on the sim (in-process) and over CAN (the
QA case: frozen at the sine's turning point), and normal runs that must not
trip it. The bounds are the measured latencies (StuckDetector's docstring)
plus about 10 %."""

from __future__ import annotations

import math

import pytest

import pservo.runner.run as runner_run
from pservo.devices import open_device
from pservo.devices.base import Device, Sample
from pservo.devices.can import Faults
from pservo.errors import BadInput
from pservo.paths import calibration
from pservo.runner import run_identify, run_track, run_warmup
from pservo.runner.safety import STUCK_VS, SafetyMonitor, StuckDetector
from pservo.store.runfile import open_run
from test_can_support import can_rig, no_emulator_threads_left, served, wait_until  # noqa: F401 (fixture)

TS = 1e-3
CENTRE = 5.0
SINE_PEAK_S = 0.5  # the track protocol's sine (0.5 Hz) turns at t = 0.5 s of the test


def feed(detector: StuckDetector, commands, position=0.3):
    """A first reading (a new value: it opens the count), then one more, equal,
    per command (the command in force while it was taken): the index of the
    command at which it trips, or None."""
    detector.update(position, CENTRE)
    for k, volts in enumerate(commands):
        if detector.update(position, volts) is not None:
            return k
    return None


# the criterion -------------------------------------------------------------
@pytest.mark.parametrize("offset", [0.51, -0.51])
def test_trips_when_the_net_command_beyond_the_dead_band_reaches_the_limit(offset):
    det = StuckDetector(CENTRE, TS)
    # (0.51 - 0.01) V x 1 ms = 0.5 mV s per sample: 40 samples, counted 15 samples (the lag) late
    k = feed(det, [CENTRE + offset] * 200)
    assert k is not None and abs(k - (15 + 40 - 1)) <= 1
    assert "stuck sensor" in det.update(0.3, CENTRE + offset)


def test_offsets_within_the_dead_band_never_trip():
    det = StuckDetector(CENTRE, TS)
    assert feed(det, [CENTRE + 0.0099, CENTRE - 0.0099] * 30_000 + [CENTRE + 0.0099] * 60_000) is None
    assert det.peak == 0.0


def test_a_reversing_command_cancels_itself():
    # like the FOPID's kick at a reference step (0 V / 10 V every other sample, 10 ms), here for 2 s
    det = StuckDetector(CENTRE, TS)
    assert feed(det, [0.0, 10.0] * 1000) is None
    assert det.peak <= 0.99 * TS + 1e-12


def test_an_offset_counts_only_up_to_the_cap():
    # 5 V off centre for 15 ms, then centre: counted as 1 V (the opening saturates), 0.0149 V s,
    # what a 1 V pulse of 15 ms counts, which on the sim can leave the piston in place (docstring)
    det = StuckDetector(CENTRE, TS)
    assert feed(det, [10.0] * 15 + [CENTRE] * 1000) is None
    assert det.peak == pytest.approx(0.99 * 0.015)
    # held, it trips after 0.02 / 0.99e-3 = 21 samples, counted 15 late
    det = StuckDetector(CENTRE, TS)
    assert abs(feed(det, [10.0] * 100) - (15 + 21 - 1)) <= 1


def test_a_changing_reading_starts_the_count_again():
    det = StuckDetector(CENTRE, TS)
    for k in range(10_000):  # 1 V off centre, the reading moving one quantum every 30 samples
        assert det.update(0.3 + 1e-5 * (k // 30), CENTRE + 1.0) is None
    assert det.peak == pytest.approx(0.99 * TS * (30 - 1 - 15))
    assert feed(det, [CENTRE + 1.0] * 50, position=0.4) is not None  # frozen from here on


def test_bad_parameters_are_refused():
    for kw in (dict(vs=0.0), dict(deadband_v=-0.1), dict(deadband_v=2.0, cap_v=1.0), dict(lag_s=-1.0)):
        with pytest.raises(ValueError):
            StuckDetector(CENTRE, TS, **kw)


# a frozen sensor under tracking, on the sim ----------------------------------
class FrozenSensor(Device):
    """The sim rig whose position reading freezes at device time ``freeze_s``
    (the piston goes on moving: ``true_x`` records it after every step)."""

    kind = "sim-frozen-sensor"
    virtual_clock = True

    def __init__(self, freeze_s: float, seed: int = 1):
        self.sim = open_device("sim", None, seed)
        super().__init__(self.sim.valve)
        self.rig, self.freeze_s, self.frozen = self.sim.rig, freeze_s, None
        self.true_x = [self.sim.state.x]

    def _read(self):
        s = self.sim.read()
        if s.t >= self.freeze_s - 1e-9:
            if self.frozen is None:
                self.frozen = s.position
            s = Sample(t=s.t, position=self.frozen, p1=s.p1, p2=s.p2)
        return s

    def _write(self, valve_v):
        self.sim.command(valve_v)

    def _advance(self, dt_s):
        self.sim.advance(dt_s)
        self.true_x.append(self.sim.state.x)

    def _close(self):
        self.sim.close()


def sine_test_start_s(runs_dir) -> float:
    """Where the sine's test window starts on the sim (after the approach)."""
    return run_track("sine", "pid", device="sim", duration=0.01, runs_dir=runs_dir, seed=1).summary["test_window_s"][0]


@pytest.mark.parametrize(
    "controller, phase_s, bound_s",
    [
        ("pid", SINE_PEAK_S - 0.011, 0.32),  # the QA case: the turning point (measured 0.291 s)
        ("pid", 0.0, 0.16),  # the fastest part of the sine (0.137 s)
        ("fopid", SINE_PEAK_S - 0.011, 0.17),  # (0.144 s)
        ("fopid", 0.0, 0.06),  # (0.043 s)
    ],
)
def test_frozen_sensor_under_sine_tracking_fails_the_run_in_time(tmp_path, controller, phase_s, bound_s):
    freeze = sine_test_start_s(tmp_path / "probe") + phase_s
    dev = FrozenSensor(freeze)
    result = run_track("sine", controller, device=dev, runs_dir=tmp_path, seed=1)
    assert result.status == "failed" and result.reason.startswith("stuck sensor"), result.reason
    record = open_run(result.path)
    assert record.status == "failed" and record.reason == result.reason
    assert record.events[-1][1] == "stop" and result.reason in record.events[-1][2]
    t, valve = record.signals["t"], record.signals["valve"]
    stopped = t[-1]  # the reading that tripped it: its sample records the centring command
    assert 0.0 < stopped - freeze <= bound_s
    assert valve[-1] == CENTRE and dev.sim.last_command_v == CENTRE
    # the piston did move while the reading stood still: the stop was not a false alarm
    k_freeze = int(round(freeze / TS))
    assert abs(dev.true_x[len(t) - 1] - dev.true_x[k_freeze]) > 5e-3


# normal runs must not trip it ------------------------------------------------
@pytest.fixture
def peaks(monkeypatch):
    """The largest I each run's detector reached (V s), in run order."""
    seen: list[StuckDetector] = []

    class Watched(SafetyMonitor):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            seen.append(self.stuck)

    monkeypatch.setattr(runner_run, "SafetyMonitor", Watched)
    return seen


def _quiet_rig(tmp_path):
    """The shipped sim rig with a noiseless sensor: the reading then stays put
    exactly as long as the piston does (the detector's worst case)."""
    text = calibration("laski/rig-sim.toml").read_text()
    quiet = "\n".join("sensor_noise_m = 0.0" if line.startswith("sensor_noise_m") else line for line in text.splitlines())
    assert "sensor_noise_m = 0.0" in quiet
    path = tmp_path / "rig-sim-quiet.toml"
    path.write_text(quiet)
    return path


@pytest.mark.parametrize("quiet", [False, True], ids=["sensor-noise", "noiseless"])
@pytest.mark.parametrize("controller", ["pid", "fopid"])
def test_tracking_runs_do_not_trip_it(tmp_path, peaks, quiet, controller):
    rig = _quiet_rig(tmp_path) if quiet else None
    for seed in (1, 2):
        dev = open_device("sim", rig, seed)
        with dev:
            for ref in ("sine", "step", "ramp", "multistep"):
                result = run_track(ref, controller, device=dev, runs_dir=tmp_path / "runs", seed=seed)
                assert result.status == "complete", (ref, seed, result.reason)
    # measured peak 0.0065 V s over seeds 1..10: keep a margin of 2 at least
    assert max(d.peak for d in peaks) < STUCK_VS / 2


@pytest.mark.parametrize("quiet", [False, True], ids=["sensor-noise", "noiseless"])
def test_warmup_and_identification_do_not_trip_it(tmp_path, peaks, quiet):
    # the P loops of 4 V/m hold the piston still for up to 1.5 s per level
    rig = _quiet_rig(tmp_path) if quiet else None
    with open_device("sim", rig, 3) as dev:  # cold at first: the friction is highest
        assert run_warmup(device=dev, runs_dir=tmp_path, seed=3).status == "complete"
        for kind in ("step", "dft"):
            result = run_identify(kind, device=dev, runs_dir=tmp_path, seed=3)
            assert result.status == "complete", (kind, result.reason)
    assert max(d.peak for d in peaks) < STUCK_VS / 2


# the QA case over CAN --------------------------------------------------------
def test_stuck_sensor_over_can_at_the_sine_turning_point_fails_the_run_in_time(tmp_path):
    """QA's report: the emulator froze the position 11 ms before the sine's top
    (run time 1.489 s) and the PID drove blind until the divergence bound,
    0.92 s later. Lockstep here, so that the plant's time is the run's."""
    from pservo.devices.sim import SimDevice, params_from_section

    rig = can_rig("dbc", "lockstep", reply_timeout_s=1.0, command_timeout_s=0.5)
    params, options = params_from_section(rig.section("sim"), "test")
    plant = SimDevice(params, 1, rig=rig, **options)
    plant.advance(TS)  # compile the kernel before the paced run; the plant clock is now 1 ms ahead
    freeze = 1.0 + SINE_PEAK_S - 0.011  # 1 s approach (settle) + the phase
    # fault times count from the run's start (the node's NMT start: plant time 1 ms here)
    with served(rig, plant=plant, faults=Faults(stuck_after_s=freeze)) as (emulator, device):
        result = run_track("sine", "pid", device=device, runs_dir=tmp_path, seed=1)
        assert result.status == "failed" and result.reason.startswith("stuck sensor"), result.reason
        record = open_run(result.path)
        assert record.status == "failed" and record.reason == result.reason
        t, position, valve = record.signals["t"], record.signals["position"], record.signals["valve"]
        assert position[-2] == position[int(round(freeze / TS))]  # frozen from there on
        assert 0.0 < t[-1] - freeze <= 0.32  # measured 0.292 s
        assert valve[-1] == CENTRE
        assert wait_until(lambda: emulator.valve_v == pytest.approx(CENTRE, abs=1e-3), 1.0)
        assert math.isfinite(position[-1])


def test_rig_file_sets_the_stuck_thresholds(tmp_path):
    from pservo.store.rigfile import load_rig

    rig = load_rig(calibration("laski/rig-sim-datasheet.toml"))
    assert (rig.limits.stuck_vs, rig.limits.stuck_deadband_v) == (0.08, 0.03)
    monitor = SafetyMonitor(rig.limits, 5.0, 1e-3)
    assert (monitor.stuck.vs, monitor.stuck.deadband_v) == (0.08, 0.03)
    default = load_rig(calibration("laski/rig-sim.toml"))
    assert (SafetyMonitor(default.limits, 5.0, 1e-3).stuck.vs, default.limits.stuck_vs) == (STUCK_VS, STUCK_VS)
    text = calibration("laski/rig-sim.toml").read_text()
    for bad in ("stuck_vs = 0.0", "stuck_deadband_v = 1.5", "stuck_vs = \"x\""):
        path = tmp_path / "rig.toml"
        path.write_text(text.replace("[limits]\n", f"[limits]\n{bad}\n", 1))
        with pytest.raises(BadInput, match="stuck"):
            load_rig(path)

"""The runner against small test doubles (an integrating plant, a P
controller, faulty devices) and against the real sim and model devices.

Closed form: a P loop of gain kp (V/m) around x' = K (U - Uc) is, on the
1 ms grid with the valve held between samples, e_{k+1} = (1 - K kp ts) e_k,
i.e. e(t) = A exp(-t/tau) with tau = 1/(K kp) to O(ts/tau)."""

import math
import os
import signal

import h5py
import numpy as np
import pytest

from pservo.controllers.base import Controller
from pservo.devices.base import Device, Sample
from pservo.errors import BadInput, DeviceError
from pservo.protocols import load_protocol
from pservo.runner import execute_plan, run_identify, run_track, run_warmup
from pservo.store.rigfile import resolve_rig
from pservo.store.runfile import open_run

TS = 1e-3
RIG = resolve_rig(None, "sim")  # soft limits 0.05..0.55 m, watchdog 50 ms, max error 0.25 m


class PController(Controller):
    def __init__(self, kp, ts=TS, limit=5.0):
        self.kp, self.ts, self.u_min, self.u_max = kp, ts, -limit, limit

    def reset(self, measurement=None, output=0.0):
        pass

    def update(self, reference, measurement):
        return min(self.u_max, max(self.u_min, self.kp * (reference - measurement)))

    def describe(self):
        return {"type": "p", "kp": self.kp}


class Integrator(Device):
    """x' = gain (U - Uc) on a virtual clock; faults on request."""

    kind = "test-integrator"
    virtual_clock = True

    def __init__(self, x0=0.25, gain=2.3, fail_at=None, silent_after=None, frozen_after=None):
        super().__init__(RIG.valve)
        self.rig = RIG
        self.x, self.t, self.gain, self.u = x0, 0.0, gain, RIG.valve.centre_v
        self.fail_at, self.silent_after, self.frozen_after = fail_at, silent_after, frozen_after
        self.commands = []

    def _read(self):
        if self.fail_at is not None and self.t >= self.fail_at:
            raise DeviceError("CAN bus went away")
        age = max(0.0, self.t - self.silent_after) if self.silent_after is not None else 0.0
        x = self.x if self.frozen_after is None or self.t < self.frozen_after else self._frozen
        if self.frozen_after is not None and self.t < self.frozen_after:
            self._frozen = self.x
        return Sample(t=self.t, position=x, age=age)

    def _write(self, valve_v):
        self.u = valve_v
        self.commands.append(valve_v)

    def _advance(self, dt):
        self.x += self.gain * (self.u - self.valve.centre_v) * dt
        self.t += dt


def _track(tmp_path, dev, ctrl, ref="step", **kw):
    return run_track(ref, ctrl, device=dev, runs_dir=tmp_path, seed=1, **kw)


def test_step_response_of_p_loop_matches_closed_form(tmp_path):
    dev, kp, gain, amp = Integrator(x0=0.25), 4.0, 2.3, 0.1
    result = _track(tmp_path, dev, PController(kp), amplitude=amp, offset=0.25, duration=1.4)
    assert result.status == "complete" and result.reason == ""
    tau, t_end = 1 / (gain * kp), 1.4
    q = math.exp(-t_end / tau)
    assert result.metrics["ise"] == pytest.approx(amp**2 * tau / 2 * (1 - q * q), rel=0.02)
    assert result.metrics["iae"] == pytest.approx(amp * tau * (1 - q), rel=0.02)
    assert result.metrics["max_abs_error"] == pytest.approx(amp, rel=1e-9)
    rec = open_run(result.path)
    sig = rec.signals
    assert rec.status == "complete" and rec.attrs["controller"] == {"type": "p", "kp": 4.0}
    assert sig["valve"][-1] == RIG.valve.centre_v and dev.u == RIG.valve.centre_v
    # The recorded valve is centre + kp e at every loop sample, clamped to 0..10 V.
    e = sig["reference"][:-1] - sig["position"][:-1]
    np.testing.assert_allclose(sig["valve"][:-1], np.clip(5.0 + kp * e, 0, 10), atol=1e-12)
    np.testing.assert_allclose(np.diff(sig["t"]), TS, rtol=1e-9)
    codes = [c for _, c, _ in rec.events]
    assert codes[0] == "phase" and codes[-1] == "stop"
    assert {"ise", "iae", "itae", "max_abs_error", "lateness_p50", "lateness_p99", "lateness_max", "overruns"} <= set(rec.metrics)


def test_diverging_loop_fails_and_centres(tmp_path):
    dev = Integrator(gain=-2.3)  # wrong valve polarity: positive feedback
    result = _track(tmp_path, dev, PController(4.0), amplitude=0.05, offset=0.25)
    assert result.status == "failed"
    assert "diverging" in result.reason or "soft limits" in result.reason
    rec = open_run(result.path)
    assert rec.status == "failed" and rec.reason == result.reason
    assert rec.signals["valve"][-1] == 5.0 and dev.u == 5.0
    assert rec.events[-1][1] == "stop" and result.reason in rec.events[-1][2]


def test_device_exception_fails_with_reason(tmp_path):
    dev = Integrator(fail_at=1.5)
    result = _track(tmp_path, dev, PController(4.0), amplitude=0.05, offset=0.25)
    assert result.status == "failed" and "DeviceError: CAN bus went away" in result.reason
    rec = open_run(result.path)
    assert rec.signals["valve"][-1] == 5.0 and math.isnan(rec.signals["position"][-1])
    assert dev.commands[-1] == 5.0
    assert rec.signals["t"][-2] == pytest.approx(1.5 - TS, abs=1.5 * TS)


def test_watchdog_stops_a_silent_sensor(tmp_path):
    result = _track(tmp_path, Integrator(silent_after=1.2), PController(4.0), amplitude=0.05, offset=0.25)
    assert result.status == "failed" and "watchdog" in result.reason
    t_last = open_run(result.path).signals["t"][-2]
    assert 1.2 + RIG.limits.watchdog_s - 2 * TS <= t_last <= 1.2 + RIG.limits.watchdog_s + 2 * TS


def test_stuck_sensor_is_detected(tmp_path):
    # frozen at the step: the error stays 0.2 m (< max_error_m), the P loop of 10 V/m commands 2 V
    dev = Integrator(frozen_after=1.0)
    result = _track(tmp_path, dev, PController(10.0), amplitude=0.2, offset=0.25)
    assert result.status == "failed" and "stuck sensor" in result.reason


def test_reference_outside_soft_limits_is_refused_before_moving(tmp_path):
    dev = Integrator()
    with pytest.raises(BadInput, match="soft limits"):
        _track(tmp_path, dev, PController(4.0), ref="sine", amplitude=0.3, offset=0.3)
    with pytest.raises(BadInput, match="jumps by"):
        _track(tmp_path, dev, PController(4.0), ref="step", amplitude=0.26, offset=0.25)
    assert dev.commands == [] and list(tmp_path.iterdir()) == []
    with pytest.raises(BadInput, match="the piston is at"):
        _track(tmp_path, Integrator(x0=0.6), PController(4.0))
    assert list(tmp_path.iterdir()) == []


def _signal_at(sig, times, t_s):
    """A progress callback sending `sig` to this process after t_s of run time, `times` times."""

    def progress(p):
        if p.t_s >= t_s and progress.sent < times:
            progress.sent += 1
            os.kill(os.getpid(), sig)

    progress.sent = 0
    return progress


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_one_signal_aborts_at_the_end_of_the_sample(tmp_path, sig):
    dev = Integrator()
    old = signal.getsignal(sig)
    result = _track(tmp_path, dev, PController(4.0), ref="sine", amplitude=0.05, offset=0.25,
                    progress=_signal_at(sig, 1, 2.0))
    assert signal.getsignal(sig) is old  # handlers restored
    assert result.status == "aborted" and signal.Signals(sig).name in result.reason
    rec = open_run(result.path)
    assert rec.status == "aborted" and rec.attrs["finished"]
    assert rec.signals["valve"][-1] == 5.0 and rec.signals["valve"][-2] != 5.0 and dev.u == 5.0
    assert 2.0 <= rec.signals["t"][-1] <= 2.0 + 0.2 + 2 * TS
    assert math.isfinite(rec.metrics["ise"])


def test_second_interrupt_skips_the_orderly_stop_but_centres(tmp_path):
    dev = Integrator()

    def progress(p):  # two Ctrl-C in a row, the second before the loop can stop
        if p.t_s >= 1.0 and not progress.sent:
            progress.sent = True
            os.kill(os.getpid(), signal.SIGINT)
            os.kill(os.getpid(), signal.SIGINT)

    progress.sent = False
    result = _track(tmp_path, dev, PController(4.0), ref="sine", amplitude=0.05, offset=0.25, progress=progress)
    assert result.status == "aborted" and "orderly stop skipped" in result.reason
    assert dev.u == 5.0 and dev.commands[-1] == 5.0
    with h5py.File(result.path, "r") as h5:
        assert h5.attrs["status"] == "aborted"


def test_warmup_on_sim_shows_friction_settling_and_is_reproducible(tmp_path):
    a = run_warmup("sim", runs_dir=tmp_path / "a", seed=5, moves=6)
    b = run_warmup("sim", runs_dir=tmp_path / "b", seed=5, moves=6)
    c = run_warmup("sim", runs_dir=tmp_path / "c", seed=6, moves=6)
    assert a.status == b.status == "complete"
    errors = a.summary["final_errors_m"]
    assert len(errors) == 6 and max(abs(e) for e in errors) < 0.01  # P loop: mm-level stick-slip errors
    ra, rb, rc = open_run(a.path), open_run(b.path), open_run(c.path)
    for name in ("t", "reference", "position", "valve", "p1", "p2"):
        np.testing.assert_array_equal(ra.signals[name], rb.signals[name])
    assert ra.signals["position"].size != rc.signals["position"].size or not np.array_equal(
        ra.signals["position"], rc.signals["position"])
    assert ra.attrs["final_errors_m"] == errors and ra.attrs["seed"] == 5
    assert ra.signals["valve"][-1] == 5.0


def test_identify_runs_on_sim_record_what_the_fits_need(tmp_path):
    step = run_identify("step", "sim", runs_dir=tmp_path, seed=2)
    dft = run_identify("dft", "sim", runs_dir=tmp_path, seed=2, period=0.5, m=2)
    assert step.status == dft.status == "complete"
    rs, rd = open_run(step.path), open_run(dft.path)
    steps = rs.attrs["steps"]
    assert len(steps) == len(rs.events_with("step")) == 12
    t = rs.signals["t"]
    for t_step, a, b in steps:  # the reference changes exactly at the recorded step time
        k = int(np.flatnonzero(np.isclose(t, t_step))[0])
        assert rs.signals["reference"][k - 1] == a and rs.signals["reference"][k] == b
    d = rd.attrs["dft"]
    i0, i1 = d["record_samples"]
    assert i1 - i0 == 2 * d["M"] * d["samples_per_period"] and rd.signals["t"][i0] == pytest.approx(d["record_window_s"][0])
    assert rd.attrs["test_window_samples"] == [i0, i1]


def test_model_device_track(tmp_path):
    result = run_track("ramp", "4", device="model:H", runs_dir=tmp_path, seed=1)
    assert result.status == "complete"
    # the integrating model under a P loop: ramp following error -> rate / (Kp2 kp) (Kp2 = 2.325 m/s/V)
    ramp = load_protocol(None, "track").table("ramp")
    rate = ramp["amplitude_m"] / ramp["duration_s"]
    e_final = rate / (2.325 * 4.0)
    rec = open_run(result.path)
    e = rec.signals["reference"][:-1] - rec.signals["position"][:-1]
    assert e[-1] == pytest.approx(e_final, rel=0.1)


def test_paced_run_records_lateness(tmp_path):
    result = _track(tmp_path, Integrator(), PController(4.0), ref="step", amplitude=0.05, offset=0.25,
                    duration=0.3, realtime=True)
    rec = open_run(result.path)
    late = rec.signals["lateness"]
    assert np.isnan(late[0]) and np.isnan(late[-1])  # tick 0 runs before the schedule starts; the centring sample
    assert np.isfinite(late[1:-1]).all() and late[1:-1].min() >= 0.0
    assert result.summary["paced"] and math.isfinite(result.metrics["lateness_p99"])


def test_execute_plan_needs_a_rig_for_an_open_device(tmp_path):
    from pservo.protocols import load_protocol, track_plan

    dev = Integrator()
    dev.rig = None
    with pytest.raises(BadInput, match="no rig"):
        execute_plan(track_plan(load_protocol(None, "track"), "sine"), device=dev, runs_dir=tmp_path, controller=PController(4.0))


def test_pacing_does_not_change_a_simulated_run(tmp_path):
    proto = tmp_path / "short.toml"
    proto.write_text(
        'kind = "track"\nts = 0.001\ncontroller = "4"\n[approach]\nspeed_m_s = 0.2\nsettle_s = 0.05\n'
        "[step]\noffset_m = 0.3\namplitude_m = 0.02\nduration_s = 0.3\n"
    )
    runs = [run_track("step", device="sim", runs_dir=tmp_path / str(rt), seed=9, realtime=rt, protocol=proto)
            for rt in (False, True)]
    virtual, paced = (open_run(r.path).signals for r in runs)
    for name in ("t", "reference", "position", "valve", "p1", "p2"):
        np.testing.assert_array_equal(virtual[name], paced[name])
    assert np.isnan(virtual["lateness"]).all() and np.isfinite(paced["lateness"][1:-1]).all()


def test_record_test_window_matches_the_metrics(tmp_path):
    from pservo.analysis.metrics import error_metrics

    result = _track(tmp_path, Integrator(x0=0.3), PController(4.0), ref="sine", amplitude=0.05, offset=0.3, duration=2.0)
    rec = open_run(result.path)
    i0, i1 = rec.test_window
    assert i1 - i0 == 2001 and rec.signals["t"][i0] == pytest.approx(rec.attrs["test_window_s"][0])
    s = rec.signals
    again = error_metrics(s["t"][i0:i1], s["reference"][i0:i1], s["position"][i0:i1])
    assert again["ise"] == pytest.approx(rec.metrics["ise"], rel=1e-12)


def test_non_finite_controller_output_fails_the_run(tmp_path):
    class Broken(PController):
        def update(self, reference, measurement):
            return math.nan if measurement > 0.26 else super().update(reference, measurement)

    dev = Integrator(x0=0.25)
    result = _track(tmp_path, dev, Broken(4.0), amplitude=0.05, offset=0.25)
    assert result.status == "failed" and "not finite" in result.reason and dev.u == 5.0


def test_a_run_whose_file_would_not_fit_is_refused_before_moving(tmp_path, monkeypatch):
    import pservo.store.runfile as runfile

    # 60 s at 1 ms: 61 002 samples of 7 float64 signals, 3.42 MB uncompressed, and the reserve kept ahead
    monkeypatch.setattr(runfile, "free_bytes", lambda folder: 3_000_000)
    dev = Integrator()
    with pytest.raises(BadInput, match=r"needs up to \d+\.\d\d MB \(\d+\.\d\d MB for 6\d{4} samples.* has 3\.00 MB free: refused before moving"):
        _track(tmp_path, dev, PController(4.0), ref="sine", amplitude=0.05, offset=0.25, duration=60.0)
    assert dev.commands == [] and list(tmp_path.iterdir()) == []


class Drifting(Integrator):
    """A load pushes the piston up at drift_m_s, stronger than the loop can hold."""

    def __init__(self, drift_m_s, **kw):
        super().__init__(**kw)
        self.drift = drift_m_s

    def _advance(self, dt):
        super()._advance(dt)
        self.x += self.drift * dt


def test_leaving_the_soft_limits_fails_the_run(tmp_path):
    # reference 0.53 m, limit 0.55 m; a P loop of 0.1 V/m cannot hold a 1 m/s drift: the
    # piston crosses the limit with an error of about 0.02 m, far below max_error_m
    dev = Drifting(1.0, x0=0.53)
    result = _track(tmp_path, dev, PController(0.1), ref="step", amplitude=0.0, offset=0.53)
    assert result.status == "failed" and result.reason.startswith("left the soft limits")
    rec = open_run(result.path)
    assert rec.signals["position"][-2] <= RIG.limits.position_max_m < rec.signals["position"][-1] + 1e-3
    assert rec.signals["valve"][-1] == 5.0


class Unplugged(Integrator):
    """Every command fails from fail_at on (the bus is gone), centring included."""

    def _write(self, valve_v):
        if self.fail_at is not None and self.t >= self.fail_at:
            raise DeviceError("bus-off")
        super()._write(valve_v)

    def _read(self):
        return Sample(t=self.t, position=self.x)


def test_a_device_that_cannot_be_centred_says_so(tmp_path):
    result = _track(tmp_path, Unplugged(fail_at=1.2), PController(4.0), amplitude=0.05, offset=0.25)
    assert result.status == "failed"
    assert "DeviceError: bus-off" in result.reason and "centring the valve failed" in result.reason
    rec = open_run(result.path)
    assert rec.status == "failed" and "centring the valve failed" in rec.reason
    # the last sample records the centring command; the reason says it did not reach the valve
    assert rec.signals["valve"][-1] == 5.0


def test_sample_time_must_match_a_lockstep_device(tmp_path):
    class Lockstep(Integrator):
        lockstep_step_s = 1e-3

    dev = Lockstep()
    with pytest.raises(BadInput, match="lockstep"):
        _track(tmp_path, dev, PController(4.0, ts=2e-3), ref="sine", amplitude=0.05, offset=0.25, ts=2e-3)
    assert dev.commands == [] and list(tmp_path.iterdir()) == []

"""Safety, written once for every device (sim, model, can).

Before anything moves, :func:`check_plan` refuses a plan whose set point
leaves the rig's soft limits, or jumps by more than the divergence bound in
one sample (that would stop the run at once), and :func:`check_start`
refuses to start with the piston outside the limits.

While the run goes, :class:`SafetyMonitor` checks every sample and raises
:class:`SafetyStop` with the reason, which stops the run as ``failed``:

- a non-finite position;
- the sensor watchdog: ``Sample.age`` (time since the sensor last sent a
  new value) above ``watchdog_s``;
- the soft position limits;
- divergence: ``|reference - position| > max_error_m``;
- a stuck sensor (:class:`StuckDetector`): the position bit-identical while
  the valve commands since it last changed add up to more than
  ``STUCK_VS`` volt-seconds beyond a ``STUCK_DEADBAND_V`` dead-band, not
  counting the last ``STUCK_LAG_S`` (a command that large must have moved the
  piston by several sensor quanta, stiction or not).

Valve saturation is not a fault: the command is clamped to the rig's valve
range (by the device) and the loop records saturated stretches as events.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from pservo.devices.base import Sample
from pservo.errors import BadInput
from pservo.store.rigfile import SafetyLimits

#: stuck sensor: trip at this much net valve command (V s, beyond the dead-band) under an unchanged reading
#: (the rig file's [limits] stuck_vs sets it per rig)
STUCK_VS = SafetyLimits.stuck_vs
#: ... not counting this much of each sample's command offset (V): below it the valve's leakage, not its opening, sets the flow
#: ([limits] stuck_deadband_v)
STUCK_DEADBAND_V = SafetyLimits.stuck_deadband_v
#: ... and counting an offset only up to this (V): beyond it the valve's opening, and the flow, grow little
STUCK_CAP_V = 1.0
#: ... nor the commands of the last this long (s): spool, pressure and inertia lag before the piston can show a move
STUCK_LAG_S = 0.015


class SafetyStop(Exception):
    """A safety rule stopped the run; the message is the reason."""


def check_plan(reference: np.ndarray, limits: SafetyLimits, what: str = "the reference") -> None:
    """BadInput if the set point leaves the soft limits, is not finite, or
    jumps by more than ``max_error_m`` between two samples."""
    if not hasattr(reference, "size") or not hasattr(reference, "__getitem__"):
        reference = np.asarray(reference, dtype=float)  # an array, or a runner's JoinedReference (sliced below)
    if reference.size == 0:
        raise BadInput(f"{what} is empty")
    # In blocks (bounded temporaries: a 24 h reference has 86 million samples); a block
    # overlaps the next by one sample, for the jumps between them.
    lo, hi, jump, finite = math.inf, -math.inf, 0.0, True
    step = 1 << 16
    for k0 in range(0, reference.size, step):
        part = np.asarray(reference[k0:k0 + step + 1], dtype=float)
        if not np.isfinite(part).all():
            finite = False
            break
        lo, hi = min(lo, float(part.min())), max(hi, float(part.max()))
        if part.size > 1:
            jump = max(jump, float(np.max(np.abs(np.diff(part)))))
    if not finite:
        raise BadInput(f"{what} is not finite everywhere")
    if lo < limits.position_min_m or hi > limits.position_max_m:
        raise BadInput(
            f"{what} spans {lo:.6g}..{hi:.6g} m, outside the rig's soft limits "
            f"{limits.position_min_m:g}..{limits.position_max_m:g} m by "
            f"{max(limits.position_min_m - lo, hi - limits.position_max_m):.3g} m; refused before moving"
        )
    if reference.size > 1 and jump > limits.max_error_m:
        raise BadInput(
            f"{what} jumps by {jump:.4f} m in one sample, more than the rig's divergence bound "
            f"max_error_m = {limits.max_error_m:g} m; use a smaller amplitude"
        )


def check_start(position_m: float, limits: SafetyLimits) -> None:
    """BadInput if the piston is not inside the soft limits before the run."""
    if not math.isfinite(position_m) or not limits.contains(position_m):
        raise BadInput(
            f"the piston is at {position_m:.4f} m, outside the soft limits "
            f"{limits.position_min_m:g}..{limits.position_max_m:g} m; refused before moving"
        )


class StuckDetector:
    """A frozen position sensor, told apart from a piston held by friction.

    Criterion: over the samples since the reading last changed, the net valve
    command that has had time to act,

        I = | sum of dz(u_k) ts over those samples but the last ``lag_s`` |,
        dz(u) = sign(u) max(0, min(|u|, cap_v) - deadband_v),
        u_k = command in force while reading k was taken - centre (V),

    reaches ``vs`` (V s). Physics: under friction the piston stays put only
    while the chamber pressures swing from holding it one way to breaking it
    away the other; the air for that swing comes through the valve, about in
    proportion to the net opening over time. Hence signed (a reversing
    command undoes its own pressure change, as the FOPID's bang-bang kick at a
    reference step does); the dead-band leaves out offsets whose flow is
    mostly the valve's leakage (leak conductance 1.5e-10 m^3/(s Pa) equals the
    laski opening's at 6.5 mV); the cap, offsets where the opening saturates
    (tanh(4.2 s): 69 % open at 1 V, so the next 4 V add under half of what the
    first volt does); the lag, the time a command needs to show as motion
    (spool at 100 Hz, pressure build, acceleration). Once it breaks away the
    piston moves at about 2.3 m/s per volt (H(s), calibrations/laski/H.toml):
    the first sensor quanta take well under a millisecond.

    Measured on the simulator (laski set, calibrations/laski/rig-sim.toml, its
    10 um quantum, noise off so that the reading stays put as long as the
    piston does; the scripts are not shipped). The worst stuck state: at
    mid-stroke or 6 mm inside either soft limit, friction at its cold and
    dwell maximum (30 N x 1.5 x 1.2 = 54 N), chamber pressures holding the
    piston at 99.9 % of that breakaway the other way, mean pressure 15..85 %
    of the supply range, spool at rest. From there a constant offset U moves
    the reading by 3 quanta (30 um; 2 quanta within 1 ms of that) after t,
    while this detector counts I:

        U (V)        0.01  0.02  0.05  0.1   0.2   0.5   1     2     5
        t (ms)       1958  665   267   136   71    33    21    16    15
        U t (V s)    .020  .013  .013  .014  .014  .017  .021  .032  .075
        I (V s)      0     .0065 .0100 .0106 .0103 .0073 .0040 0     0

    From rest at the equilibrium pressures even 3 mV moves it within 2.5 s.
    Pulses of 1..5 V for 5..30 ms, then centre: where the piston stayed put,
    I reached at most 0.015 V s (1 V for 15 ms). So a working sensor shows no
    change for at most 0.011 V s of steady command: ``vs`` = 0.02 V s is 1.9
    times that. In closed loop (warmup, identify step and dft, track sine,
    step, ramp and multistep with pid and fopid; seeds 1..10; on one rig in
    that order and each on a fresh cold rig) I peaked at 0.0045 V s with the
    sim's 3 um noise and at 0.0065 V s without noise or with the readings
    re-quantised to the CAN layouts' 12 and 18.75 um counts: 3.1 times below
    ``vs``. Not covered: the ``datasheet`` set (rig-sim-datasheet.toml, a
    linear opening: 4.2 times less flow near centre) peaks at 0.015 V s in
    closed loop with its noise, but needs up to 0.055 V s from its worst
    stuck state and does not move at 0.02 V within 5 s: a rig like it whose sensor never
    flickers needs a 0.03 V dead-band (its worst state then counts 0.045 V s)
    and ``vs`` = 0.08 V s.

    Detection on the laski sim, the sensor frozen under ``track`` at any time
    of the first 2 s of the test (seeds 1..3): sine with pid stopped after
    0.10 s (median; 0.29 s when frozen at the sine's turning point, where the
    loop's command grows slowest: the QA case, where the divergence bound
    stopped it only after 0.92 s), with fopid 0.05 s (0.14 s); ramp 0.11 s
    (pid), 0.05 s (fopid). The piston has then moved unobserved by about
    2.3 m/(V s) x (I less what friction took): up to 55 mm on the sine and
    the ramp, 90 mm when frozen in a step's slow final approach.
    """

    def __init__(self, centre_v: float, ts_s: float, vs: float = STUCK_VS, deadband_v: float = STUCK_DEADBAND_V,
                 cap_v: float = STUCK_CAP_V, lag_s: float = STUCK_LAG_S):
        if not (vs > 0 and 0 <= deadband_v < cap_v and lag_s >= 0 and ts_s > 0):
            raise ValueError("stuck detector: need vs > 0, 0 <= deadband_v < cap_v, lag_s >= 0, ts_s > 0")
        self.centre_v, self.ts, self.vs = float(centre_v), float(ts_s), float(vs)
        self.deadband_v, self.cap_v = float(deadband_v), float(cap_v)
        self.lag_samples = int(round(lag_s / ts_s))
        self._last = math.nan
        self._pending: deque[float] = deque()  # the last lag_samples contributions, not counted yet
        self._sum = 0.0  # V s counted since the reading last changed
        self.samples = 0  # readings equal to the one before, in a row
        self.peak = 0.0  #: the largest I so far (V s): the margin a run kept

    def update(self, position_m: float, last_valve_v: float) -> str | None:
        """One reading and the command in force while it was taken (absolute V):
        the reason text if the sensor is stuck, else None."""
        if position_m != self._last:
            self._last = position_m
            if self.samples:
                self._pending.clear()
                self._sum = 0.0
                self.samples = 0
            return None
        self.samples += 1
        u = last_valve_v - self.centre_v
        excess = min(abs(u), self.cap_v) - self.deadband_v
        self._pending.append(math.copysign(excess * self.ts, u) if excess > 0 else 0.0)
        if len(self._pending) > self.lag_samples:
            self._sum += self._pending.popleft()
        if abs(self._sum) > self.peak:
            self.peak = abs(self._sum)
        if abs(self._sum) >= self.vs:
            return (
                f"stuck sensor: position {position_m:.5f} m unchanged for {self.samples} samples "
                f"({self.samples * self.ts:.3f} s) while the valve commanded {self._sum:+.4f} V s net beyond "
                f"{self.deadband_v:g} V off centre (limit {self.vs:g} V s): the piston must have moved"
            )
        return None


class SafetyMonitor:
    """Per-sample checks (module docstring); :meth:`check` raises SafetyStop."""

    def __init__(self, limits: SafetyLimits, centre_v: float, ts_s: float, *, stuck_vs: float | None = None,
                 stuck_deadband_v: float | None = None, stuck_cap_v: float = STUCK_CAP_V,
                 stuck_lag_s: float = STUCK_LAG_S):
        """``stuck_vs`` / ``stuck_deadband_v``: None = the rig's (``limits``)."""
        self.limits = limits
        self.centre_v = float(centre_v)
        vs = limits.stuck_vs if stuck_vs is None else stuck_vs
        deadband = limits.stuck_deadband_v if stuck_deadband_v is None else stuck_deadband_v
        self.stuck = StuckDetector(centre_v, ts_s, vs, deadband, stuck_cap_v, stuck_lag_s)

    def check(self, sample: Sample, reference_m: float, last_valve_v: float) -> None:
        """Check one reading; ``last_valve_v`` the command in force while it was taken (absolute V)."""
        self.check_values(sample.position, sample.age, reference_m)
        stuck = self.stuck.update(sample.position, last_valve_v)
        if stuck is not None:
            raise SafetyStop(stuck)

    def check_values(self, x: float, age: float, reference_m: float) -> None:
        """The checks of one reading but the stuck sensor's (position ``x`` m, its
        ``age`` s): non-finite, watchdog, soft limits, divergence, in that order.
        The loop calls it only when its shortcut for "all fine" does not hold."""
        lim = self.limits
        if not math.isfinite(x):
            raise SafetyStop(f"the sensor gave a non-finite position ({x!r})")
        if age > lim.watchdog_s:
            raise SafetyStop(f"sensor watchdog: no new position for {age * 1e3:.1f} ms (limit {lim.watchdog_s * 1e3:g} ms)")
        if not lim.position_min_m <= x <= lim.position_max_m:
            raise SafetyStop(
                f"left the soft limits: position {x:.4f} m outside {lim.position_min_m:g}..{lim.position_max_m:g} m"
            )
        error = reference_m - x
        if abs(error) > lim.max_error_m:
            raise SafetyStop(f"diverging loop: |reference - position| = {abs(error):.4f} m > max_error_m = {lim.max_error_m:g} m")

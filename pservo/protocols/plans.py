"""Protocols -> plans: the reference of every sample, phases, planned events.

A :class:`Plan` is pure data: the set point of each sample k (t_k = k ts),
named phases (sample ranges), the test window the metrics are taken over,
events to record at given samples, and the JSON description and extra
attributes for the run file. Nothing here touches a device (docs/CONTRACTS.md: a
protocol can be tested without one).

A builder returns the plan of the test itself, starting at sample 0 from
``start_m`` (where the piston must be when it begins). The runner, once it
has read where the piston is, calls :meth:`Plan.with_approach` to prepend a
ramp to ``start_m`` and a settling hold (not part of the test window).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace

import numpy as np

from pservo.errors import BadInput
from pservo.protocols import signals
from pservo.protocols.files import APPROACH_FIELDS, FIELDS, MAX_DURATION_S, ProtocolFile, check_ts

#: the most samples a protocol may generate up front (its reference, float64):
#: 2 GiB, 268 435 456 samples (24 h at 1 ms is 86.4 million, 0.64 GiB)
MAX_REFERENCE_SAMPLES = 2**28


def check_size(n: int, what: str, ts: float, *, max_s: float | None = MAX_DURATION_S) -> int:
    """BadInput, with the numbers, if a reference of ``n`` samples of ``ts`` would be
    larger than :data:`MAX_REFERENCE_SAMPLES` or last longer than ``max_s`` (default
    24 h, the longest test); computed before anything is generated."""
    if n > MAX_REFERENCE_SAMPLES:
        raise BadInput(
            f"{what} would generate {n:,} samples ({n * 8 / 2**30:.3g} GiB of float64 for the reference alone, "
            f"{n * ts:.6g} s at ts = {ts:g} s), more than the {MAX_REFERENCE_SAMPLES:,} samples "
            f"({MAX_REFERENCE_SAMPLES * 8 / 2**30:g} GiB) a run may hold: shorten it or use a longer sample time"
        )
    if max_s is not None and n * ts > max_s * (1 + 1e-12) + ts:
        raise BadInput(f"{what} would last {n * ts:.6g} s ({n:,} samples of {ts:g} s), longer than the "
                       f"{max_s:g} s ({max_s / 3600:g} h) a test may last: shorten it")
    return n


def _take(kind: str, table_name: str, table: dict, key: str, where: str, option: str | None = None):
    """``table[key]`` checked by the protocol field (unit, range); ``option`` names the
    command-line option it came from, if it did."""
    return FIELDS[kind][table_name][key].check(table.get(key), key, option or where)

#: the references of ``track``
TRACK_REFS = ("sine", "step", "ramp", "multistep")


@dataclass(frozen=True)
class Phase:
    name: str
    start: int  #: first sample
    stop: int  #: one past the last sample


@dataclass
class Plan:
    kind: str  #: run kind (warmup, identify-step, identify-dft, track)
    ts: float  #: sample time (s)
    controller: str  #: controller spec
    reference: np.ndarray  #: set point of every sample (m)
    start_m: float  #: where the piston must be before sample 0 of the test (m)
    phases: list[Phase]
    test: tuple[int, int]  #: test window, samples [start, stop)
    marks: list[tuple[int, str, str]] = field(default_factory=list)  #: (sample, code, text) events
    description: dict = field(default_factory=dict)  #: the run file's ``protocol`` JSON
    attrs: dict = field(default_factory=dict)  #: extra root attributes of the run file
    approach: dict = field(default_factory=dict)  #: speed_m_s, settle_s

    @property
    def n(self) -> int:
        return int(self.reference.size)

    @property
    def duration_s(self) -> float:
        return self.n * self.ts

    @property
    def window_s(self) -> tuple[float, float]:
        """The test window in run time (s), both ends included: t of its first and last sample."""
        i0, i1 = self.test
        return (i0 * self.ts, (i1 - 1) * self.ts)

    def phase_at(self, k: int) -> str:
        for phase in self.phases:
            if phase.start <= k < phase.stop:
                return phase.name
        return self.phases[-1].name if self.phases else ""

    def with_approach(self, position_m: float) -> Plan:
        """This plan after a ramp from ``position_m`` to :attr:`start_m` at the
        approach speed and a hold of ``settle_s`` there; every index shifted."""
        speed = APPROACH_FIELDS["speed_m_s"].check(self.approach["speed_m_s"], "speed_m_s", "[approach]")
        settle = APPROACH_FIELDS["settle_s"].check(self.approach["settle_s"], "settle_s", "[approach]")
        distance = abs(float(position_m) - self.start_m)
        if not np.isfinite(distance):
            raise BadInput(f"the approach from {position_m!r} m is not finite")
        n_ramp = int(min(distance / (speed * self.ts), 2.0 * MAX_REFERENCE_SAMPLES)) + 1
        n_hold = signals.whole_samples(settle, self.ts, "settle_s")
        check_size(n_ramp + n_hold + self.n, f"the {self.kind} run with its approach", self.ts, max_s=None)
        ramp = signals.ramp_between(float(position_m), self.start_m, speed, self.ts)
        hold = signals.constant(n_hold, self.start_m)
        lead = np.concatenate([ramp, hold])
        shift = lead.size
        phases = [Phase("approach", 0, shift)] if shift else []
        phases += [Phase(p.name, p.start + shift, p.stop + shift) for p in self.phases]
        marks = [(k + shift, code, text) for k, code, text in self.marks]
        i0, i1 = self.test[0] + shift, self.test[1] + shift
        plan = replace(self, reference=np.concatenate([lead, self.reference]), phases=phases, marks=marks, test=(i0, i1))
        plan.description = _shift_description(self.description, shift, position_m, plan)
        plan.attrs = _shift_attrs(self.attrs, shift, self.ts, plan)
        return plan


def _window_json(plan: Plan) -> dict:
    t0, t1 = plan.window_s
    return {"test_window_s": [t0, t1], "test_window_samples": [plan.test[0], plan.test[1]]}


def _shift_description(desc: dict, shift: int, position_m: float, plan: Plan) -> dict:
    out = json.loads(json.dumps(desc))
    out["approach"] = dict(plan.approach, from_m=float(position_m), to_m=plan.start_m, samples=shift)
    out.update(_window_json(plan))
    out["phases"] = [[p.name, p.start, p.stop] for p in plan.phases]
    if "moves" in out:
        out["moves"] = [dict(m, start=m["start"] + shift, stop=m["stop"] + shift) for m in out["moves"]]
    return out


def _shift_attrs(attrs: dict, shift: int, ts: float, plan: Plan) -> dict:
    out = json.loads(json.dumps(attrs))
    out.update(_window_json(plan))
    if "steps" in out:
        out["steps"] = [[t + shift * ts, a, b] for t, a, b in out["steps"]]
    if "dft" in out:
        d = out["dft"]
        d["record_samples"] = [d["record_samples"][0] + shift, d["record_samples"][1] + shift]
        d["record_window_s"] = [d["record_samples"][0] * ts, (d["record_samples"][1] - 1) * ts]
    return out


def _base(proto: ProtocolFile, ts: float | None, controller: str | None) -> tuple[float, str, dict, dict]:
    ts = check_ts(ts, "--ts") if ts is not None else proto.ts
    controller = controller if controller is not None else proto.controller
    if not isinstance(controller, str) or not controller.strip():
        raise BadInput(f"controller must be a controller spec, not {controller!r}")
    approach = {k: float(v) for k, v in proto.table("approach").items()}
    desc = {"name": proto.name, "file": str(proto.path), "kind": proto.kind, "ts": ts, "controller": controller}
    return ts, controller, approach, desc


# warm-up -------------------------------------------------------------------
def warmup_plan(proto: ProtocolFile, seed: int, *, moves: int | None = None, ts: float | None = None) -> Plan:
    """Moves to random targets (uniform in ``range_m``, at least
    ``min_distance_m`` from the previous, seeded by ``seed``): the set point
    ramps to each at ``speed_m_s`` and dwells a random time in ``dwell_s``.
    The piston is brought to target 0 first; moves 1..N follow."""
    ts, controller, approach, desc = _base(proto, ts, None)
    where = f"protocol file {proto.path} [moves]"
    table = proto.table("moves")
    table = dict(table)
    if moves is not None:
        table["count"] = moves
    count = _take("warmup", "moves", table, "count", where, "--moves" if moves is not None else None)
    lo, hi = _take("warmup", "moves", table, "range_m", where)
    if not lo < hi:
        raise BadInput(f"{where}: range_m needs low < high")
    min_dist = _take("warmup", "moves", table, "min_distance_m", where)
    if min_dist >= (hi - lo) / 2:
        raise BadInput(f"{where}: min_distance_m must be less than half of range_m")
    speed = _take("warmup", "moves", table, "speed_m_s", where)
    d_lo, d_hi = _take("warmup", "moves", table, "dwell_s", where)
    if not 0 < d_lo <= d_hi:
        raise BadInput(f"{where}: dwell_s needs 0 < low <= high")
    # the most samples the moves can take: every ramp across the whole range, every dwell the longest
    per_move = int((hi - lo) / (speed * ts)) + 2 + signals.whole_samples(d_hi, ts, "dwell")
    check_size(count * per_move, f"the warm-up ({count} moves of up to {per_move * ts:.6g} s)", ts)

    rng = np.random.default_rng(seed)
    targets = [float(rng.uniform(lo, hi))]
    while len(targets) < count + 1:
        candidate = float(rng.uniform(lo, hi))
        if abs(candidate - targets[-1]) >= min_dist:
            targets.append(candidate)
    parts, move_list, marks = [], [], []
    k = 0
    for j in range(1, count + 1):
        ramp = signals.ramp_between(targets[j - 1], targets[j], speed, ts)
        dwell = signals.constant(max(1, signals.whole_samples(float(rng.uniform(d_lo, d_hi)), ts, "dwell")), targets[j])
        move_list.append({"index": j, "from_m": targets[j - 1], "target_m": targets[j], "start": k, "stop": k + ramp.size + dwell.size})
        marks.append((k, "move", json.dumps({"index": j, "from_m": targets[j - 1], "target_m": targets[j]})))
        parts += [ramp, dwell]
        k += ramp.size + dwell.size
    reference = np.concatenate(parts)
    desc.update(moves_count=count, range_m=[lo, hi], min_distance_m=min_dist, speed_m_s=speed,
                dwell_s=[d_lo, d_hi], seed=seed, first_target_m=targets[0], moves=move_list)
    return Plan("warmup", ts, controller, reference, targets[0], [Phase("moves", 0, k)], (0, k), marks, desc,
                {}, approach)


# step identification -------------------------------------------------------
def step_plan(proto: ProtocolFile, *, ts: float | None = None) -> Plan:
    """Point-to-point steps: the set point holds each of ``levels_m`` for
    ``hold_s``; every change of level is a step (an event ``step``)."""
    ts, controller, approach, desc = _base(proto, ts, None)
    where = f"protocol file {proto.path} [steps]"
    table = proto.table("steps")
    levels = _take("identify-step", "steps", table, "levels_m", where)
    hold = _take("identify-step", "steps", table, "hold_s", where)
    h = max(1, signals.whole_samples(hold, ts, "hold_s"))
    check_size(len(levels) * h, f"identify step ({len(levels)} levels of {h * ts:g} s)", ts)
    reference = np.repeat(np.asarray(levels), h)
    steps, marks = [], []
    for j in range(1, len(levels)):
        if levels[j] == levels[j - 1]:
            continue
        steps.append([j * h * ts, levels[j - 1], levels[j]])
        text = json.dumps({"from_m": levels[j - 1], "to_m": levels[j], "amplitude_m": levels[j] - levels[j - 1]})
        marks.append((j * h, "step", text))
    desc.update(levels_m=levels, hold_s=h * ts)
    n = reference.size
    return Plan("identify-step", ts, controller, reference, levels[0], [Phase("steps", 0, n)], (0, n), marks, desc,
                {"steps": steps}, approach)


# frequency identification --------------------------------------------------
def dft_plan(proto: ProtocolFile, *, ts: float | None = None, amplitude: float | None = None,
             period: float | None = None, m: int | None = None) -> Plan:
    """A square wave of ``period_s`` (an even whole number of samples) about
    ``offset_m``: ``settle_periods`` periods not analysed, then 2M periods,
    the record window, on sample-exact edges."""
    ts, controller, approach, desc = _base(proto, ts, None)
    where = f"protocol file {proto.path} [square]"
    table = dict(proto.table("square"))
    options = {}
    for key, value, opt in (("amplitude_m", amplitude, "--amplitude"), ("period_s", period, "--period"), ("M", m, "--m")):
        if value is not None:
            table[key] = value
            options[key] = opt
    values = {key: _take("identify-dft", "square", table, key, where, options.get(key))
              for key in ("offset_m", "amplitude_m", "period_s", "settle_periods", "M")}
    offset, amp, per = values["offset_m"], values["amplitude_m"], values["period_s"]
    settle, big_m = values["settle_periods"], values["M"]
    n_per = signals.whole_samples(per, ts, "period_s", exact=True)
    if n_per < 4 or n_per % 2:
        raise BadInput(f"the square-wave period {per} s is {n_per} samples of {ts} s: it must be an even number >= 4")
    n = check_size((settle + 2 * big_m) * n_per,
                   f"identify dft ({settle} + 2 x {big_m} periods of {n_per} samples)", ts)
    reference = signals.square(n, offset, amp, n_per)
    i0 = settle * n_per
    phases = ([Phase("settle", 0, i0)] if i0 else []) + [Phase("record", i0, n)]
    marks = [(i0, "record", json.dumps({"periods": 2 * big_m, "samples_per_period": n_per}))]
    dft = {"offset_m": offset, "amplitude_m": amp, "period_s": n_per * ts, "samples_per_period": n_per,
           "M": big_m, "record_periods": 2 * big_m, "settle_periods": settle,
           "record_samples": [i0, n], "record_window_s": [i0 * ts, (n - 1) * ts]}
    desc.update({k: v for k, v in dft.items() if not k.startswith("record_")})
    return Plan("identify-dft", ts, controller, reference, offset + amp, phases, (i0, n), marks, desc,
                {"dft": dft}, approach)


# tracking ------------------------------------------------------------------
def track_plan(proto: ProtocolFile, ref: str, *, controller: str | None = None, amplitude: float | None = None,
               offset: float | None = None, frequency: float | None = None, duration: float | None = None,
               ts: float | None = None) -> Plan:
    """The tracking test ``ref`` (sine, step, ramp, multistep) of
    ``duration_s`` (samples t_k = k ts for k = 0..duration/ts, both ends
    included); the options override the protocol file's table."""
    if ref not in TRACK_REFS:
        raise BadInput(f"unknown reference {ref!r}; expected one of {', '.join(TRACK_REFS)}")
    ts, controller, approach, desc = _base(proto, ts, controller)
    table = proto.table(ref)
    if not table:
        raise BadInput(f"protocol file {proto.path} has no [{ref}] table")
    table = dict(table)
    for key, value in (("amplitude_m", amplitude), ("offset_m", offset), ("frequency_hz", frequency), ("duration_s", duration)):
        if value is not None:
            if key not in table:
                raise BadInput(f"--{key.split('_')[0]} does not apply to the {ref} reference")
            table[key] = value
    where = f"track {ref}"
    off = _take("track", ref, table, "offset_m", where, "--offset" if offset is not None else None)
    amp = _take("track", ref, table, "amplitude_m", where, "--amplitude" if amplitude is not None else None)
    dur = _take("track", ref, table, "duration_s", where, "--duration" if duration is not None else None)
    n = signals.whole_samples(dur, ts, "duration_s") + 1
    if n < 3:
        raise BadInput(f"{where}: duration {dur} s is under two samples of {ts} s")
    check_size(n, f"track {ref} ({dur:g} s at ts = {ts:g} s)", ts)
    params = {"ref": ref, "offset_m": off, "amplitude_m": amp, "duration_s": dur}
    start = off
    if ref == "sine":
        freq = _take("track", ref, table, "frequency_hz", where, "--frequency" if frequency is not None else None)
        if freq > 0.5 / ts:
            raise BadInput(f"{where}: frequency_hz = {freq:g} Hz is above the Nyquist frequency 0.5/ts = {0.5 / ts:g} Hz")
        params["frequency_hz"] = freq
        reference = signals.sine(n, ts, off, amp, freq)
    elif ref == "step":
        reference = signals.step(n, off, amp)
    elif ref == "ramp":
        reference = signals.ramp(n, ts, off, amp, dur)
    else:
        levels = _take("track", ref, table, "levels", where)
        params["levels"] = levels
        reference = signals.multistep(n, off, amp, levels)
        start = float(reference[0])
    desc.update(params)
    return Plan("track", ts, controller, reference, start, [Phase(ref, 0, n)], (0, n), [], desc,
                {"ref": ref}, approach)

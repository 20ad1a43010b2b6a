"""Clocks of the loop: a virtual clock (as fast as it computes) and a
deadline clock that paces the loop against the wall clock.

Deadline scheduling (absolute deadlines d_k = t_0 + k ts on
``time.perf_counter``, never "sleep ts after the work", so that errors do
not accumulate): sleep until ``spin_s`` before the deadline, then spin on
the counter for the rest, because ``time.sleep`` on Linux overshoots by
50..100 us (timer slack plus wake-up latency) while a spin ends within the
counter's resolution (well under 1 us). See e.g. the PREEMPT_RT "cyclictest"
measurement loop, which uses absolute deadlines (clock_nanosleep with
TIMER_ABSTIME) for the same reason.

The loop runs tick 0 unpaced and calls :meth:`DeadlineClock.start` after it,
so first-time costs are not counted. ``wait(k)`` returns the tick's lateness: its start minus its deadline (s).
A tick later than the next deadline (lateness >= ts) is an overrun; the
loop then runs the late ticks back to back, so sample k always belongs to
the deadline t_0 + k ts.

The spin margin is what a wake-up may overshoot and still be on time. Measured
on this 2-core VM, ``time.sleep(0.8 ms)`` overshoots by p50 ~75..110 us, p99
~210..270 us, with both SCHED_OTHER and SCHED_FIFO: a 200 us margin made 1..3 %
of the ticks late by itself, so it is 400 us. :func:`low_timer_slack` takes
the 50 us default timer slack off a SCHED_OTHER thread's sleeps (the kernel
already ignores it for real-time threads).
"""

from __future__ import annotations

import ctypes
import math
import sys
import time
from contextlib import contextmanager

_PR_SET_TIMERSLACK, _PR_GET_TIMERSLACK = 29, 30


@contextmanager
def low_timer_slack(slack_ns: int = 1):
    """The calling thread's timer slack at ``slack_ns`` for the block (Linux;
    elsewhere, or if refused, nothing happens), then back to what it was."""
    prctl, previous = None, None
    if sys.platform.startswith("linux"):
        try:
            prctl = ctypes.CDLL(None, use_errno=True).prctl
            previous = prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0)
            if previous <= 0 or prctl(_PR_SET_TIMERSLACK, int(slack_ns), 0, 0, 0) != 0:
                prctl = None
        except (OSError, AttributeError):
            prctl = None
    try:
        yield
    finally:
        if prctl is not None:
            prctl(_PR_SET_TIMERSLACK, previous, 0, 0, 0)


class VirtualClock:
    """No pacing: the device's virtual clock advances ts per tick. Lateness is NaN."""

    paced = False

    def start(self, delay_s: float = 0.0) -> None:
        pass

    def wait(self, k: int) -> float:
        return math.nan


class DeadlineClock:
    """Wall-clock pacing with absolute deadlines (see the module docstring)."""

    paced = True

    def __init__(self, ts_s: float, spin_s: float = 400e-6):
        self.ts = float(ts_s)
        self.spin = float(spin_s)
        self._t0 = 0.0

    def start(self, delay_s: float = 0.0) -> None:
        """Anchor the schedule: deadline k is ``now + delay_s + k ts`` (tick 0 is the one just done)."""
        self._t0 = time.perf_counter() + delay_s

    def wait(self, k: int) -> float:
        deadline = self._t0 + k * self.ts
        now = time.perf_counter()
        remaining = deadline - now - self.spin
        if remaining > 0:
            time.sleep(remaining)
        now = time.perf_counter()
        while now < deadline:
            now = time.perf_counter()
        return now - deadline

"""Digital redesign: match a controller's sampled loop to its ideal continuous loop.

A discrete controller that matches C(jw) closely still does not give the loop
that C(s) gives: the hold between samples adds the lag of half a sample,
e^{-jw ts/2}. With the paper's C_FO(s) on H_FO at ts = 1 ms that lag costs
1.4 deg of phase margin at the crossover (about 50 rad/s) and the sampled unit
step overshoots the ideal one by up to 0.0203 (bench/controller.py).

When a controller names the plant it was designed for (``[implementation]
loop_plant``, a transfer-function expression), its implementation is trimmed
by one gain factor g: the g that minimises the integral of the squared gap
between the sampled loop's unit-step response and the ideal continuous loop's
over [0, ``loop_t_end``], subject to the implementation staying within
``loop_tolerance_db`` of |C(jw)| on the design band [w_low, w_high] (fit error
included; the phase is not changed). A trimmed controller is a different
*implementation* of the same C(s): the file's gains stay as they are, and
``describe()`` reports the trim and both gaps.

Measured at ts = 1 ms (the paper's FOPID on H_FO, bench/controller.py): the
least-squares g is 0.970 (-0.26 dB, gap 0.0117), outside the default
tolerance of 0.05 dB (the fit itself is 0.008 dB off), so the trim takes the
tolerance's edge, g = 0.9951 (-0.042 dB): the gap falls from 0.0203 to 0.0182
(L2 from 3.49e-3 to 3.15e-3), the magnitude error is 0.050 dB and the phase
error stays 0.19 deg. At 0.5 ms: -0.041 dB, 0.0102 -> 0.0082. At 2 ms the fit
alone is more than 0.05 dB off: no room, no trim (``trim_range_db`` says so).
The trim offsets the hold, not the discretisation, for one plant: it is worth
it only against the plant the controller runs on.

Refused (BadInput, so one line and exit 2 at the command line): a plant that
does not parse, is not strictly proper or is zero; an ideal loop that is
unstable (:func:`pservo.fractional.stability.is_stable`: there is nothing to
match) or cannot be evaluated (absurd scales or orders); a sampled loop that
diverges at the sample time.

Method: the loop is linear (no output limits in the redesign), so with the
controller's impulse response c (the real implementation run on a unit
impulse) and the plant's exact ZOH pulse response p
(:func:`pservo.fractional.timeresp.zoh_pulse_response`), the sampled loop with
gain g solves y[k] = g sum_{j<k} m[k-j] (r[j] - y[j]), m = p * c; each
candidate g costs one forward recursion. The ideal loop comes from
:func:`pservo.fractional.timeresp.step_response` of C H / (1 + C H).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np

from pservo.controllers.params import MAX_SAMPLES, parse_plant  # noqa: F401 (MAX_SAMPLES: re-exported)
from pservo.errors import BadInput


@dataclass(frozen=True)
class LoopMatch:
    """The outcome of a redesign: the gain trim and what it changed."""

    plant: str
    gain: float  #: the factor applied to every term of the implementation
    gap_max_before: float  #: max |y_sampled - y_ideal| over the window, untrimmed
    gap_max_after: float
    gap_l2_before: float  #: sqrt(integral of the squared gap), untrimmed (in sqrt(s))
    gap_l2_after: float
    t_end: float
    trim_range_db: tuple[float, float]  #: the trims the tolerance allows (empty when lo >= hi: no trim)

    @property
    def gain_db(self) -> float:
        return 20.0 * math.log10(self.gain)

    def to_dict(self) -> dict:
        return {
            "plant": self.plant,
            "gain": self.gain,
            "gain_db": self.gain_db,
            "gap_max_before": self.gap_max_before,
            "gap_max_after": self.gap_max_after,
            "gap_l2_before": self.gap_l2_before,
            "gap_l2_after": self.gap_l2_after,
            "t_end": self.t_end,
            "trim_range_db": list(self.trim_range_db),
        }


def sampled_loop(gain: float, m: np.ndarray, r: np.ndarray) -> np.ndarray:
    """y of the sampled unity-feedback loop y = g m * (r - y), m[0] = 0 (causal, no feedthrough)."""
    n = len(r)
    y = np.zeros(n)
    e = np.zeros(n)
    mr = m[::-1]  # mr[n-1-i] = m[i]
    for k in range(n):
        if k:  # sum_{j<k} m[k-j] e[j]
            y[k] = gain * float(np.dot(mr[n - 1 - k : n - 1], e[:k]))
            if not abs(y[k]) < 1e12:  # diverging: the rest would overflow
                y[k:] = math.inf
                break
        e[k] = r[k] - y[k]
    return y


def impulse_response(controller, n: int) -> np.ndarray:
    """The implementation's response to a unit impulse of error, from zero states."""
    controller.reset()
    out = np.empty(n)
    out[0] = controller.update(1.0, 0.0)
    for k in range(1, n):
        out[k] = controller.update(0.0, 0.0)
    controller.reset()
    return out


def band_magnitude_error_db(controller) -> np.ndarray:
    """20 log10 |C(z)/C(jw)| of the (untrimmed) implementation on its design band."""
    impl = controller.params.implementation
    w = np.logspace(math.log10(impl.w_low), math.log10(min(impl.w_high, 0.99 * math.pi / controller.ts)), 400)
    ideal = controller.ideal_tf().freqresp(w)
    return 20.0 * np.log10(np.abs(controller.discrete_freqresp(w) / ideal))


def gain_trim(params) -> float:
    """The factor on every term of ``params``' implementation: the redesign's, or 1 without ``loop_plant``."""
    return loop_match(params).gain if params.implementation.loop_plant else 1.0


def loop_match(params) -> LoopMatch:
    """The redesign of ``params`` (ControllerParams with ``implementation.loop_plant``), cached
    (output limits and description do not enter it)."""
    return _loop_match(params.replace(u_min=-1.0, u_max=1.0, description=""))


@lru_cache(maxsize=64)
def _loop_match(params) -> LoopMatch:
    from pservo.errors import RunFailed

    text = params.implementation.loop_plant
    try:
        return _redesign(params)
    except BadInput:
        raise
    except (RunFailed, ArithmeticError, ValueError, np.linalg.LinAlgError) as exc:
        # a plant of absurd scale or orders: the ideal loop cannot be evaluated
        raise BadInput(f"loop_plant {text!r}: the loop cannot be simulated ({' '.join(str(exc).split())})") from None


def _redesign(params) -> LoopMatch:
    from scipy.optimize import minimize_scalar

    from pservo.controllers.sumofpowers import SumOfPowersController
    from pservo.fractional.stability import is_stable
    from pservo.fractional.timeresp import step_response, zoh_pulse_response

    impl = params.implementation
    plant = parse_plant(impl.loop_plant)
    if all(c == 0 for c, _ in plant.num):
        raise BadInput(f"loop_plant {impl.loop_plant!r} is zero: there is no loop to match")
    ts = float(params.ts)
    n = min(int(round(impl.loop_t_end / ts)) + 1, MAX_SAMPLES)  # checked by Implementation.check
    plain = SumOfPowersController(
        params.replace(implementation=impl.operators_only(), u_min=-1e300, u_max=1e300, description="")
    )
    t = ts * np.arange(n)
    ideal_loop = (plain.ideal_tf() * plant).feedback()
    if not is_stable(ideal_loop):
        raise BadInput(
            f"loop_plant {impl.loop_plant!r}: the ideal loop C H / (1 + C H) is unstable: there is no loop to match"
        )
    y_ideal = np.asarray(step_response(ideal_loop, t), dtype=float)
    if not np.all(np.isfinite(y_ideal)) or np.max(np.abs(y_ideal)) > 1e6:
        raise BadInput(f"loop_plant {impl.loop_plant!r}: the ideal loop's step response is not finite: no redesign")
    m = np.convolve(zoh_pulse_response(plant, n, ts), impulse_response(plain, n))[:n]
    r = np.ones(n)

    def gaps(g: float) -> tuple[float, float]:
        d = sampled_loop(g, m, r) - y_ideal
        if not np.all(np.isfinite(d)):
            return math.inf, math.inf
        return float(np.max(np.abs(d))), float(math.sqrt(ts * float(np.dot(d, d))))

    err = band_magnitude_error_db(plain)
    lo_db = -impl.loop_tolerance_db - float(np.min(err))
    hi_db = impl.loop_tolerance_db - float(np.max(err))
    before = gaps(1.0)
    if not math.isfinite(before[1]):
        raise BadInput(f"loop_plant {impl.loop_plant!r}: the sampled loop diverges at ts = {ts:g} s; no redesign")
    gain = 1.0
    if lo_db < hi_db:
        lo, hi = 10.0 ** (lo_db / 20.0), 10.0 ** (hi_db / 20.0)
        sol = minimize_scalar(lambda g: gaps(g)[1], bounds=(lo, hi), method="bounded", options={"xatol": 1e-7})
        # the bounded search never evaluates the ends; at the edge of the tolerance take the edge
        candidates = [(gaps(g)[1], g) for g in (float(sol.x), lo, hi)]
        best_l2, gain = min(candidates)
        if best_l2 >= before[1]:
            gain = 1.0
    after = gaps(gain)
    return LoopMatch(
        impl.loop_plant, gain, before[0], after[0], before[1], after[1], float(impl.loop_t_end), (lo_db, hi_db)
    )


def with_loop_plant(params, plant_text: str):
    """``params`` whose implementation is matched to ``plant_text`` (checked: BadInput if it cannot be)."""
    params = params.replace(implementation=replace(params.implementation, loop_plant=str(plant_text)))
    params.check()
    loop_match(params)
    return params

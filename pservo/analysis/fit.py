"""Model fits of the paper: the step model G(s) and the frequency models H(s), H_FO(s).

- ``tf3`` (step identification, time domain, output error):
  G(s) = K / ((1 + 2 zeta Tw s + (Tw s)^2) (1 + Tp s)), from the set point to the
  position of the proportional loop. The model is discretised exactly for a
  held input (zero-order hold, scipy ``cont2discrete``) and its response to the
  recorded reference is fitted to the recorded position by bounded nonlinear
  least squares (scipy ``least_squares``, trust-region reflective).
- ``int`` and ``fo`` (frequency identification): with U_k, Y_k the input and
  output Fourier coefficients at the non-zero odd harmonics
  (:mod:`pservo.analysis.dft`), minimise the paper's
  J = sum_k |Y_k - H(j w_k) zoh(w_k) U_k|^2
  for H(s) = K / (s (T1 s^2 + T2 s + 1)) and H(s) = K / (s (T1 s^q1 + T2 s^q2 + 1)),
  orders bounded to ``Q1_BOUNDS`` and ``Q2_BOUNDS``. The start of ``int`` is
  Levy's linear equation-error estimate (Levy, IRE Trans. Automatic Control
  4, 1959, 37-43); ``fo`` starts from the ``int`` fit (q1 = 2, q2 = 1) and from
  a few other orders, keeping the best. zoh(w) is the zero-order-hold factor
  (the record's input is held between samples; :func:`dft.zoh_factor`).

Uncertainties: one standard deviation from the Jacobian at the optimum,
cov = s^2 (J^T J)^-1 with s^2 = RSS / (n_obs - n_par) (Gauss-Newton
linearisation; Seber and Wild, *Nonlinear Regression*, Wiley 1989, sec. 2.1).
They are as good as the residuals are white; treat them as a scale.

Fit % is MATLAB's ``compare``: 100 (1 - ||y - yhat|| / ||y - mean(y)||).

Guards: a record's analysed samples must be finite and, for a run file, inside
the rig's range as the run recorded it (BadInput, naming the sample); a fit
whose optimum is not finite (J, fit %, a parameter or its sigma), that did not
converge or did not move from its start is refused (RunFailed): no model file
is written from it. Floating-point warnings of the optimiser are silenced (the
result is checked instead).
"""

from __future__ import annotations

import functools
import math
import warnings
from dataclasses import dataclass, field

import numpy as np
from scipy import optimize, signal

from pservo.analysis.dft import Harmonics, odd_harmonics, periodic_response, zoh_factor
from pservo.errors import BadInput, RunFailed
from pservo.fractional import FOTF, parse

#: Bounds of the fractional orders of H_FO (the paper's 1.717 and 0.978 inside).
Q1_BOUNDS = (1.2, 2.0)
Q2_BOUNDS = (0.2, 1.2)

METHODS = ("tf3", "int", "fo")


@dataclass
class FitResult:
    """A fitted model: what it is, how well it fits, and its parameters."""

    method: str  #: "tf3", "int" or "fo"
    expression: str  #: the model as text in s (parseable by pservo.fractional.parse)
    parameters: dict  #: name -> value
    uncertainties: dict  #: name -> one standard deviation
    J: float  #: the minimised cost (m^2): squared position residuals summed over the samples (tf3) or the harmonics (int, fo; amplitudes as in dft)
    fit_percent: float  #: MATLAB compare fit %, of the simulated response against the record
    n_points: int  #: samples (tf3) or harmonics (int, fo) fitted
    extra: dict = field(default_factory=dict)  #: method details (harmonics, window, ...)

    @property
    def tf(self) -> FOTF:
        return parse(self.expression)


def fit_percent(y: np.ndarray, yhat: np.ndarray) -> float:
    """MATLAB ``compare`` fit: 100 (1 - ||y - yhat||_2 / ||y - mean(y)||_2) (%)."""
    y = np.asarray(y, dtype=float)
    yhat = np.asarray(yhat, dtype=float)
    spread = np.linalg.norm(y - y.mean())
    if spread == 0:
        raise BadInput("the recorded output does not vary: nothing to fit")
    return float(100.0 * (1.0 - np.linalg.norm(y - yhat) / spread))


def _g(x: float) -> str:
    return f"{x:.6g}"


def _uncertainties(jac: np.ndarray, residuals: np.ndarray) -> np.ndarray:
    n_obs, n_par = jac.shape
    dof = max(n_obs - n_par, 1)
    s2 = float(residuals @ residuals) / dof
    try:
        cov = np.linalg.pinv(jac.T @ jac) * s2
    except np.linalg.LinAlgError:  # pragma: no cover - pinv rarely fails
        return np.full(n_par, math.inf)
    return np.sqrt(np.clip(np.diag(cov), 0.0, None))


def _quiet(fn):
    """Run a fit with numpy's floating-point warnings off: absurd records overflow
    inside scipy; :func:`_check_result` refuses what comes out instead."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return fn(*args, **kwargs)

    return wrapper


def _cost(sol) -> float:
    """The solution's cost, +inf when not finite (so that NaN never wins a comparison)."""
    return float(sol.cost) if np.isfinite(sol.cost) else math.inf


def _least_squares(fit: str, residuals, x0: np.ndarray, **kwargs):
    """scipy least_squares for the ``fit`` (tf3, int, fo); its refusal of a
    non-finite start is the fit's failure (RunFailed)."""
    try:
        return optimize.least_squares(residuals, x0, **kwargs)
    except ValueError as exc:
        if isinstance(exc, BadInput):
            raise
        raise RunFailed(f"the {fit} fit failed: {exc}; are the record's values physical?") from None


def _check_solution(method: str, sol, x0: np.ndarray) -> None:
    """RunFailed unless least_squares converged (status >= 1), to a finite cost, away from its start ``x0``."""
    if not (np.isfinite(sol.cost) and np.all(np.isfinite(sol.x)) and np.all(np.isfinite(sol.fun))):
        raise RunFailed(f"the {method} fit failed: the residuals are not finite (cost {sol.cost:g}); "
                        "are the record's values physical?")
    if sol.status < 1:
        raise RunFailed(f"the {method} fit failed: the optimiser did not converge in {sol.nfev} evaluations "
                        f"({sol.message})")
    if np.array_equal(sol.x, x0):
        raise RunFailed(f"the {method} fit failed: the optimiser did not move from its start")


def _check_result(result: FitResult) -> None:
    """RunFailed if J, fit % or any parameter or its sigma is not finite: never written to a model file."""
    values = {"J": result.J, "fit %": result.fit_percent, **result.parameters,
              **{f"sigma({n})": v for n, v in result.uncertainties.items()}}
    bad = [f"{name} = {value}" for name, value in values.items() if not math.isfinite(value)]
    if bad:
        raise RunFailed(f"the {result.method} fit failed: {', '.join(bad)} not finite; "
                        "are the record's values physical?")


# ---------------------------------------------------------------------------
# tf3: step identification
# ---------------------------------------------------------------------------

TF3_NAMES = ("K", "Tw", "zeta", "Tp")
_TF3_LOWER = np.array([1e-3, 1e-3, 0.05, 1e-4])
_TF3_UPPER = np.array([10.0, 2.0, 3.0, 2.0])


def tf3_expression(K: float, Tw: float, zeta: float, Tp: float) -> str:
    return f"{_g(K)}/((1+{_g(2 * zeta * Tw)}*s+{_g(Tw * Tw)}*s^2)*(1+{_g(Tp)}*s))"


def _tf3_response(p: np.ndarray, r: np.ndarray, ts: float, y0: float) -> np.ndarray:
    K, Tw, zeta, Tp = p
    den = np.polymul([Tw * Tw, 2 * zeta * Tw, 1.0], [Tp, 1.0])
    numd, dend, _ = signal.cont2discrete(([K], den), ts, method="zoh")
    return y0 + signal.lfilter(np.ravel(numd), dend, r - r[0])


@_quiet
def fit_tf3(reference: np.ndarray, position: np.ndarray, ts: float) -> FitResult:
    """Fit G(s) = K / ((1 + 2 zeta Tw s + (Tw s)^2)(1 + Tp s)) to a step record.

    ``reference`` and ``position`` (m) sampled every ``ts`` s; the record starts
    at rest: yhat = y[0] + G * (r - r[0]), the set point held between samples.
    J is the sum of squared position residuals (m^2).
    """
    r = np.asarray(reference, dtype=float)
    y = np.asarray(position, dtype=float)
    if r.shape != y.shape or r.ndim != 1 or len(r) < 20:
        raise BadInput("a step fit needs equal-length reference and position records of at least 20 samples")
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(y))):
        raise BadInput("the record holds non-finite samples")
    if np.ptp(r) <= 0:
        raise BadInput("the reference has no step: nothing to identify")
    y0 = float(y[0])

    def residuals(p):
        return _tf3_response(p, r, ts, y0) - y

    # A small grid of starts guards against local minima: a few steps from
    # each, then the best one to convergence.
    best, start = None, None
    for Tw in (0.02, 0.05, 0.1):
        for Tp in (0.02, 0.08):
            x0 = np.array([1.0, Tw, 0.7, Tp])
            sol = _least_squares("tf3", residuals, x0, bounds=(_TF3_LOWER, _TF3_UPPER), x_scale="jac", max_nfev=15)
            if best is None or _cost(sol) < _cost(best):
                best, start = sol, x0
    best = _least_squares("tf3", residuals, best.x, bounds=(_TF3_LOWER, _TF3_UPPER), x_scale="jac", max_nfev=400)
    _check_solution("tf3", best, start)  # the polish may stop at once: "moved" counts from the grid start
    p = best.x
    yhat = _tf3_response(p, r, ts, y0)
    sig = _uncertainties(best.jac, best.fun)
    K, Tw, zeta, Tp = (float(v) for v in p)
    result = FitResult(
        method="tf3",
        expression=tf3_expression(K, Tw, zeta, Tp),
        parameters=dict(zip(TF3_NAMES, (K, Tw, zeta, Tp))),
        uncertainties=dict(zip(TF3_NAMES, (float(v) for v in sig))),
        J=float(best.fun @ best.fun),
        fit_percent=fit_percent(y, yhat),
        n_points=len(y),
        extra={"yhat": yhat},
    )
    _check_result(result)
    return result


# ---------------------------------------------------------------------------
# int and fo: frequency identification
# ---------------------------------------------------------------------------

INT_NAMES = ("K", "T1", "T2")
FO_NAMES = ("K", "T1", "q1", "T2", "q2")


def int_response(p, w: np.ndarray) -> np.ndarray:
    """K / (jw (T1 (jw)^2 + T2 jw + 1))."""
    K, T1, T2 = p
    s = 1j * np.asarray(w, dtype=float)
    return K / (s * (T1 * s * s + T2 * s + 1.0))


def fo_response(p, w: np.ndarray) -> np.ndarray:
    """K / (jw (T1 (jw)^q1 + T2 (jw)^q2 + 1)), principal branch (exact)."""
    K, T1, q1, T2, q2 = p
    w = np.asarray(w, dtype=float)
    jw_q1 = w**q1 * np.exp(0.5j * np.pi * q1)
    jw_q2 = w**q2 * np.exp(0.5j * np.pi * q2)
    return K / (1j * w * (T1 * jw_q1 + T2 * jw_q2 + 1.0))


def int_expression(K: float, T1: float, T2: float) -> str:
    return f"{_g(K)}/(s*({_g(T1)}*s^2+{_g(T2)}*s+1))"


def fo_expression(K: float, T1: float, q1: float, T2: float, q2: float) -> str:
    return f"{_g(K)}/(s*({_g(T1)}*s^{_g(q1)}+{_g(T2)}*s^{_g(q2)}+1))"


def _stack(z: np.ndarray) -> np.ndarray:
    return np.concatenate([z.real, z.imag])


def levy_int_start(h: Harmonics) -> np.ndarray:
    """Levy's linear estimate of (K, T1, T2): Y s (T1 s^2 + T2 s + 1) = K U, least squares."""
    s = 1j * h.w
    # unknowns (K, T1, T2): -K U + T1 s^3 Y + T2 s^2 Y = -s Y; scaled per row by 1/|s Y|
    a = np.column_stack([-h.u, s**3 * h.y, s**2 * h.y])
    b = -s * h.y
    scale = 1.0 / np.maximum(np.abs(b), 1e-300)
    a, b = a * scale[:, None], b * scale
    sol, *_ = np.linalg.lstsq(np.vstack([a.real, a.imag]), np.concatenate([b.real, b.imag]), rcond=None)
    return sol


def _fit_frequency(method: str, h: Harmonics, ts: float, model, x0s, lower, upper):
    zoh = zoh_factor(h.w, ts)
    # Parameters are fitted in log scale (all positive) so that K ~ 1 and T1 ~ 1e-3 are equally conditioned.
    log_lower, log_upper = np.log(lower), np.log(upper)

    def residuals(z):
        return _stack(h.y - model(np.exp(z), h.w) * zoh * h.u)

    best, start = None, None
    for x0 in x0s:
        if not np.all(np.isfinite(x0)):  # a linear start (Levy) from overflowing data
            continue
        z0 = np.clip(np.log(np.clip(x0, lower, upper)), log_lower + 1e-9, log_upper - 1e-9)
        sol = _least_squares(method, residuals, z0, bounds=(log_lower, log_upper), method="trf", max_nfev=2000,
                             xtol=1e-12, ftol=1e-12, gtol=1e-12)
        if best is None or _cost(sol) < _cost(best):
            best, start = sol, z0
    if best is None:
        raise RunFailed(f"the {method} fit failed: no finite start; are the record's values physical?")
    _check_solution(method, best, start)
    p = np.exp(best.x)
    # Uncertainties in the natural parameters: d/dp = d/dz / p.
    sig = _uncertainties(best.jac / p[None, :], best.fun)
    return p, sig, float(best.fun @ best.fun)


def _frequency_result(method, names, expression, p, sig, J, h, u_record, y_record, ts) -> FitResult:
    params = {n: float(v) for n, v in zip(names, p)}
    model = int_response if method == "int" else fo_response
    yhat = periodic_response(lambda w: model(p, w), u_record, ts, float(np.mean(y_record)))
    result = FitResult(
        method=method,
        expression=expression,
        parameters=params,
        uncertainties={n: float(v) for n, v in zip(names, sig)},
        J=J,
        fit_percent=fit_percent(y_record, yhat),
        n_points=len(h.k),
        extra={"yhat": yhat, "harmonics": h},
    )
    _check_result(result)
    check_stable(result)
    return result


@_quiet
def fit_int(h: Harmonics, ts: float, u_record: np.ndarray, y_record: np.ndarray) -> FitResult:
    """Fit H(s) = K / (s (T1 s^2 + T2 s + 1)) to the harmonics (minimises J).

    ``u_record``, ``y_record``: the analysed whole periods (for the fit %)."""
    lower = np.array([1e-6, 1e-9, 1e-6])
    upper = np.array([1e4, 10.0, 10.0])
    try:
        start = levy_int_start(h)
    except np.linalg.LinAlgError:  # overflowing data; the fixed start still runs (and is checked)
        start = np.full(3, math.nan)
    x0s = [np.abs(start), np.array([1.0, 1e-3, 0.03])]
    p, sig, J = _fit_frequency("int", h, ts, int_response, x0s, lower, upper)
    return _frequency_result("int", INT_NAMES, int_expression(*p), p, sig, J, h, u_record, y_record, ts)


@_quiet
def fit_fo(
    h: Harmonics, ts: float, u_record: np.ndarray, y_record: np.ndarray, start: FitResult | None = None
) -> FitResult:
    """Fit H(s) = K / (s (T1 s^q1 + T2 s^q2 + 1)), q1 in Q1_BOUNDS, q2 in Q2_BOUNDS (minimises J).

    Starts from the integer fit (``start``, computed if not given) at q1 = 2,
    q2 = 1 and from a few interior orders; keeps the lowest J."""
    if start is None:
        start = fit_int(h, ts, u_record, y_record)
    K, T1, T2 = (start.parameters[n] for n in INT_NAMES)
    lower = np.array([1e-6, 1e-9, Q1_BOUNDS[0], 1e-6, Q2_BOUNDS[0]])
    upper = np.array([1e4, 10.0, Q1_BOUNDS[1], 10.0, Q2_BOUNDS[1]])
    x0s = [np.array([K, T1, q1, T2, q2]) for q1, q2 in ((1.999, 0.999), (1.7, 0.95), (1.5, 0.9))]
    p, sig, J = _fit_frequency("fo", h, ts, fo_response, x0s, lower, upper)
    return _frequency_result("fo", FO_NAMES, fo_expression(*p), p, sig, J, h, u_record, y_record, ts)


def check_stable(result: FitResult) -> None:
    """RunFailed if the fitted model, its integrator aside, is not stable.

    tf3 and int: all coefficients positive (Routh-Hurwitz for orders 1 and 2).
    fo: no zero of T1 s^q1 + T2 s^q2 + 1 in the right half plane, counted by
    the argument principle (:func:`_fo_unstable_zeros`).
    """
    p = result.parameters
    if result.method in ("tf3", "int"):
        if not all(v > 0 for v in p.values()):
            raise RunFailed(f"the fitted {result.method} model is unstable ({result.expression})")
        return
    n = _fo_unstable_zeros(p["T1"], p["q1"], p["T2"], p["q2"])
    if n:
        raise RunFailed(f"the fitted fo model is unstable: {n} pole(s) in the right half plane ({result.expression})")


def _fo_unstable_zeros(T1: float, q1: float, T2: float, q2: float) -> int:
    """Zeros of D(s) = T1 s^q1 + T2 s^q2 + 1 in the closed right half plane (principal sheet).

    Argument principle on the contour up the imaginary axis and back around a
    large half circle: for D with D(0) = 1 and leading term T1 s^q1, the number
    of zeros is (Delta arg D along s = jw, w from 0 to inf) / pi + q1 / 2
    (the large arc turns the argument by -q1 pi on the way round; D is
    conjugate-symmetric so the negative half axis doubles the positive one).
    The phase is unwrapped on a dense logarithmic grid (Bode, Matignon's
    stability via the argument principle; Matignon 1996, IMACS CESA).
    """
    w = np.logspace(-6, 8, 20001)
    d = T1 * w**q1 * np.exp(0.5j * np.pi * q1) + T2 * w**q2 * np.exp(0.5j * np.pi * q2) + 1.0
    dphi = np.unwrap(np.angle(d))
    change = dphi[-1] - dphi[0]  # -> q1 pi / 2 for a stable D
    zeros = (q1 * np.pi / 2 - change) / np.pi
    return max(int(round(zeros)), 0)


# ---------------------------------------------------------------------------
# from run records to model files
# ---------------------------------------------------------------------------

#: The run kind each method needs.
RUN_KIND = {"tf3": "identify-step", "int": "identify-dft", "fo": "identify-dft"}


def valve_centre(record) -> float:
    """The valve centre (V) of the run's device (5 V if the record does not say)."""
    for key in ("device", "rig"):
        desc = record.attrs.get(key)
        if isinstance(desc, dict):
            valve = desc.get("valve")
            if isinstance(valve, dict) and "centre_v" in valve:
                return float(valve["centre_v"])
    return 5.0


def _an(word: str) -> str:
    return f"{'an' if word[:1] in 'aeiou' else 'a'} {word}"


def check_record(record, kind: str | None = None) -> None:
    """BadInput for a run of another kind, RunFailed for an interrupted or failed one."""
    if kind is not None and record.kind != kind:
        raise BadInput(f"{record.path} is {_an(record.kind or 'unknown')} run; this needs {_an(kind)} run")
    if record.interrupted:
        raise RunFailed(f"{record.path} is an interrupted run (its writer died): not analysed")
    if record.status != "complete":
        why = f" ({record.reason})" if record.reason else ""
        raise RunFailed(f"{record.path} is {_an(record.status)} run{why}: not analysed")


#: Slack on the recorded ranges, as a fraction of their span (the final sample,
#: taken after the loop, is not checked; scaling round trips).
RANGE_SLACK = 0.01


def _ranges(record) -> dict:
    """signal -> (low, high, unit, what): the range each analysed signal had to stay in during the run.

    Position and reference: the rig's soft limits (the runner stops a run whose
    position leaves them and refuses a reference outside them, so a complete
    run's samples are inside); valve: the valve range (commands are clamped to
    it). From the record's ``rig`` (or ``device``) description; a signal with
    no recorded range is only checked for finiteness."""
    out = {}
    rig = record.attrs.get("rig")
    limits = rig.get("limits") if isinstance(rig, dict) else None
    if isinstance(limits, dict) and {"position_min_m", "position_max_m"} <= limits.keys():
        lo, hi = float(limits["position_min_m"]), float(limits["position_max_m"])
        for name in ("position", "reference"):
            out[name] = (lo, hi, "m", "the rig's soft limits")
    for key in ("rig", "device"):
        desc = record.attrs.get(key)
        valve = desc.get("valve") if isinstance(desc, dict) else None
        if isinstance(valve, dict) and {"min_v", "max_v"} <= valve.keys():
            out["valve"] = (float(valve["min_v"]), float(valve["max_v"]), "V", "the valve range")
            break
    return out


def check_signals(record, names, i0: int, i1: int) -> None:
    """BadInput naming the first analysed sample (``i0:i1`` of each signal in ``names``)
    that is not finite or lies outside the range the run kept it in (:func:`_ranges`)."""
    ranges = _ranges(record)
    for name in names:
        x = np.asarray(record.signals[name][i0:i1], dtype=float)
        bad = np.flatnonzero(~np.isfinite(x))
        if bad.size:
            i = int(bad[0])
            raise BadInput(f"{record.path}: signals/{name}[{i0 + i}] = {float(x[i])} is not finite")
        if name in ranges and x.size:
            lo, hi, unit, what = ranges[name]
            slack = RANGE_SLACK * (hi - lo)
            out = np.flatnonzero((x < lo - slack) | (x > hi + slack))
            if out.size:
                i = int(out[0])
                raise BadInput(f"{record.path}: signals/{name}[{i0 + i}] = {x[i]:.6g} {unit} is outside "
                               f"{what} {lo:g}..{hi:g} {unit} recorded with the run")


def _window(record) -> tuple[int, int]:
    n = len(record.signals.get("t", ()))
    w = record.attrs.get("test_window_samples")
    if isinstance(w, (list, tuple)) and len(w) == 2:
        return max(int(w[0]), 0), min(int(w[1]), n)
    return 0, n


def dft_record(record):
    """(harmonics, u, y, ts): the analysed whole periods of an identify-dft run
    (valve relative to centre, V; position, m) and their harmonics."""
    dft = record.attrs.get("dft")
    if not isinstance(dft, dict) or "samples_per_period" not in dft or "record_samples" not in dft:
        raise BadInput(f"{record.path}: identify-dft run without its 'dft' description (period, record window)")
    ts = record.ts
    n_per = int(dft["samples_per_period"])
    i0, i1 = (int(v) for v in dft["record_samples"])
    sig = record.signals
    if i1 > len(sig["t"]):
        raise BadInput(f"{record.path}: the record window ends at sample {i1}, the file holds {len(sig['t'])}")
    check_signals(record, ("valve", "position"), i0, i1)
    u = sig["valve"][i0:i1] - valve_centre(record)
    y = sig["position"][i0:i1]
    h = odd_harmonics(u, y, ts, n_per)
    n = h.n_periods * n_per
    return h, u[len(u) - n :], y[len(y) - n :], ts


def fit_run(record, method: str) -> FitResult:
    """Fit ``method`` (tf3, int, fo) to a run record (pservo.store.runfile.RunRecord)."""
    if method not in METHODS:
        raise BadInput(f"unknown model {method!r}: expected one of {', '.join(METHODS)}")
    check_record(record, RUN_KIND[method])
    if method == "tf3":
        i0, i1 = _window(record)
        check_signals(record, ("reference", "position"), i0, i1)
        sig = record.signals
        result = fit_tf3(sig["reference"][i0:i1], sig["position"][i0:i1], record.ts)
        result.extra.update(window=(i0, i1), t=sig["t"][i0:i1], reference=sig["reference"][i0:i1],
                            position=sig["position"][i0:i1])
        return result
    h, u, y, ts = dft_record(record)
    result = fit_int(h, ts, u, y)
    if method == "fo":
        result = fit_fo(h, ts, u, y, start=result)
    result.extra.update(u=u, y=y, ts=ts)
    return result


def to_model(result: FitResult, source: str):
    """The fit as a model file's content (pservo.store.modelfile.Model)."""
    from pservo.store.modelfile import Model

    closed = result.method == "tf3"
    description = {
        "tf3": "third-order model from step identification (set point -> position of the P loop)",
        "int": "integer-order model from frequency identification (valve -> position)",
        "fo": "fractional-order model from frequency identification (valve -> position)",
    }[result.method]
    parameters = {name: float(v) for name, v in result.parameters.items()}
    parameters.update({f"{name}_sigma": float(v) for name, v in result.uncertainties.items()})
    fit = {"source": str(source), "method": result.method, "J": float(result.J),
           "fit_percent": float(result.fit_percent), "points": int(result.n_points)}
    if "harmonics" in result.extra:
        h = result.extra["harmonics"]
        fit["harmonics"] = [int(k) for k in h.k]
        fit["period_s"] = float(h.period_s)
        fit["periods"] = int(h.n_periods)
    return Model(
        tf=parse(result.expression),
        expression=result.expression,
        description=f"pservo fit: {description}",
        input={"name": "reference", "unit": "m"} if closed else {"name": "valve", "unit": "V"},
        output={"name": "position", "unit": "m"},
        parameters=parameters,
        fit=fit,
    )


def fit_run_file(run_path, method: str, out_path=None):
    """Read a run file, fit, write the model file (only once the fit succeeded).

    Returns (result, model file path). Default output: ``<run>-<method>.toml``
    beside the run."""
    from pathlib import Path

    from pservo.store.modelfile import save_model_file
    from pservo.store.runfile import open_run

    run_path = Path(run_path)
    record = open_run(run_path)
    result = fit_run(record, method)
    out = Path(out_path) if out_path is not None else run_path.with_name(f"{run_path.stem}-{method}.toml")
    save_model_file(out, to_model(result, run_path.name))
    return result, out

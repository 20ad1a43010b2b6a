"""Model fits of the paper: the step model G(s) and the frequency models H(s), H_FO(s).

The methods, the costs, the uncertainties, the band and the whiteness test are
described for users in docs/identification.md; in short:

- ``tf3`` (step identification, time domain, output error):
  G(s) = K / ((1 + 2 zeta Tw s + (Tw s)^2) (1 + Tp s)), from the set point to the
  position of the proportional loop. The model is discretised exactly for a
  held input (zero-order hold, in closed form from its poles:
  :func:`tf3_discrete`) and its response to the recorded reference is fitted
  to the recorded position by bounded nonlinear least squares (scipy
  ``least_squares``, trust-region reflective).
- ``int`` and ``fo`` (frequency identification): U_k, Y_k are the input and
  output Fourier coefficients at the odd harmonics (:mod:`pservo.analysis.dft`),
  with their noise (co)variances from the period-to-period scatter. Only the
  band where the measured response Y_k / U_k is above the noise is fitted
  (:func:`pservo.analysis.dft.noise_band`). The model's prediction of Y_k / U_k
  is the exact sampled response of H with the held input,
  G_k = sum_l H(j w_{k,l}) zoh(w_{k,l}) (:func:`dft.sampled_response`), for
  H(s) = K / (s (T1 s^2 + T2 s + 1)) and H(s) = K / (s (T1 s^q1 + T2 s^q2 + 1)),
  times exp(-s T) with ``delay``. The fit minimises the noise-weighted cost
  (the sample maximum-likelihood estimator of Pintelon and Schoukens,
  *System Identification*, 2nd ed., Wiley 2012, sec. 10.3)
  chi2 = sum_k 2 |Y_k - G_k U_k|^2 / var(Y_k - G_k U_k),
  var = var_y + |G|^2 var_u - 2 Re(conj(G) cov_yu) (errors in variables: the
  loop feeds the sensor noise into u). The paper's
  J = sum_k |Y_k - G_k U_k|^2 over the band is reported at the optimum. Starts:
  Levy's linear estimate for ``int`` (Levy, IRE Trans. Automatic Control 4,
  1959, 37-43); ``fo`` from the ``int`` fit (q1 = 2, q2 = 1) and a few other
  orders; the delay from the slope of the phase left over by the fit without it.

Uncertainties: one standard deviation from the Jacobian of the normalised
residuals at the optimum, cov = (J^T J)^-1 scaled by max(1, chi2 / dof)
(Birge ratio: when the residuals are larger than the noise, model error, the
covariance grows with them; for tf3, whose residuals have no separate noise
estimate, this is s^2 (J^T J)^-1 with s^2 = RSS / dof: Seber and Wild,
*Nonlinear Regression*, Wiley 1989, sec. 2.1). A parameter that ends on its
bound is reported in ``on_bound`` with no sigma; the others' covariance is that
of the free parameters.

Quality beside fit % (MATLAB's ``compare``: 100 (1 - ||y - yhat|| / ||y - mean(y)||)):
for int and fo the largest gain (dB) and phase (deg) errors of G_k against the
measured Y_k / U_k over the band, chi2 / dof, and a Ljung-Box test of the
normalised residuals across the harmonics; for tf3 a Ljung-Box test of the
time-domain residual (:func:`ljung_box`).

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
from scipy import optimize

from pservo.analysis.dft import MIN_SNR, Harmonics, frf_relative_sigma, noise_band, odd_harmonics, periodic_response
from pservo.analysis.dft import alias_grid, sampled_response
from pservo.errors import BadInput, RunFailed
from pservo.fractional import FOTF, parse

#: Bounds of the fractional orders of H_FO (the paper's 1.717 and 0.978 inside).
Q1_BOUNDS = (1.2, 2.0)
Q2_BOUNDS = (0.2, 1.2)

METHODS = ("tf3", "int", "fo")

#: Relative floor on the noise of a harmonic (of |Y_k|): a noiseless record is
#: then fitted by its relative errors instead of dividing by zero.
NOISE_FLOOR = 1e-9

#: Costs of the frequency fits: "noise" minimises chi2 (each harmonic weighted by its
#: noise); "paper" minimises the paper's J (unweighted: the first harmonics dominate).
WEIGHTINGS = ("noise", "paper")

#: Lags of the Ljung-Box tests: across harmonics (at most) and in time (tf3).
LB_LAGS_HARMONICS = 10
LB_LAGS_TIME = 20


@dataclass
class FitResult:
    """A fitted model: what it is, how well it fits, and its parameters."""

    method: str  #: "tf3", "int" or "fo"
    expression: str  #: the model as text in s (parseable by pservo.fractional.parse)
    parameters: dict  #: name -> value
    uncertainties: dict  #: name -> one standard deviation (None for a parameter on its bound)
    J: float  #: the paper's cost (m^2): squared position residuals summed over the samples (tf3) or the fitted harmonics (int, fo; amplitudes as in dft)
    fit_percent: float  #: MATLAB compare fit %, of the simulated response against the record
    n_points: int  #: samples (tf3) or harmonics (int, fo) fitted
    extra: dict = field(default_factory=dict)  #: method details (harmonics, window, ...)
    on_bound: dict = field(default_factory=dict)  #: name -> the bound a parameter ended on (no sigma)
    quality: dict = field(default_factory=dict)  #: band, largest errors, chi2, whiteness (see module doc)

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


def ljung_box(e: np.ndarray, lags: int) -> dict:
    """Ljung-Box portmanteau test of whiteness (Ljung and Box, Biometrika 65, 1978, 297-303).

    Q = n (n + 2) sum_{j=1..h} |rho_j|^2 / (n - j), rho_j the sample
    autocorrelation of ``e`` at lag j. Real e: Q ~ chi2(h) when e is white.
    Complex (circular) e: 2 Q ~ chi2(2 h), returned as Q (doubled) and dof 2 h.
    Returns {"lags", "Q", "dof", "p"}: p below 0.05 says not white."""
    from scipy.special import chdtrc  # the chi2 survival function, without importing scipy.stats (1 s)

    e = np.asarray(e)
    e = e - e.mean() if np.isrealobj(e) else e
    n = len(e)
    h = int(min(lags, max(n // 4, 1)))
    denom = float(np.sum(np.abs(e) ** 2))
    if n < 4 or denom == 0.0:
        return {"lags": h, "Q": math.nan, "dof": h, "p": math.nan}
    rho = np.array([np.sum(e[:-j] * np.conj(e[j:])) for j in range(1, h + 1)]) / denom
    q = n * (n + 2) * float(np.sum(np.abs(rho) ** 2 / (n - np.arange(1, h + 1))))
    dof = h
    if np.iscomplexobj(e):
        q, dof = 2 * q, 2 * h
    return {"lags": h, "Q": q, "dof": dof, "p": float(chdtrc(dof, q))}


def _g(x: float) -> str:
    return f"{x:.6g}"


def _quiet(fn):
    """Run a fit with numpy's floating-point warnings off: absurd records overflow
    inside scipy; :func:`_check_result` refuses what comes out instead."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with np.errstate(all="ignore"), warnings.catch_warnings(), _one_blas_thread():
            warnings.simplefilter("ignore", RuntimeWarning)
            return fn(*args, **kwargs)

    return wrapper


def _one_blas_thread():
    """One BLAS thread while fitting: the optimiser's products with a tall Jacobian
    (19 500 x 4 for a step record) are split across threads by OpenBLAS, which on a
    shared, loaded machine costs about 10 times what it saves (issue 12)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - a declared dependency
        import contextlib

        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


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
              **{f"sigma({n})": v for n, v in result.uncertainties.items() if n not in result.on_bound}}
    bad = [f"{name} = {value}" for name, value in values.items() if value is None or not math.isfinite(value)]
    if bad:
        raise RunFailed(f"the {result.method} fit failed: {', '.join(bad)} not finite; "
                        "are the record's values physical?")


def _on_bound(z: np.ndarray, lower: np.ndarray, upper: np.ndarray, active=None) -> np.ndarray:
    """-1 / +1 where the optimiser's variable z ended on its lower / upper bound, else 0
    (scipy's active set, or within 1e-7 of the span: trf stops just inside)."""
    span = upper - lower
    out = np.zeros(len(z), dtype=int)
    out[z <= lower + 1e-7 * span] = -1
    out[z >= upper - 1e-7 * span] = 1
    if active is not None:
        out = np.where(out == 0, np.asarray(active, dtype=int), out)
    return out


def _covariance(jac: np.ndarray, free: np.ndarray, scale: float) -> np.ndarray:
    """sigma of the free variables from the Jacobian of the residuals (NaN for the others)."""
    sig = np.full(jac.shape[1], math.nan)
    if np.any(free):
        a = jac[:, free]
        cov = np.linalg.pinv(a.T @ a) * scale
        sig[free] = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    return sig


# ---------------------------------------------------------------------------
# tf3: step identification
# ---------------------------------------------------------------------------

TF3_NAMES = ("K", "Tw", "zeta", "Tp")
_TF3_LOWER = np.array([1e-3, 1e-3, 0.05, 1e-4])
_TF3_UPPER = np.array([10.0, 2.0, 3.0, 2.0])


def tf3_expression(K: float, Tw: float, zeta: float, Tp: float) -> str:
    return f"{_g(K)}/((1+{_g(2 * zeta * Tw)}*s+{_g(Tw * Tw)}*s^2)*(1+{_g(Tp)}*s))"


def _expm_small(m: np.ndarray) -> np.ndarray:
    """e^m of a small matrix: scaling and squaring of a degree-14 Taylor polynomial
    (Moler and Van Loan, SIAM Review 45, 2003, method 3). After scaling, ||m||_1 <= 0.25,
    where the truncation is below 0.25^15 / 15! ~ 1e-21: exact to rounding. Plain numpy,
    faster than scipy.linalg.expm on a 4 x 4 matrix."""
    norm = float(np.abs(m).sum(axis=0).max())
    sq = max(0, int(math.ceil(math.log2(norm / 0.25)))) if norm > 0.25 else 0
    x = m / 2.0**sq
    out = np.eye(len(m))
    term = np.eye(len(m))
    for k in range(1, 15):
        term = term @ x / k
        out = out + term
    for _ in range(sq):
        out = out @ out
    return out


def tf3_discrete(K: float, Tw: float, zeta: float, Tp: float, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """(b, a): the exact ZOH discretisation of G(s), b = [0, b1, b2, b3], a = [1, a1, a2, a3].

    The discrete poles are e^{p_i ts}, p_i the poles of G, so A(z) = prod (z - e^{p_i ts})
    in closed form. The numerator follows from the first three samples of the
    pulse response, h_n = C Ad^{n-1} Gamma, by b_j = sum_{i<j} a_i h_{j-i}; Ad and
    Gamma = int_0^ts e^{A t} dt B come from one exponential of the augmented matrix
    [[A, B], [0, 0]] ts (Van Loan, IEEE TAC 23, 1978, 395-404) of a balanced
    realisation (states y, Tw y', and the first-order lag: entries of order
    1/Tw and 1/Tp, not the companion form's 1/(Tw^2 Tp)). Equals scipy's
    cont2discrete to about 1e-12 relative (tests/test_fit.py), some 100 times
    faster: the step fit calls it at every evaluation (before: 7 s per fit)."""
    root = np.sqrt(complex(zeta * zeta - 1.0))
    poles = np.array([(-zeta + root) / Tw, (-zeta - root) / Tw, -1.0 / Tp], dtype=complex)
    a = np.real(np.poly(np.exp(poles * ts)))
    # x = (y, Tw y', v): Tp v' = u - v; Tw^2 y'' + 2 zeta Tw y' + y = K v
    m = np.zeros((4, 4))
    m[0, 1] = 1.0 / Tw
    m[1, 0], m[1, 1], m[1, 2] = -1.0 / Tw, -2.0 * zeta / Tw, K / Tw
    m[2, 2], m[2, 3] = -1.0 / Tp, 1.0 / Tp
    e = _expm_small(m * ts)
    ad, gamma = e[:3, :3], e[:3, 3]
    h1 = gamma[0]
    g2 = ad @ gamma
    h2 = g2[0]
    h3 = (ad @ g2)[0]
    b = np.array([0.0, h1, h2 + a[1] * h1, h3 + a[1] * h2 + a[2] * h1])
    return b, a


def _tf3_response(p: np.ndarray, r: np.ndarray, ts: float, y0: float) -> np.ndarray:
    from scipy import signal

    b, a = tf3_discrete(*p, ts)
    return y0 + signal.lfilter(b, a, r - r[0])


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
    bound = _on_bound(p, _TF3_LOWER, _TF3_UPPER, best.active_mask)
    n_free = int(np.sum(bound == 0))
    s2 = float(best.fun @ best.fun) / max(len(y) - n_free, 1)
    sig = _covariance(best.jac, bound == 0, s2)
    names = TF3_NAMES
    values = [float(v) for v in p]
    for i in np.flatnonzero(bound):
        values[i] = float(_TF3_LOWER[i] if bound[i] < 0 else _TF3_UPPER[i])
    on_bound = {n: values[i] for i, n in enumerate(names) if bound[i]}
    lb = ljung_box(best.fun, LB_LAGS_TIME)
    result = FitResult(
        method="tf3",
        expression=tf3_expression(*values),
        parameters=dict(zip(names, values)),
        uncertainties={n: (None if n in on_bound else float(sig[i])) for i, n in enumerate(names)},
        J=float(best.fun @ best.fun),
        fit_percent=fit_percent(y, yhat),
        n_points=len(y),
        extra={"yhat": yhat},
        on_bound=on_bound,
        quality={"whiteness": {"test": "Ljung-Box of the time-domain residual", **lb},
                 "rms_residual": math.sqrt(float(best.fun @ best.fun) / len(y))},
    )
    _check_result(result)
    return result


# ---------------------------------------------------------------------------
# int and fo: frequency identification
# ---------------------------------------------------------------------------

INT_NAMES = ("K", "T1", "T2")
FO_NAMES = ("K", "T1", "q1", "T2", "q2")
DELAY_NAME = "T"


def int_response(p, w: np.ndarray) -> np.ndarray:
    """K / (jw (T1 (jw)^2 + T2 jw + 1))."""
    K, T1, T2 = p[:3]
    s = 1j * np.asarray(w, dtype=float)
    return K / (s * (T1 * s * s + T2 * s + 1.0))


def fo_response(p, w: np.ndarray) -> np.ndarray:
    """K / (jw (T1 (jw)^q1 + T2 (jw)^q2 + 1)), principal branch (exact), w > 0."""
    K, T1, q1, T2, q2 = p[:5]
    w = np.asarray(w, dtype=float)
    jw_q1 = w**q1 * np.exp(0.5j * np.pi * q1)
    jw_q2 = w**q2 * np.exp(0.5j * np.pi * q2)
    return K / (1j * w * (T1 * jw_q1 + T2 * jw_q2 + 1.0))


def model_response(method: str, parameters: dict, w: np.ndarray) -> np.ndarray:
    """H(jw) of a fitted int or fo model from its parameters (with exp(-jwT) if it has a delay T)."""
    if method == "int":
        h = int_response([parameters[n] for n in INT_NAMES], w)
    elif method == "fo":
        h = fo_response([parameters[n] for n in FO_NAMES], w)
    else:
        raise BadInput(f"no frequency response for a {method} fit")
    T = parameters.get(DELAY_NAME, 0.0)
    return h * np.exp(-1j * np.asarray(w, dtype=float) * T) if T else h


def predicted_ratio(result: FitResult, w: np.ndarray) -> np.ndarray:
    """What the fitted model predicts for the measured Y/U at w: the sampled response
    with the held input (:func:`dft.sampled_response`)."""
    ts = result.extra["ts"]
    return sampled_response(lambda x: model_response(result.method, result.parameters, x), w, ts)


def int_expression(K: float, T1: float, T2: float, T: float = 0.0) -> str:
    return f"{_g(K)}/(s*({_g(T1)}*s^2+{_g(T2)}*s+1))" + _delay_text(T)


def fo_expression(K: float, T1: float, q1: float, T2: float, q2: float, T: float = 0.0) -> str:
    return f"{_g(K)}/(s*({_g(T1)}*s^{_g(q1)}+{_g(T2)}*s^{_g(q2)}+1))" + _delay_text(T)


def _delay_text(T: float) -> str:
    return f"*exp(-{_g(T)}*s)" if T > 0 else ""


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


def max_delay(h: Harmonics) -> float:
    """The largest delay a fit may find (s): a quarter of the period, at most 0.1 s."""
    return min(0.1, h.period_s / 4)


class _FrequencyProblem:
    """The normalised residuals of a model against the fitted band, and the map
    between the parameters and the optimiser's variables (log scale for the
    positive ones, so that K ~ 1 and T1 ~ 1e-3 are equally conditioned; the
    delay in units of the sample time)."""

    def __init__(self, h: Harmonics, ts: float, model, lower, upper, delay: bool, weighting: str = "noise"):
        if weighting not in WEIGHTINGS:
            raise BadInput(f"unknown weighting {weighting!r}: expected one of {', '.join(WEIGHTINGS)}")
        self.h, self.ts, self.model, self.delay, self.weighting = h, ts, model, delay, weighting
        self.lower_p, self.upper_p = np.asarray(lower, float), np.asarray(upper, float)
        n = len(lower)
        self.linear = np.zeros(n, dtype=bool)
        if delay:
            self.linear[-1] = True
        self.lower = np.where(self.linear, self.lower_p / ts, np.log(np.where(self.linear, 1.0, self.lower_p)))
        self.upper = np.where(self.linear, self.upper_p / ts, np.log(np.where(self.linear, 1.0, self.upper_p)))
        self.floor = (NOISE_FLOOR * np.abs(h.y)) ** 2
        self.grid = alias_grid(h.w, ts)

    def to_p(self, z):
        return np.where(self.linear, z * self.ts, np.exp(z))

    def to_z(self, p):
        p = np.clip(p, self.lower_p, self.upper_p)
        z = np.where(self.linear, p / self.ts, np.log(np.where(self.linear, 1.0, np.maximum(p, 1e-300))))
        span = self.upper - self.lower
        return np.clip(z, self.lower + 1e-6 * span, self.upper - 1e-6 * span)

    def response(self, p, w):
        h = self.model(p, w)
        return h * np.exp(-1j * w * p[-1]) if self.delay else h

    def predicted(self, p):
        return sampled_response(lambda w: self.response(p, w), self.h.w, self.ts, grid=self.grid)

    def normalised(self, p):
        """sqrt(2) (Y - G U) / sigma: complex, each part of unit variance under the noise model."""
        g = self.predicted(p)
        var = self.h.residual_variance(g) + self.floor
        return np.sqrt(2.0) * (self.h.y - g * self.h.u) / np.sqrt(var)

    def residuals(self, z):
        p = self.to_p(z)
        if self.weighting == "paper":
            return _stack(self.h.y - self.predicted(p) * self.h.u)
        return _stack(self.normalised(p))


def _fit_frequency(method: str, prob: _FrequencyProblem, x0s):
    best, start = None, None
    for x0 in x0s:
        if not np.all(np.isfinite(x0)):  # a linear start (Levy) from overflowing data
            continue
        z0 = prob.to_z(np.asarray(x0, dtype=float))
        sol = _least_squares(method, prob.residuals, z0, bounds=(prob.lower, prob.upper), method="trf",
                             max_nfev=60, xtol=1e-12, ftol=1e-12, gtol=1e-12)
        if best is None or _cost(sol) < _cost(best):
            best, start = sol, z0
    if best is None:
        raise RunFailed(f"the {method} fit failed: no finite start; are the record's values physical?")
    if best.status < 1:  # the best start, to convergence (a few steps from each start guard against local minima)
        best = _least_squares(method, prob.residuals, best.x, bounds=(prob.lower, prob.upper), method="trf",
                              max_nfev=2000, xtol=1e-12, ftol=1e-12, gtol=1e-12)
    _check_solution(method, best, start)
    return best


def _frequency_result(method: str, prob: _FrequencyProblem, sol, h_all: Harmonics, band, u_record, y_record,
                      min_snr: float) -> FitResult:
    names = (INT_NAMES if method == "int" else FO_NAMES) + ((DELAY_NAME,) if prob.delay else ())
    p = prob.to_p(sol.x)
    h, ts = prob.h, prob.ts
    bound = _on_bound(sol.x, prob.lower, prob.upper, sol.active_mask)
    free = bound == 0
    e = prob.normalised(p)
    chi2 = float(np.sum(np.abs(e) ** 2))
    dof = max(2 * len(h.k) - int(np.sum(free)), 1)
    birge = max(1.0, chi2 / dof)
    if prob.weighting == "paper":  # sandwich: unweighted least squares, the noise of each harmonic
        g0 = prob.predicted(p)
        var = np.tile((h.residual_variance(g0) + prob.floor) / 2.0, 2)
        sig_z = np.full(len(p), math.nan)
        if np.any(free):
            a = sol.jac[:, free]
            m = np.linalg.pinv(a.T @ a)
            cov = m @ (a.T * var) @ a @ m * birge
            sig_z[free] = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    else:
        sig_z = _covariance(sol.jac, free, birge)
    # sigma in the natural parameters: dp/dz = p (log scale) or ts (delay)
    sig = sig_z * np.where(prob.linear, ts, p)
    values = [float(v) for v in p]
    for i in np.flatnonzero(bound):  # the bound itself, not exp(log(bound)) rounded
        values[i] = float(prob.lower_p[i] if bound[i] < 0 else prob.upper_p[i])
    on_bound = {n: values[i] for i, n in enumerate(names) if bound[i]}
    params = dict(zip(names, values))
    g = prob.predicted(p)
    ratio_err = g / h.ratio
    resid = h.y - g * h.u
    expression = (int_expression if method == "int" else fo_expression)(*[params[n] for n in names])
    yhat = periodic_response(lambda w: prob.response(p, w), u_record, ts, float(np.mean(y_record)))
    quality = {
        "band_harmonics": (int(h.k[0]), int(h.k[-1])),
        "band_rad_s": (float(h.w[0]), float(h.w[-1])),
        "harmonics_measured": int(len(h_all.k)),
        "min_snr": float(min_snr),
        "max_gain_error_db": float(np.max(np.abs(20 * np.log10(np.abs(ratio_err))))),
        "max_phase_error_deg": float(np.max(np.abs(np.degrees(np.angle(ratio_err))))),
        "chi2": chi2,
        "dof": dof,
        "chi2_per_dof": chi2 / dof,
        "sigma_scale": math.sqrt(birge),
        "weighting": prob.weighting,
        "whiteness": {"test": "Ljung-Box of the normalised residuals across the fitted harmonics",
                      **ljung_box(e / np.sqrt(2.0), LB_LAGS_HARMONICS)},
    }
    result = FitResult(
        method=method,
        expression=expression,
        parameters=params,
        uncertainties={n: (None if n in on_bound else float(sig[i])) for i, n in enumerate(names)},
        J=float(np.sum(np.abs(resid) ** 2)),
        fit_percent=fit_percent(y_record, yhat),
        n_points=len(h.k),
        extra={"yhat": yhat, "harmonics": h, "all_harmonics": h_all, "ts": ts, "u": u_record, "y": y_record},
        on_bound=on_bound,
        quality=quality,
    )
    _check_result(result)
    check_stable(result)
    return result


def delay_phase_slope(result: FitResult) -> tuple[float, float]:
    """(T, sigma_T): a weighted straight line through the origin of the phase left over
    by a fit, -arg(Y_k / (G_k U_k)) / w_k over the band (each phase's sigma: the
    response's relative sigma / sqrt 2; scaled by the line's chi2 / dof when above 1).
    A start for the delay fit; it underestimates T when the fit without a delay has
    bent its lags to follow part of the phase (then see :func:`delay_asked`)."""
    h = result.extra["harmonics"]
    dphi = np.unwrap(np.angle(h.ratio / predicted_ratio(result, h.w)))
    s = np.maximum(frf_relative_sigma(h) / math.sqrt(2.0), NOISE_FLOOR)
    wgt = 1.0 / s**2
    sww = float(np.sum(wgt * h.w**2))
    T = -float(np.sum(wgt * h.w * dphi)) / sww
    chi = float(np.sum(wgt * (dphi + h.w * T) ** 2)) / max(len(h.w) - 1, 1)
    return T, math.sqrt(max(chi, 1.0) / sww)


def delay_asked(result: FitResult, min_snr: float = MIN_SNR) -> tuple[bool, FitResult]:
    """Does the phase ask for a dead time? Fits the int model with a delay to the same
    harmonics and band; yes when its T is off its bound, more than 3 sigma above 0, and
    lowers chi2 by more than 9 (a likelihood-ratio test of one parameter at about 3
    sigma). Returns (asked, the int fit with the delay)."""
    e = result.extra
    with_delay = fit_int(e["all_harmonics"], e["ts"], e["u"], e["y"], delay=True, min_snr=min_snr)
    T = with_delay.parameters[DELAY_NAME]
    sT = with_delay.uncertainties[DELAY_NAME]
    plain_chi2 = result.quality["chi2"]
    if result.method != "int" or result.quality.get("weighting") != "noise":
        plain_chi2 = fit_int(e["all_harmonics"], e["ts"], e["u"], e["y"], min_snr=min_snr).quality["chi2"]
    asked = (DELAY_NAME not in with_delay.on_bound and sT is not None and T > 3 * sT
             and plain_chi2 - with_delay.quality["chi2"] > 9.0)
    return asked, with_delay


def _band(h: Harmonics, min_snr: float) -> Harmonics:
    return h.select(noise_band(h, min_snr))


_INT_LOWER = np.array([1e-6, 1e-9, 1e-6])
_INT_UPPER = np.array([1e4, 10.0, 10.0])


@_quiet
def fit_int(h: Harmonics, ts: float, u_record: np.ndarray, y_record: np.ndarray, *, delay: bool = False,
            min_snr: float = MIN_SNR, weighting: str = "noise") -> FitResult:
    """Fit H(s) = K / (s (T1 s^2 + T2 s + 1)) [exp(-T s)] to the harmonics in the noise band.

    ``u_record``, ``y_record``: the analysed whole periods (for the fit %)."""
    hb = _band(h, min_snr)
    try:
        start = levy_int_start(hb)
    except np.linalg.LinAlgError:  # overflowing data; the fixed start still runs (and is checked)
        start = np.full(3, math.nan)
    x0s = [np.abs(start), np.array([1.0, 1e-3, 0.03])]
    prob = _FrequencyProblem(hb, ts, int_response, _INT_LOWER, _INT_UPPER, False, weighting)
    sol = _fit_frequency("int", prob, x0s)
    result = _frequency_result("int", prob, sol, h, hb, u_record, y_record, min_snr)
    if not delay:
        return result
    T0 = min(max(delay_phase_slope(result)[0], 0.0), max_delay(hb))
    p0 = np.array([result.parameters[n] for n in INT_NAMES])
    prob = _FrequencyProblem(hb, ts, int_response, np.r_[_INT_LOWER, 0.0], np.r_[_INT_UPPER, max_delay(hb)], True,
                             weighting)
    x0s = [np.r_[p0, T0], np.r_[p0, 0.5 * T0], np.r_[np.abs(start), T0]]
    sol = _fit_frequency("int", prob, x0s)
    return _frequency_result("int", prob, sol, h, hb, u_record, y_record, min_snr)


@_quiet
def fit_fo(
    h: Harmonics, ts: float, u_record: np.ndarray, y_record: np.ndarray, start: FitResult | None = None, *,
    delay: bool = False, min_snr: float = MIN_SNR, weighting: str = "noise",
) -> FitResult:
    """Fit H(s) = K / (s (T1 s^q1 + T2 s^q2 + 1)) [exp(-T s)], q1 in Q1_BOUNDS, q2 in Q2_BOUNDS.

    Starts from the integer fit (``start``, with the same ``delay``; computed if
    not given) at q1 = 2, q2 = 1 and from a few interior orders; keeps the lowest cost."""
    if start is None:
        start = fit_int(h, ts, u_record, y_record, delay=delay, min_snr=min_snr, weighting=weighting)
    hb = _band(h, min_snr)
    K, T1, T2 = (start.parameters[n] for n in INT_NAMES)
    lower = [1e-6, 1e-9, Q1_BOUNDS[0], 1e-6, Q2_BOUNDS[0]]
    upper = [1e4, 10.0, Q1_BOUNDS[1], 10.0, Q2_BOUNDS[1]]
    orders = ((1.999, 0.999), (1.7, 0.95), (1.5, 0.9))
    if delay:
        T0 = start.parameters.get(DELAY_NAME, 0.0)
        lower, upper = lower + [0.0], upper + [max_delay(hb)]
        x0s = [np.array([K, T1, q1, T2, q2, T]) for q1, q2 in orders for T in {T0, 0.5 * T0}]
    else:
        x0s = [np.array([K, T1, q1, T2, q2]) for q1, q2 in orders]
    prob = _FrequencyProblem(hb, ts, fo_response, lower, upper, delay, weighting)
    sol = _fit_frequency("fo", prob, x0s)
    return _frequency_result("fo", prob, sol, h, hb, u_record, y_record, min_snr)


def check_stable(result: FitResult) -> None:
    """RunFailed if the fitted model, its integrator aside, is not stable.

    tf3 and int: all coefficients positive (Routh-Hurwitz for orders 1 and 2).
    fo: no zero of T1 s^q1 + T2 s^q2 + 1 in the right half plane, counted by
    the argument principle (:func:`_fo_unstable_zeros`).
    """
    p = result.parameters
    if result.method in ("tf3", "int"):
        if not all(v > 0 for n, v in p.items() if n != DELAY_NAME):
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


def fit_run(record, method: str, *, delay: bool | str = False, min_snr: float = MIN_SNR,
            weighting: str = "noise") -> FitResult:
    """Fit ``method`` (tf3, int, fo) to a run record (pservo.store.runfile.RunRecord).

    int and fo: ``delay`` True fits a dead time T, "auto" fits one only where the
    phase asks for it (:func:`delay_asked`); ``min_snr`` sets the band (:func:`pservo.analysis.dft.noise_band`)."""
    if method not in METHODS:
        raise BadInput(f"unknown model {method!r}: expected one of {', '.join(METHODS)}")
    check_record(record, RUN_KIND[method])
    if method == "tf3":
        if delay is True:
            raise BadInput("--delay applies to the frequency models int and fo, not tf3")
        i0, i1 = _window(record)
        check_signals(record, ("reference", "position"), i0, i1)
        sig = record.signals
        result = fit_tf3(sig["reference"][i0:i1], sig["position"][i0:i1], record.ts)
        result.extra.update(window=(i0, i1), t=sig["t"][i0:i1], reference=sig["reference"][i0:i1],
                            position=sig["position"][i0:i1])
        return result
    h, u, y, ts = dft_record(record)
    result = fit_int(h, ts, u, y, delay=delay is True, min_snr=min_snr, weighting=weighting)
    result.extra.update(u=u, y=y, ts=ts)
    if delay == "auto":
        delay, with_delay = delay_asked(result, min_snr)
        if delay:
            result = with_delay
            result.extra.update(u=u, y=y, ts=ts)
    if method == "fo":
        result = fit_fo(h, ts, u, y, start=result, delay=bool(delay), min_snr=min_snr, weighting=weighting)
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
    parameters.update({f"{name}_sigma": float(v) for name, v in result.uncertainties.items() if v is not None})
    fit = {"source": str(source), "method": result.method, "J": float(result.J),
           "fit_percent": float(result.fit_percent), "points": int(result.n_points)}
    if result.on_bound:  # the value is the bound itself; such a parameter has no sigma
        fit["on_bound"] = {name: float(v) for name, v in result.on_bound.items()}
    q = result.quality
    if "harmonics" in result.extra:
        h = result.extra["harmonics"]
        fit["harmonics"] = [int(k) for k in h.k]
        fit["period_s"] = float(h.period_s)
        fit["periods"] = int(h.n_periods)
        fit["band_rad_s"] = [float(v) for v in q["band_rad_s"]]
        fit["band_rule"] = (f"harmonics from the first up to the last whose measured Y/U has a relative sigma "
                            f"below 1/{q['min_snr']:g} (of {q['harmonics_measured']} measured)")
        fit["weighting"] = q["weighting"]
        fit["cost"] = ("minimised: chi2, noise-weighted (sample maximum likelihood)" if q["weighting"] == "noise" else
                       "minimised: the paper's J (unweighted); sigmas from the harmonics' noise (sandwich)")
        fit["chi2"] = float(q["chi2"])
        fit["chi2_per_dof"] = float(q["chi2_per_dof"])
        fit["sigma_scale"] = float(q["sigma_scale"])
        fit["max_gain_error_db"] = float(q["max_gain_error_db"])
        fit["max_phase_error_deg"] = float(q["max_phase_error_deg"])
    if "whiteness" in q:
        wt = q["whiteness"]
        fit["whiteness"] = {"test": wt["test"], "lags": int(wt["lags"]), "Q": float(wt["Q"]),
                            "dof": int(wt["dof"]), "p": float(wt["p"])}
    return Model(
        tf=parse(result.expression),
        expression=result.expression,
        description=f"pservo fit: {description}",
        input={"name": "reference", "unit": "m"} if closed else {"name": "valve", "unit": "V"},
        output={"name": "position", "unit": "m"},
        parameters=parameters,
        fit=fit,
    )


def fit_run_file(run_path, method: str, out_path=None, *, delay: bool = False, min_snr: float = MIN_SNR,
                 weighting: str = "noise"):
    """Read a run file, fit, write the model file (only once the fit succeeded).

    Returns (result, model file path). Default output: ``<run>-<method>.toml``
    beside the run."""
    from pathlib import Path

    from pservo.store.modelfile import save_model_file
    from pservo.store.runfile import open_run

    run_path = Path(run_path)
    record = open_run(run_path)
    result = fit_run(record, method, delay=delay, min_snr=min_snr, weighting=weighting)
    out = Path(out_path) if out_path is not None else run_path.with_name(f"{run_path.stem}-{method}.toml")
    save_model_file(out, to_model(result, run_path.name))
    return result, out

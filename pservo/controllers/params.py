"""Controller parameters and controller files (TOML, docs/CONTRACTS.md).

A controller is a sum of terms k s^a applied to the control error:
``pid`` (Kp + Ki/s + Kd s), ``fopid`` (Kp + Ki s^-lam + Kd s^mu, Podlubny's
PI^lambda D^mu) or, as an extension, ``terms`` (any sum of k s^a, 0 < |a| < 2,
as parsed from an expression such as ``"4"`` or
``"7.609+29.365*s^-0.011+0.799*s^1.134"``).

File keys: ``type``, ``kp``, ``ki``, ``kd``, ``lam``, ``mu`` (``terms = [[k, a],
...]`` for type ``terms``), required as :data:`REQUIRED_KEYS` says (pid: the
three gains; fopid: the gains and both orders; a zero gain is written as 0),
and, with defaults, ``ts`` (s), ``u_min``, ``u_max`` (V relative to the
valve centre, default -5..+5: the whole valve range), ``derivative_on``
(``"error"``, the paper's and the default, or ``"measurement"``),
``description``, and ``[implementation]``: ``method``, ``w_low``, ``w_high``
(rad/s), ``order`` (states per fractional operator; for ``fit`` at most,
fewer where ``tolerance_db`` / ``tolerance_deg`` are already met), ``derivative_filter``
(rad/s, 0 = none), ``high_gain_cap`` (fit method), ``memory`` (samples,
Grunwald-Letnikov) and, to match the sampled loop to a known plant
(:mod:`pservo.controllers.redesign`), ``loop_plant`` (an expression),
``loop_tolerance_db`` and ``loop_t_end`` (s). See :mod:`pservo.controllers.realise` for the methods and
the defaults, chosen by measurement. A ``[realisation]`` table (the stored
design, :mod:`pservo.controllers.realisation`) is read apart; the format of
the whole file is docs/controllers.md.

Every number must be finite and in its stated range (:func:`check_number`:
gains and [implementation] numbers within 1e12 in magnitude, ``ts`` in
:data:`TS_RANGE`, orders in (0, 2), ...). This module validates only: it
imports none of the design code (realise.py, redesign.py, scipy).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from pservo.errors import BadInput
from pservo.fractional import FOTF
from pservo.store.schema import Num

#: the stated range and unit of every number of a controller file (pservo.store.schema);
#: the checks below add those between keys (lam, mu in (0, 2) for fopid, u_min < u_max, ...)
GAIN_RANGE = 1e6
RANGES = {
    "kp": Num("V/m", -GAIN_RANGE, GAIN_RANGE),
    "ki": Num("V/(m s^lam)", -GAIN_RANGE, GAIN_RANGE),
    "kd": Num("V s^mu/m", -GAIN_RANGE, GAIN_RANGE),
    "lam": Num("", -2.0, 2.0),
    "mu": Num("", -2.0, 2.0),
    "ts": Num("s", 1e-5, 0.1, why="the sample time must be 10 us .. 100 ms"),
    "u_min": Num("V", -15.0, 15.0),
    "u_max": Num("V", -15.0, 15.0),
}
IMPLEMENTATION_RANGES = {
    "w_low": Num("rad/s", 0.0, 1e7, low_open=True),
    "w_high": Num("rad/s", 0.0, 1e7, low_open=True),
    "derivative_filter": Num("rad/s", 0.0, 1e7),
    "high_gain_cap": Num("", 1.0, 1e6),
    "tolerance_db": Num("dB", 0.0, 60.0),
    "tolerance_deg": Num("deg", 0.0, 180.0),
    "loop_tolerance_db": Num("dB", 0.0, 60.0),
    "loop_t_end": Num("s", 0.0, 100.0, low_open=True),
    "order": Num("", 1, 100_000, integer=True),
    "memory": Num("samples", 0, 100_000, integer=True),
}

DEFAULT_TS = 1e-3  #: s
#: Sample times a controller file may give (s): the runner's range (pservo.protocols.files.TS_RANGE).
TS_RANGE = (1e-5, 0.1)
#: Largest magnitude of a gain or of an output limit: beyond it the numbers are a typo,
#: and products with them overflow in the design.
MAX_MAGNITUDE = 1e12
#: Most samples a loop redesign simulates (its recursion is O(n^2)).
MAX_SAMPLES = 20000
DEFAULT_U_MIN = -5.0  #: V relative to centre (valve 0 V)
DEFAULT_U_MAX = 5.0  #: V relative to centre (valve 10 V)

def parse_plant(text: str):
    """The plant of a loop redesign: a strictly proper transfer function (BadInput otherwise)."""
    from pservo.fractional import parse

    try:
        plant = parse(text)
    except BadInput as exc:
        raise BadInput(f"implementation loop_plant {text!r}: {exc}") from None
    if not plant.is_strictly_proper:
        raise BadInput(f"implementation loop_plant {text!r} must be strictly proper (a plant, not a controller)")
    return plant


def check_number(what: str, value, low: float | None = None, high: float | None = None,
                 low_open: bool = False, high_open: bool = False) -> float:
    """``value`` as a float if it is a finite real number in the stated range
    (closed unless ``*_open``), else BadInput naming ``what`` and the range."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise BadInput(f"{what} must be a finite number, got {value!r}")
    x = float(value)
    below = low is not None and (x <= low if low_open else x < low)
    above = high is not None and (x >= high if high_open else x > high)
    if below or above:
        lo = "" if low is None else ("(" if low_open else "[") + f"{low:g}"
        hi = "" if high is None else f"{high:g}" + (")" if high_open else "]")
        if low is None:
            rng = f"{'<' if high_open else '<='} {high:g}"
        elif high is None:
            rng = f"{'>' if low_open else '>='} {low:g}"
        else:
            rng = f"in {lo}, {hi}"
        raise BadInput(f"{what} must be {rng}, got {x:g}")
    return x


#: [implementation] keys that are real numbers.
FLOAT_KEYS = (
    "w_low", "w_high", "derivative_filter", "high_gain_cap", "tolerance_db", "tolerance_deg",
    "loop_tolerance_db", "loop_t_end",
)

#: Implementation methods of fractional operators (see realise.py).
METHODS = ("fit", "oustaloup", "refined-oustaloup", "grunwald-letnikov")
#: Implementation methods of the classic PID (its derivative also by a fit, if asked).
PID_METHODS = ("tustin", "fit")
TYPES = ("pid", "fopid", "terms")
#: Keys a controller file of each type must give: a gain left out is an error,
#: not a silent 0 (write a zero gain as 0).
REQUIRED_KEYS = {"pid": ("kp", "ki", "kd"), "fopid": ("kp", "ki", "kd", "lam", "mu"), "terms": ("terms",)}


@dataclass(frozen=True)
class Implementation:
    """How the operators are run per sample (see :mod:`pservo.controllers.realise`)."""

    method: str = "fit"
    w_low: float = 0.1  #: rad/s, bottom of the band where s^a is matched
    w_high: float = 300.0  #: rad/s, top of that band (must be under pi/ts)
    order: int = 8  #: states per fractional operator (fit: at most; Oustaloup: zero/pole pairs)
    tolerance_db: float = 0.02  #: fit: the fewest states whose error on the band is within this (dB)...
    tolerance_deg: float = 0.2  #: ...and this (deg); none within: ``order`` states
    derivative_filter: float = 0.0  #: rad/s, first-order roll-off of derivative terms; 0 = none
    high_gain_cap: float = 4.0  #: fit: max |H| / |(jw)^a| above the band, up to Nyquist
    memory: int = 1000  #: Grunwald-Letnikov: samples of memory (0 = full, growing: bench only)
    loop_plant: str = ""  #: the plant the implementation is matched to (redesign.py); "" = none
    loop_tolerance_db: float = 0.05  #: redesign: max |20 log |C(z)/C(jw)|| on the band, trim included
    loop_t_end: float = 1.4  #: redesign: s, the window of the step responses compared

    def operators_only(self) -> "Implementation":
        """This implementation without its loop redesign (what the operator designs depend on)."""
        defaults = Implementation()
        return replace(
            self, loop_plant="", loop_tolerance_db=defaults.loop_tolerance_db, loop_t_end=defaults.loop_t_end
        )

    def check(self, ts: float, kind: str) -> None:
        allowed = PID_METHODS if kind == "pid" else METHODS
        if self.method not in allowed:
            raise BadInput(
                f"unknown implementation method {self.method!r} for a {kind} controller (known: {', '.join(allowed)})"
            )
        for name in FLOAT_KEYS:
            check_number(f"implementation {name}", getattr(self, name), -MAX_MAGNITUDE, MAX_MAGNITUDE)
        if self.tolerance_db < 0 or self.tolerance_deg < 0:
            raise BadInput("implementation tolerances must be >= 0 (0: always use order states)")
        if not isinstance(self.loop_plant, str):
            raise BadInput(f"implementation loop_plant must be a transfer function in quotes, got {self.loop_plant!r}")
        if self.loop_plant:
            if self.loop_tolerance_db < 0:
                raise BadInput(f"implementation loop_tolerance_db must be >= 0, got {self.loop_tolerance_db}")
            if self.loop_t_end <= 0:
                raise BadInput(f"implementation loop_t_end must be > 0 s, got {self.loop_t_end}")
            parse_plant(self.loop_plant)
            if self.loop_t_end / ts + 1 > MAX_SAMPLES:
                raise BadInput(
                    f"implementation loop_t_end = {self.loop_t_end:g} s is more than {MAX_SAMPLES} samples "
                    f"at ts = {ts:g} s: shorten it"
                )
        if self.method != "tustin":
            if not (0 < self.w_low < self.w_high):
                raise BadInput(f"implementation band must satisfy 0 < w_low < w_high, got [{self.w_low}, {self.w_high}] rad/s")
            if self.w_high >= math.pi / ts:
                raise BadInput(
                    f"implementation band top w_high = {self.w_high:g} rad/s is not under the Nyquist frequency "
                    f"{math.pi / ts:g} rad/s for ts = {ts:g} s (lower w_high or the sample time)"
                )
        if self.derivative_filter < 0:
            raise BadInput(f"derivative_filter must be >= 0 rad/s (0 = none), got {self.derivative_filter}")
        if self.high_gain_cap < 1:
            raise BadInput(f"high_gain_cap must be >= 1, got {self.high_gain_cap}")
        for name, lo in (("order", 1), ("memory", 0)):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < lo or value > 100000:
                raise BadInput(f"implementation {name} must be an integer >= {lo}, got {value!r}")
        if self.method != "grunwald-letnikov" and self.order > 30:
            raise BadInput(f"implementation order must be at most 30 states per operator, got {self.order}")


#: The classic PID's implementation: trapezoidal integral, Tustin-filtered derivative.
PID_IMPLEMENTATION = Implementation(method="tustin", derivative_filter=1000.0)


@dataclass(frozen=True)
class ControllerParams:
    """Everything that defines a controller; cheap to build and to ``replace``."""

    type: str = "fopid"
    kp: float = 0.0
    ki: float = 0.0
    kd: float = 0.0
    lam: float = 1.0  #: order of the integral (s^-lam), 0 < lam < 2
    mu: float = 1.0  #: order of the derivative (s^mu), 0 < mu < 2
    terms: tuple[tuple[float, float], ...] = ()  #: type "terms": (k, a) pairs
    ts: float = DEFAULT_TS
    u_min: float = DEFAULT_U_MIN
    u_max: float = DEFAULT_U_MAX
    derivative_on: str = "error"
    implementation: Implementation | None = None  #: None: the type's default
    description: str = ""

    def __post_init__(self):
        if self.implementation is None:
            default = PID_IMPLEMENTATION if self.type == "pid" else Implementation()
            object.__setattr__(self, "implementation", default)

    def replace(self, **changes) -> "ControllerParams":
        return replace(self, **changes)

    def power_terms(self) -> list[tuple[float, float]]:
        """The controller as (k, a) pairs of k s^a (zero gains dropped, like powers merged)."""
        if self.type == "terms":
            raw = list(self.terms)
        elif self.type == "pid":
            raw = [(self.kp, 0.0), (self.ki, -1.0), (self.kd, 1.0)]
        else:
            raw = [(self.kp, 0.0), (self.ki, -self.lam), (self.kd, self.mu)]
        merged: dict[float, float] = {}
        for k, a in raw:
            merged[a] = merged.get(a, 0.0) + k
        return [(k, a) for a, k in sorted(merged.items()) if k != 0.0]

    def ideal_tf(self) -> FOTF:
        """The ideal continuous C(s) (no derivative filter, no band limits)."""
        terms = self.power_terms()
        return FOTF(terms if terms else [(0.0, 0.0)])

    def check(self) -> None:
        if self.type not in TYPES:
            raise BadInput(f"unknown controller type {self.type!r} (known: pid, fopid, terms)")
        for name in ("kp", "ki", "kd", "lam", "mu"):
            check_number(f"controller {name}", getattr(self, name), -MAX_MAGNITUDE, MAX_MAGNITUDE)
        for name in ("u_min", "u_max"):  # any finite limits (the loop redesign runs with +-1e300: none)
            check_number(f"controller {name}", getattr(self, name))
        if isinstance(self.ts, (int, float)) and not isinstance(self.ts, bool) and self.ts <= 0:
            raise BadInput(f"sample time ts must be positive, got {self.ts} s")
        check_number("controller sample time ts (s)", self.ts, *TS_RANGE)
        if self.type == "fopid":
            for name in ("lam", "mu"):
                value = getattr(self, name)
                if not 0 < value < 2:
                    raise BadInput(f"fractional order {name} = {value} is outside (0, 2)")
        if self.type == "terms":
            for k, a in self.terms:
                if not (math.isfinite(k) and math.isfinite(a)):
                    raise BadInput(f"controller term {k}*s^{a} is not finite")
                check_number(f"controller term {k}*s^{a}: the gain", k, -MAX_MAGNITUDE, MAX_MAGNITUDE)
                if a != 0 and not 0 < abs(a) < 2:
                    raise BadInput(f"controller term {k}*s^{a}: order {abs(a)} is outside (0, 2)")
        if not self.u_min < self.u_max:
            raise BadInput(f"output limits must satisfy u_min < u_max, got [{self.u_min}, {self.u_max}] V")
        if self.derivative_on not in ("error", "measurement"):
            raise BadInput(f"derivative_on must be 'error' or 'measurement', got {self.derivative_on!r}")
        if self.implementation.loop_plant and self.derivative_on != "error":
            raise BadInput("implementation loop_plant (the loop redesign) needs derivative_on = \"error\"")
        self.implementation.check(self.ts, self.type)

    # files ------------------------------------------------------------------
    def to_dict(self) -> dict:
        data: dict = {"type": self.type}
        if self.description:
            data["description"] = self.description
        if self.type == "terms":
            data["terms"] = [[float(k), float(a)] for k, a in self.terms]
        else:
            data.update(kp=float(self.kp), ki=float(self.ki), kd=float(self.kd))
            if self.type == "fopid":
                data.update(lam=float(self.lam), mu=float(self.mu))
        data.update(ts=float(self.ts), u_min=float(self.u_min), u_max=float(self.u_max), derivative_on=self.derivative_on)
        impl = asdict(self.implementation)
        if not impl["loop_plant"]:  # no loop redesign: its settings mean nothing
            for key in ("loop_plant", "loop_tolerance_db", "loop_t_end"):
                del impl[key]
        data["implementation"] = impl
        return data

    @classmethod
    def from_dict(cls, data: dict, source: str = "controller") -> "ControllerParams":
        """From a parsed controller file; BadInput naming the file and key on any problem."""
        if not isinstance(data, dict):
            raise BadInput(f"{source}: not a table of keys")
        known = {"type", "description", "kp", "ki", "kd", "lam", "mu", "terms", "ts", "u_min", "u_max", "derivative_on", "implementation",
                 "realisation"}  # [realisation]: the stored design (pservo.controllers.realisation), read apart
        unknown = sorted(set(data) - known)
        if unknown:
            raise BadInput(f"{source}: unknown key(s) {', '.join(unknown)}")
        kind = data.get("type")
        if kind not in TYPES:
            raise BadInput(f"{source}: 'type' must be \"pid\" or \"fopid\" (or \"terms\"), got {kind!r}")
        impl_data = data.get("implementation", {})
        if not isinstance(impl_data, dict):
            raise BadInput(f"{source}: [implementation] must be a table")
        base_impl = PID_IMPLEMENTATION if kind == "pid" else Implementation()
        impl_known = set(asdict(base_impl))
        bad = sorted(set(impl_data) - impl_known)
        if bad:
            raise BadInput(f"{source}: unknown [implementation] key(s) {', '.join(bad)}")
        for name, spec in IMPLEMENTATION_RANGES.items():  # a file's numbers: finite, in range
            if name in impl_data:
                spec.check(impl_data[name], name, f"{source} [implementation]")
        impl_values = dict(impl_data)
        for name in FLOAT_KEYS:
            if isinstance(impl_values.get(name), int) and not isinstance(impl_values.get(name), bool):
                impl_values[name] = float(impl_values[name])
        impl = replace(base_impl, **impl_values)
        values = {k: data[k] for k in ("kp", "ki", "kd", "lam", "mu", "ts", "u_min", "u_max") if k in data}
        for k, v in values.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise BadInput(f"{source}: {k} must be a number, got {v!r}")
            values[k] = float(RANGES[k].check(v, k, source))
        terms: tuple = ()
        if kind == "terms" and "terms" in data:
            raw = data["terms"]
            if not isinstance(raw, list) or not raw or not all(
                isinstance(t, list) and len(t) == 2 and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in t)
                for t in raw
            ):
                raise BadInput(f"{source}: 'terms' must be a list of [k, a] number pairs")
            terms = tuple((RANGES["kp"].check(k, "terms gain", source), Num("").check(a, "terms order", source))
                          for k, a in raw)
        elif "terms" in data:
            raise BadInput(f"{source}: 'terms' is only for type \"terms\"")
        if kind == "terms" and any(k in data for k in ("kp", "ki", "kd", "lam", "mu")):
            extra = [k for k in ("kp", "ki", "kd", "lam", "mu") if k in data]
            raise BadInput(f"{source}: a terms controller takes its gains from 'terms', not {', '.join(extra)}")
        if kind == "pid" and ("lam" in data or "mu" in data):
            raise BadInput(f"{source}: a pid controller has no 'lam' or 'mu' (use type = \"fopid\")")
        missing = [k for k in REQUIRED_KEYS[kind] if k not in data]
        if missing:
            raise BadInput(
                f"{source}: missing key{'s' if len(missing) > 1 else ''} {', '.join(repr(k) for k in missing)}: "
                f"a {kind} controller needs {', '.join(REQUIRED_KEYS[kind])}"
                + (" (write a zero gain as 0)" if kind != "terms" else "")
            )
        # (the ranges are the file's: the library may go beyond, e.g. redesign.py's unclamped u_min/u_max)
        params = cls(
            type=kind,
            terms=terms,
            derivative_on=data.get("derivative_on", "error"),
            implementation=impl,
            description=str(data.get("description", "")),
            **values,
        )
        try:
            params.check()
        except BadInput as exc:
            raise BadInput(f"{source}: {exc}") from None
        return params


def params_from_terms(tf: FOTF, ts: float = DEFAULT_TS, text: str = "") -> ControllerParams:
    """Parameters of a controller given as a sum of terms k s^a; BadInput if it is not one."""
    if len(tf.den) != 1:
        raise BadInput(f"controller {text or tf} is not a sum of terms k*s^a (it has a denominator)")
    cd, ed = tf.den[0]
    terms = tuple((cn / cd, en - ed) for cn, en in tf.num)
    for k, a in terms:
        if a != 0 and not 0 < abs(a) < 2:
            raise BadInput(f"controller {text or tf}: term {k:g}*s^{a:g} has an order outside (0, 2)")
    if not terms:
        terms = ((0.0, 0.0),)
    # the fopid shape (at most one integral and one derivative term) is kept as fopid
    ints = [(k, a) for k, a in terms if a < 0]
    ders = [(k, a) for k, a in terms if a > 0]
    props = [k for k, a in terms if a == 0]
    if len(ints) <= 1 and len(ders) <= 1:
        return ControllerParams(
            type="fopid",
            kp=props[0] if props else 0.0,
            ki=ints[0][0] if ints else 0.0,
            lam=-ints[0][1] if ints else 1.0,
            kd=ders[0][0] if ders else 0.0,
            mu=ders[0][1] if ders else 1.0,
            ts=ts,
            description=text,
        )
    return ControllerParams(type="terms", terms=terms, ts=ts, description=text)


def load_controller_params(path: Path) -> ControllerParams:
    from pservo.store.modelfile import read_toml

    return ControllerParams.from_dict(read_toml(Path(path), "controller"), f"controller file {path}")


def save_controller_params(path: Path, params: ControllerParams) -> None:
    from pservo.store.modelfile import write_toml

    params.check()
    write_toml(Path(path), params.to_dict())

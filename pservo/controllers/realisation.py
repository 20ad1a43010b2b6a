"""A controller's discrete realisation, designed once and kept.

The realisation of a controller is everything its real-time filter runs on:
the coefficients of every operator s^a (first-order sections ``r``, ``c``,
``gain``, the trapezoidal accumulator flag; Grunwald-Letnikov weights), the
loop redesign's gain trim (:mod:`pservo.controllers.redesign`), the errors of
the whole C(z) against C(jw) on the design band, the sample time, and the
hash of everything it was designed from. Designing it means least-squares
fits and a one-dimensional search (seconds); building a controller from it
means reading numbers (microseconds): :func:`design` is the one explicit
step (``pservo design``), :func:`from_table` the everyday one.

The hash (:func:`design_hash`) is the SHA-256 of the canonical JSON of the
controller's parameters (type, gains and orders, ``ts``, ``derivative_on``,
the whole ``[implementation]`` table, the loop plant included) and of
:data:`DESIGN_VERSION`. Output limits and the description do not enter the
design and not the hash: a controller file may change them and keep its
realisation. Any other change (a gain, an order, ``--ts``, the band, the loop
plant, a new design algorithm) gives another hash, and the stored
realisation is not used.

Where a realisation is kept:

* in the controller file, as its ``[realisation]`` table (written by
  ``pservo design``; :func:`to_table`, :func:`from_table`; docs/controllers.md);
* in a per-user cache keyed by the hash (:func:`cache_dir`), filled by the
  first run of a controller that carries none (or a stale one), so that a
  controller is never designed twice on one machine.

Numbers are stored as Python's ``repr`` of each float (tomli_w), which
tomllib reads back to the same float: a stored realisation is bit-exact.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path

from pservo.controllers.params import ControllerParams, check_number
from pservo.errors import BadInput, PservoNote

#: Version of pservo's design algorithm (realise.py, redesign.py, approx.fit_power):
#: raise it whenever a design would give other coefficients, so that stored
#: realisations of the old algorithm are designed afresh.
DESIGN_VERSION = 1

#: ``ControllerParams`` fields that do not enter a design (nor the hash).
NOT_DESIGNED_FROM = ("u_min", "u_max", "description")

SOURCES = ("stored", "cached", "designed")


class RealisationNote(PservoNote):
    """A controller was designed at load (no stored realisation, or a stale one).

    The library never prints: it warns, and the CLI prints the note and its
    ``hint`` (how to store the realisation). Attributes: ``reason`` ("missing"
    or "stale"), ``seconds`` (the design's wall time), ``cache_path`` (where it
    was kept, or None), ``spec`` (the controller as given), ``ts`` (the sample
    time override, or None)."""

    def __init__(self, message: str, reason: str, seconds: float, cache_path: Path | None,
                 spec: str = "", ts: float | None = None):
        super().__init__(message)
        self.reason, self.seconds, self.cache_path, self.spec, self.ts = reason, seconds, cache_path, spec, ts
        if spec:
            expression = not spec.endswith(".toml") and (any(ch in spec for ch in "*+/^ ") or
                                                         spec.replace(".", "").isdigit())
            stem = "controller" if expression else (spec[: -len(".toml")] if spec.endswith(".toml") else spec)
            # another sample time: a file of its own (in place would change the file's ts)
            target = f"{stem}-{ts:g}s.toml" if ts is not None else f"{stem}.toml"
            ts_opt = f" --ts {ts:g}" if ts is not None else ""
            self.hint = f"store it in a controller file: pservo design {spec}{ts_opt} -o {target}"


@dataclass(frozen=True)
class Realisation:
    """A designed controller's coefficients and what they were measured to do."""

    hash: str
    ts: float
    gain_trim: float  #: the loop redesign's factor on every term (1 without loop_plant)
    operators: tuple  #: OperatorDesign per term k s^a, a != 0, in increasing order of a
    band: tuple[float, float]  #: rad/s, where max_mag_db / max_phase_deg were measured
    max_mag_db: float  #: max |20 log10 |C(z)/C(jw)|| on the band (trim included)
    max_phase_deg: float  #: max |arg C(z) - arg C(jw)| on the band (deg)
    loop_match: object = None  #: redesign.LoopMatch, or None without loop_plant
    version: int = DESIGN_VERSION
    source: str = "designed"  #: "stored" (the file's), "cached" (the user cache's) or "designed" (now)

    @property
    def states(self) -> int:
        return sum(op.states for op in self.operators)

    def summary(self) -> dict:
        """What a run file records of the realisation it ran (JSON-able, small)."""
        data = {
            "hash": self.hash,
            "version": self.version,
            "source": self.source,
            "ts": self.ts,
            "gain_trim": self.gain_trim,
            "band": list(self.band),
            "max_mag_db": self.max_mag_db,
            "max_phase_deg": self.max_phase_deg,
            "operators": [_operator_summary(op) for op in self.operators],
        }
        return data


# the hash ---------------------------------------------------------------------
def designed_from(params: ControllerParams) -> dict:
    """The canonical description of what a design depends on (see the module doc)."""
    data = params.to_dict()
    for key in NOT_DESIGNED_FROM:
        data.pop(key, None)
    return {"controller": data, "design_version": DESIGN_VERSION}


def design_hash(params: ControllerParams) -> str:
    text = json.dumps(designed_from(params), sort_keys=True, separators=(",", ":"), allow_nan=False)
    return "sha256:" + hashlib.sha256(text.encode()).hexdigest()


# designing ----------------------------------------------------------------------
def design(params: ControllerParams) -> Realisation:
    """Design ``params``' realisation (the fits and the loop redesign: seconds)."""
    import numpy as np

    from pservo.controllers.sumofpowers import SumOfPowersController

    params.check()
    ctrl = SumOfPowersController(params)
    ops = tuple(op.design for op in ctrl.operators)
    impl = params.implementation
    top = min(impl.w_high, 0.99 * math.pi / params.ts)
    low = min(impl.w_low, top / 10.0)
    w = np.logspace(math.log10(low), math.log10(top), 400)
    with np.errstate(all="ignore"):
        ratio = ctrl.discrete_freqresp(w) / params.ideal_tf().freqresp(w)
        mag = np.abs(20.0 * np.log10(np.abs(ratio)))
        phase = np.abs(np.degrees(np.angle(ratio)))
    ok = np.isfinite(mag) & np.isfinite(phase)  # C(jw) = 0 somewhere (or C = 0): no relative error there
    return Realisation(
        hash=design_hash(params),
        ts=float(params.ts),
        gain_trim=float(ctrl.gain_trim),
        operators=ops,
        band=(float(low), float(top)),
        max_mag_db=float(np.max(mag[ok])) if ok.any() else 0.0,
        max_phase_deg=float(np.max(phase[ok])) if ok.any() else 0.0,
        loop_match=ctrl.loop_match,
        source="designed",
    )


def needs_optimising(params: ControllerParams) -> bool:
    """Whether designing ``params`` runs an optimiser (a fit or the loop redesign),
    rather than closed formulas (tustin, Oustaloup, Grunwald-Letnikov, no operators)."""
    impl = params.implementation
    if impl.loop_plant:
        return True
    # the fit method fits the rest of every order (a + 1 under an accumulator, a <= -1)
    return impl.method == "fit" and any((a + 1.0 if a <= -1 else a) != 0.0 for _, a in params.power_terms() if a != 0)


# tables (TOML) ------------------------------------------------------------------
def to_table(real: Realisation) -> dict:
    """The ``[realisation]`` table of a controller file (tomli_w-able; floats exact)."""
    table: dict = {
        "version": int(real.version),
        "hash": real.hash,
        "ts": float(real.ts),
        "gain_trim": float(real.gain_trim),
        "band": [float(x) for x in real.band],
        "max_mag_db": float(real.max_mag_db),
        "max_phase_deg": float(real.max_phase_deg),
    }
    if real.loop_match is not None:
        m = real.loop_match
        table["loop_match"] = {
            "plant": m.plant,
            "gain": float(m.gain),
            "gap_max_before": float(m.gap_max_before),
            "gap_max_after": float(m.gap_max_after),
            "gap_l2_before": float(m.gap_l2_before),
            "gap_l2_after": float(m.gap_l2_after),
            "t_end": float(m.t_end),
            "trim_range_db": [float(x) for x in m.trim_range_db],
        }
    table["operators"] = [_operator_table(op) for op in real.operators]
    return table


def _operator_table(op) -> dict:
    data: dict = {"a": float(op.a), "kind": op.kind}
    if op.kind == "gl":
        data["full_memory"] = bool(op.full_memory)
        data["weights"] = [float(x) for x in op.gl_weights]
        return data
    data["gain"] = float(op.gain)
    data["integrator"] = bool(op.integrator)
    data["r"] = [float(x) for x in op.r]
    data["c"] = [float(x) for x in op.c]
    if op.max_mag_db is not None:
        data["max_mag_db"] = float(op.max_mag_db)
        data["max_phase_deg"] = float(op.max_phase_deg)
    return data


def _operator_summary(op) -> dict:
    if op.kind == "gl":  # the weights follow from a, ts and memory (and may be long)
        return {"a": op.a, "kind": "gl", "full_memory": op.full_memory, "weights": len(op.gl_weights)}
    return _operator_table(op)


def _expected_orders(params: ControllerParams) -> list[float]:
    terms = params.power_terms()
    return [a for k, a in terms if a < 0] + [a for k, a in terms if a > 0]


def from_table(data, params: ControllerParams, where: str, source: str = "stored") -> Realisation:
    """A realisation from its table, checked against ``params`` (the hash and the
    operators' orders) and in itself (finite numbers, stable sections).
    Returns None if the hash or the version does not match (the table is stale);
    BadInput, naming ``where``, if the table is malformed."""
    from pservo.controllers.realise import OperatorDesign

    def bad(what: str) -> BadInput:
        return BadInput(f"{where}: {what} (run pservo design to write it afresh)")

    if not isinstance(data, dict):
        raise bad("[realisation] must be a table")
    known = {"version", "hash", "ts", "gain_trim", "band", "max_mag_db", "max_phase_deg", "loop_match", "operators"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise bad(f"unknown [realisation] key(s) {', '.join(unknown)}")
    missing = sorted({"version", "hash", "ts", "gain_trim", "band", "max_mag_db", "max_phase_deg", "operators"} - set(data))
    if missing:
        raise bad(f"[realisation] lacks {', '.join(missing)}")
    version = data["version"]
    if isinstance(version, bool) or not isinstance(version, int):
        raise bad(f"[realisation] version must be an integer, got {version!r}")
    if not isinstance(data["hash"], str):
        raise bad("[realisation] hash must be a string")
    if version != DESIGN_VERSION or data["hash"] != design_hash(params):
        return None

    def num(key, value, low=None, high=None, low_open=False, high_open=False):
        try:
            return check_number(f"[realisation] {key}", value, low, high, low_open, high_open)
        except BadInput as exc:
            raise bad(str(exc)) from None

    def nums(key, value, length=None, **rng):
        if not isinstance(value, list) or (length is not None and len(value) != length):
            raise bad(f"[realisation] {key} must be a list of {length or 'some'} numbers")
        return tuple(num(f"{key}[{i}]", x, **rng) for i, x in enumerate(value))

    ts = num("ts", data["ts"], 0.0, low_open=True)
    if ts != params.ts:
        raise bad(f"[realisation] ts = {ts:g} s is not the controller's {params.ts:g} s")
    trim = num("gain_trim", data["gain_trim"], 0.0, low_open=True)
    band = nums("band", data["band"], 2, low=0.0, low_open=True)
    errors = num("max_mag_db", data["max_mag_db"], 0.0), num("max_phase_deg", data["max_phase_deg"], 0.0)
    orders = _expected_orders(params)
    raw_ops = data["operators"]
    if not isinstance(raw_ops, list) or len(raw_ops) != len(orders):
        raise bad(f"[realisation] must have {len(orders)} operator(s), one per term k*s^a with a != 0")
    ops = []
    for i, (op, a) in enumerate(zip(raw_ops, orders)):
        key = f"operators[{i}]"
        if not isinstance(op, dict):
            raise bad(f"[realisation] {key} must be a table")
        if op.get("a") != a:
            raise bad(f"[realisation] {key} is for s^{op.get('a')!r}, the controller's term is s^{a!r}")
        kind = op.get("kind")
        if kind == "gl":
            allowed = {"a", "kind", "full_memory", "weights"}
            if not isinstance(op.get("full_memory"), bool):
                raise bad(f"[realisation] {key} full_memory must be true or false")
            weights = nums(f"{key}.weights", op.get("weights"))
            if not weights:
                raise bad(f"[realisation] {key}.weights is empty")
            design_ = OperatorDesign(a, ts, "gl", gl_weights=weights, full_memory=op["full_memory"])
        elif kind == "sections":
            allowed = {"a", "kind", "gain", "integrator", "r", "c", "max_mag_db", "max_phase_deg"}
            if not isinstance(op.get("integrator"), bool):
                raise bad(f"[realisation] {key} integrator must be true or false")
            if (a <= -1) != op["integrator"]:
                raise bad(f"[realisation] {key}: s^{a:g} {'needs' if a <= -1 else 'has no'} accumulator")
            gain = num(f"{key}.gain", op.get("gain"))
            c = nums(f"{key}.c", op.get("c"), low=0.0, high=2.0, low_open=True, high_open=True)  # |pole| < 1
            r = nums(f"{key}.r", op.get("r"), len(c))
            errs = {}
            if "max_mag_db" in op or "max_phase_deg" in op:
                errs = {"max_mag_db": num(f"{key}.max_mag_db", op.get("max_mag_db"), 0.0),
                        "max_phase_deg": num(f"{key}.max_phase_deg", op.get("max_phase_deg"), 0.0)}
            design_ = OperatorDesign(a, ts, "sections", gain, r, c, op["integrator"], **errs)
        else:
            raise bad(f"[realisation] {key} kind must be \"sections\" or \"gl\", got {kind!r}")
        extra = sorted(set(op) - allowed)
        if extra:
            raise bad(f"[realisation] {key}: unknown key(s) {', '.join(extra)}")
        ops.append(design_)
    match = None
    if params.implementation.loop_plant:
        lm = data.get("loop_match")
        if not isinstance(lm, dict):
            raise bad("[realisation] lacks its loop_match table (the controller names a loop_plant)")
        from pservo.controllers.redesign import LoopMatch

        fields = ("gap_max_before", "gap_max_after", "gap_l2_before", "gap_l2_after")
        extra = sorted(set(lm) - {"plant", "gain", "t_end", "trim_range_db", *fields})
        if extra:
            raise bad(f"[realisation] loop_match: unknown key(s) {', '.join(extra)}")
        if lm.get("plant") != params.implementation.loop_plant:
            raise bad("[realisation] loop_match plant is not the controller's loop_plant")
        gain = num("loop_match.gain", lm.get("gain"), 0.0, low_open=True)
        if gain != trim:
            raise bad("[realisation] loop_match gain is not gain_trim")
        match = LoopMatch(
            lm["plant"], gain, *(num(f"loop_match.{f}", lm.get(f), 0.0) for f in fields),
            num("loop_match.t_end", lm.get("t_end"), 0.0, low_open=True),
            nums("loop_match.trim_range_db", lm.get("trim_range_db"), 2),
        )
    elif "loop_match" in data:
        raise bad("[realisation] has a loop_match but the controller names no loop_plant")
    elif trim != 1.0:
        raise bad("[realisation] gain_trim must be 1 without a loop_plant")
    return Realisation(data["hash"], ts, trim, tuple(ops), band, errors[0], errors[1], match, version, source)


# the per-user cache ---------------------------------------------------------------
def cache_dir() -> Path:
    """Where designed realisations are kept per user: ``$PSERVO_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/pservo/realisations``, else ``~/.cache/pservo/realisations``."""
    explicit = os.environ.get("PSERVO_CACHE_DIR")
    if explicit:
        return Path(explicit)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "pservo" / "realisations"


def _cache_path(h: str) -> Path:
    return cache_dir() / (h.split(":", 1)[-1] + ".toml")


def cache_load(params: ControllerParams) -> Realisation | None:
    """The cached realisation of ``params``, or None (none, unreadable, or not this one's)."""
    import tomllib

    path = _cache_path(design_hash(params))
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
        return from_table(data.get("realisation"), params, f"cached realisation {path}", source="cached")
    except (OSError, ValueError, UnicodeDecodeError):  # BadInput and TOMLDecodeError are ValueErrors
        return None  # a damaged entry is designed again and overwritten


def cache_store(real: Realisation) -> Path | None:
    """Keep ``real`` in the cache (atomically); its path, or None if it cannot be written."""
    import tomli_w

    path = _cache_path(real.hash)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as fh:
            tomli_w.dump({"realisation": to_table(real)}, fh)
        os.replace(tmp, path)
        return path
    except OSError:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        return None


# loading ----------------------------------------------------------------------------
def realise(params: ControllerParams, stored=None, where: str = "controller", cache: bool = True,
            spec: str = "", ts: float | None = None) -> Realisation:
    """The realisation of ``params``: the stored table if it matches, else the
    cached one, else designed now; a design that ran an optimiser is cached and
    a RealisationNote warning says so (reason "stale": the stored table is for
    other parameters; "missing": there was none)."""
    import warnings

    stale = False
    if stored is not None:
        real = from_table(stored, params, where)
        if real is not None:
            return real
        stale = True
    if cache:
        real = cache_load(params)
        if real is not None:
            return real
    t0 = time.perf_counter()
    real = design(params)
    seconds = time.perf_counter() - t0
    path = cache_store(real) if cache and needs_optimising(params) else None
    if needs_optimising(params):  # a closed-form design (tustin, Oustaloup, GL) is as quick as reading one
        what = "its stored realisation is for other parameters" if stale else "it has no stored realisation"
        kept = f"; kept in {path}" if path is not None else ""
        warnings.warn(
            RealisationNote(f"{where}: {what}: designed in {seconds:.1f} s{kept}",
                            "stale" if stale else "missing", seconds, path, spec, ts),
            stacklevel=2,
        )
    return real


# writing into a controller file ----------------------------------------------------------
_HEADER = re.compile(r"^\s*\[\[?\s*([A-Za-z0-9_.\-]+)\s*\]\]?\s*(#.*)?$")
_ROOT_TS = re.compile(r"^\s*ts\s*=")


def _is_realisation(name: str) -> bool:
    return name == "realisation" or name.startswith("realisation.")


def strip_realisation(text: str) -> str:
    """``text`` (a controller file) without its [realisation] tables."""
    out, inside = [], False
    for line in text.splitlines(keepends=True):
        m = _HEADER.match(line)
        if m:
            inside = _is_realisation(m.group(1))
        if not inside:
            out.append(line)
    return "".join(out).rstrip() + "\n"


def _with_ts(text: str, ts: float) -> str:
    """``text`` whose root table says ``ts = <ts>`` (replaced, or added before the first table)."""
    lines = text.splitlines(keepends=True)
    for i, line in enumerate(lines):
        if _HEADER.match(line):
            lines.insert(i, f"ts = {ts!r}\n")
            return "".join(lines)
        if _ROOT_TS.match(line):
            lines[i] = f"ts = {ts!r}\n"
            return "".join(lines)
    return text.rstrip() + f"\nts = {ts!r}\n"


def controller_file_text(params: ControllerParams, real: Realisation, source_text: str | None) -> str:
    """A controller file's text: ``source_text`` (comments and layout kept; None:
    written from ``params``) with ``params.ts`` and ``real`` as its [realisation]
    table, in place of any it had. Checked by reading it back."""
    import tomllib

    import tomli_w

    if source_text is None:
        body = tomli_w.dumps(params.to_dict())
    else:
        body = strip_realisation(source_text)
        try:
            file_ts = tomllib.loads(body).get("ts")
        except tomllib.TOMLDecodeError as exc:
            raise BadInput(f"the controller file is not TOML: {exc}") from None
        if file_ts != params.ts:
            body = _with_ts(body, params.ts)
    block = (
        "\n[realisation]\n"
        f"# Written by `pservo design` (design algorithm {real.version}): the discrete filter this\n"
        "# controller runs, so that loading it designs nothing. The hash is of everything above\n"
        "# that the design depends on (all but u_min, u_max, description): edit those and the\n"
        "# controller is designed afresh at load (and says so) until `pservo design` is run again.\n"
        "# Numbers are exact (shortest repr); docs/controllers.md describes every key.\n"
    )
    table = tomli_w.dumps({"realisation": to_table(real)})
    assert table.startswith("[realisation]\n")
    text = body.rstrip() + "\n" + block + table[len("[realisation]\n"):]
    back = tomllib.loads(text)
    again = ControllerParams.from_dict(back, "written controller file")
    if again.to_dict() != params.to_dict() or from_table(back.get("realisation"), again, "written") is None:
        raise BadInput("the controller file could not be rewritten with its realisation (its layout is unusual): "
                       "write it from the parameters instead")
    return text

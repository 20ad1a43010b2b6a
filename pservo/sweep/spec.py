"""Sweep files (TOML): what to run, over which population (docs/sweep.md).

A sweep file names the device, the controllers, the references and the
parameters to vary; :func:`load_spec` checks all of it before anything runs
(BadInput, one line, naming the key). The smallest sweep file::

    device = "model:H"
    controllers = ["pid-study"]
    references = ["sine", "step"]
    samples = 3
    seed = 1
    [vary.kp]
    dist = "grid"
    values = [5.0, 6.786, 8.0]

Keys: ``device`` (``sim`` or ``model:SPEC``), ``rig`` (rig file, relative to
the sweep file; default the shipped one of the device), ``controllers``
(shipped names, controller files relative to the sweep file, or expressions),
``references`` (names of the track protocol's tables; default all four),
``protocol`` (a track protocol name or file), ``ts`` (s), ``engine``
(``track``, the default: every row is a ``pservo track`` run; ``loopsim``:
the tuner's compiled loop, model devices only, from rest on the reference
without the approach, about 100 times faster), ``samples`` (draws
per grid point, default 1), ``seed`` (default 0), ``[sim]`` / ``[model]``
(fixed overrides of the rig file's section) and ``[vary.NAME]``.

A name in ``[vary]`` is a parameter of the device (any ``[sim]`` parameter
of the simulated rig, or ``initial_position_m``, ``cold_state``; for a model
device ``noise_m``, ``quantisation_m``, ``initial_position_m``, ``plant_gain``, a
factor on the model, and ``plant_time_scale`` k: the model H(k s)) or a controller parameter (``kp``,
``ki``, ``kd``, ``lam`` or ``lambda``, ``mu``), for every controller, or for
one: ``"pid-study.kp"``. Each has ``dist``:

- ``grid``: ``values = [...]``; the grids multiply (every combination);
- ``normal``: ``mean``, ``std``;
- ``uniform``: ``low``, ``high``;
- ``lognormal``: ``mean``, ``std`` of the variable itself (not of its log);

and optional ``bounds = [lo, hi]``: draws outside are redrawn (a truncated
distribution). Random draws are ``samples`` per grid point.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from pservo.errors import BadInput

DISTRIBUTIONS = ("grid", "normal", "uniform", "lognormal")
CONTROLLER_PARAMS = ("kp", "ki", "kd", "lam", "mu")
#: accepted spellings of controller parameters
CONTROLLER_ALIASES = {"lambda": "lam"}
MODEL_PARAMS = ("noise_m", "quantisation_m", "initial_position_m", "plant_gain", "plant_time_scale")
SIM_OPTIONS = ("initial_position_m", "cold_state")
TOP_KEYS = {"device", "rig", "controllers", "references", "protocol", "ts", "samples", "seed", "sim", "model",
            "vary", "description", "engine"}
#: track: each row is a `pservo track` run (exact); loopsim: the tuner's compiled loop (model devices, fast)
ENGINES = ("track", "loopsim")
MAX_ROWS = 10_000_000


@dataclass(frozen=True)
class Variation:
    name: str  #: as written in the file (the column name in the results)
    target: str  #: "device" or "controller"
    param: str  #: the parameter (controller: kp, ki, kd, lam, mu)
    controller: str | None  #: only this controller (None: every one)
    dist: str
    values: tuple = ()
    mean: float = math.nan
    std: float = math.nan
    low: float = math.nan
    high: float = math.nan
    bounds: tuple = (-math.inf, math.inf)

    def to_dict(self) -> dict:
        d = {"name": self.name, "dist": self.dist}
        if self.dist == "grid":
            d["values"] = list(self.values)
        elif self.dist == "uniform":
            d.update(low=self.low, high=self.high)
        else:
            d.update(mean=self.mean, std=self.std)
        if self.bounds != (-math.inf, math.inf):
            d["bounds"] = list(self.bounds)
        return d


@dataclass(frozen=True)
class SweepSpec:
    device: str
    rig: str | None
    controllers: tuple  #: specs as resolvable by pservo.controllers (files made absolute)
    controller_names: tuple  #: as written (column values in the results)
    references: tuple
    protocol: str | None
    ts: float | None
    samples: int
    seed: int
    sim: dict = field(default_factory=dict)
    model: dict = field(default_factory=dict)
    vary: tuple = ()  #: Variation, in file order
    source: str = ""  #: the file read
    engine: str = "track"

    @property
    def device_kind(self) -> str:
        return "sim" if self.device == "sim" else "model"

    def to_dict(self) -> dict:
        """Plain data (JSON): what the workers get and the results file records."""
        return {
            "device": self.device, "rig": self.rig, "controllers": list(self.controllers),
            "controller_names": list(self.controller_names), "references": list(self.references),
            "protocol": self.protocol, "ts": self.ts, "samples": self.samples, "seed": self.seed,
            "sim": dict(self.sim), "model": dict(self.model), "vary": [v.to_dict() for v in self.vary],
            "source": self.source, "engine": self.engine,
        }

    def fingerprint(self) -> str:
        """SHA-256 of what determines the results (not the file's path): --resume checks it."""
        d = self.to_dict()
        d.pop("source")
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()

    @classmethod
    def from_dict(cls, d: dict) -> "SweepSpec":
        return parse_spec(d, Path(d.get("source") or "."), resolved=True)


def _number(table: dict, key: str, where: str, positive: bool = False) -> float:
    if key not in table:
        raise BadInput(f"{where}: missing {key}")
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise BadInput(f"{where}: {key} must be a finite number, not {value!r}")
    if positive and value <= 0:
        raise BadInput(f"{where}: {key} must be positive, not {value!r}")
    return float(value)


def _device_params(device: str) -> set:
    if device == "sim":
        from dataclasses import fields

        from pservo.devices.sim.params import SimParams

        return {f.name for f in fields(SimParams)} - {"name"} | set(SIM_OPTIONS)
    return set(MODEL_PARAMS)


def _variation(name: str, table, device: str, controller_names: tuple, where: str) -> Variation:
    if not isinstance(table, dict):
        raise BadInput(f"{where}: must be a table with dist = \"grid\" | \"normal\" | \"uniform\" | \"lognormal\"")
    dist = table.get("dist")
    if dist not in DISTRIBUTIONS:
        raise BadInput(f"{where}: dist must be one of {', '.join(DISTRIBUTIONS)}, not {dist!r}")
    allowed = {"dist", "bounds", "values"} if dist == "grid" else (
        {"dist", "bounds", "low", "high"} if dist == "uniform" else {"dist", "bounds", "mean", "std"})
    unknown = set(table) - allowed
    if unknown:
        raise BadInput(f"{where}: unknown key(s) {', '.join(sorted(unknown))} for dist = {dist!r} "
                       f"(valid: {', '.join(sorted(allowed))})")
    controller, param = None, name
    if "." in name:
        controller, param = name.rsplit(".", 1)
        if controller not in controller_names:
            raise BadInput(f"{where}: {controller!r} is not one of the controllers ({', '.join(controller_names)})")
    param = CONTROLLER_ALIASES.get(param, param)
    if param in CONTROLLER_PARAMS:
        target = "controller"
    elif controller is None and param in _device_params(device):
        target = "device"
    else:
        valid = sorted(_device_params(device) | set(CONTROLLER_PARAMS))
        raise BadInput(f"{where}: {name!r} is neither a parameter of the {device} device nor a controller parameter "
                       f"(valid: {', '.join(valid)})")
    bounds = (-math.inf, math.inf)
    if "bounds" in table:
        b = table["bounds"]
        if (not isinstance(b, list) or len(b) != 2
                or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in b) or not b[0] < b[1]):
            raise BadInput(f"{where}: bounds must be [low, high] with low < high, not {b!r}")
        bounds = (float(b[0]), float(b[1]))
    kw = {}
    if dist == "grid":
        values = table.get("values")
        if (not isinstance(values, list) or not values
                or any(isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) for x in values)):
            raise BadInput(f"{where}: values must be a non-empty list of finite numbers")
        if any(not bounds[0] <= x <= bounds[1] for x in values):
            raise BadInput(f"{where}: a grid value lies outside the bounds {list(bounds)}")
        kw["values"] = tuple(float(x) for x in values)
    elif dist == "uniform":
        kw["low"], kw["high"] = _number(table, "low", where), _number(table, "high", where)
        if not kw["low"] < kw["high"]:
            raise BadInput(f"{where}: need low < high")
        if kw["high"] <= bounds[0] or kw["low"] >= bounds[1]:
            raise BadInput(f"{where}: the bounds {list(bounds)} exclude the whole range [low, high]")
    else:
        kw["mean"] = _number(table, "mean", where, positive=(dist == "lognormal"))
        kw["std"] = _number(table, "std", where, positive=True)
        if dist == "lognormal" and bounds[1] <= 0:
            raise BadInput(f"{where}: a lognormal variable is positive; the bounds {list(bounds)} exclude it")
    return Variation(name=name, target=target, param=param, controller=controller, dist=dist, bounds=bounds, **kw)


def _resolve_controller(spec, base: Path, where: str) -> str:
    from pservo.controllers import SHIPPED_CONTROLLERS

    if not isinstance(spec, str) or not spec.strip():
        raise BadInput(f"{where}: a controller is a shipped name, a controller file or an expression, not {spec!r}")
    text = spec.strip()
    if text in SHIPPED_CONTROLLERS:
        return text
    path = Path(text) if Path(text).is_absolute() else base / text
    if text.endswith(".toml"):
        if not path.is_file():
            raise BadInput(f"{where}: no controller file {path}")
        return str(path.resolve())
    if path.is_file():
        return str(path.resolve())
    return text


def parse_spec(data: dict, source: Path, resolved: bool = False) -> SweepSpec:
    """A SweepSpec from the parsed TOML table ``data`` of the file ``source``
    (paths in it are relative to the file's folder)."""
    where = str(source)
    base = source.parent if not resolved else Path(".")
    unknown = set(data) - TOP_KEYS - ({"controller_names", "source", "_fingerprint"} if resolved else set())
    if unknown:
        raise BadInput(f"{where}: unknown key(s) {', '.join(sorted(unknown))} (valid: {', '.join(sorted(TOP_KEYS))})")
    device = data.get("device", "sim")
    if not isinstance(device, str) or not (device == "sim" or (device.startswith("model:") and device[6:].strip())):
        raise BadInput(f"{where}: device must be \"sim\" or \"model:SPEC\", not {device!r}")
    device = device.strip()
    if device.startswith("model:") and not resolved:
        spec = device[6:].strip()
        path = base / spec
        if spec.endswith(".toml") and path.is_file():
            device = f"model:{path.resolve()}"
    rig = data.get("rig")
    if rig is not None:
        if not isinstance(rig, str):
            raise BadInput(f"{where}: rig must be a file name, not {rig!r}")
        path = Path(rig) if (resolved or Path(rig).is_absolute()) else base / rig
        if not path.is_file():
            raise BadInput(f"{where}: no rig file {path}")
        rig = str(path.resolve())
    names = data.get("controllers")
    if not isinstance(names, list) or not names:
        raise BadInput(f"{where}: controllers must be a non-empty list (e.g. [\"pid-study\", \"fopid-study\"])")
    if len(set(map(str, names))) != len(names):
        raise BadInput(f"{where}: a controller is listed twice")
    if resolved:
        controllers = tuple(data["controllers"])
        names = tuple(data.get("controller_names", names))
    else:
        controllers = tuple(_resolve_controller(c, base, f"{where}: controllers") for c in names)
        names = tuple(str(c).strip() for c in names)
    from pservo.protocols import TRACK_REFS

    refs = data.get("references", list(TRACK_REFS))
    if not isinstance(refs, list) or not refs or any(r not in TRACK_REFS for r in refs) or len(set(refs)) != len(refs):
        raise BadInput(f"{where}: references must be a list of distinct names from {', '.join(TRACK_REFS)}, not {refs!r}")
    protocol = data.get("protocol")
    if protocol is not None:
        if not isinstance(protocol, str):
            raise BadInput(f"{where}: protocol must be a name or a file, not {protocol!r}")
        p = base / protocol
        if not resolved and p.is_file():
            protocol = str(p.resolve())
    ts = data.get("ts")
    if ts is not None:
        ts = _number(data, "ts", where, positive=True)
    samples = data.get("samples", 1)
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
        raise BadInput(f"{where}: samples must be a positive integer, not {samples!r}")
    seed = data.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise BadInput(f"{where}: seed must be a non-negative integer, not {seed!r}")
    fixed = {}
    for section in ("sim", "model"):
        table = data.get(section, {})
        if not isinstance(table, dict):
            raise BadInput(f"{where}: [{section}] must be a table")
        if table and section != ("sim" if device == "sim" else "model"):
            raise BadInput(f"{where}: a [{section}] section does not apply to the device {device!r}")
        fixed[section] = dict(table)
    vary = data.get("vary", {})
    if resolved:
        vary = {v["name"]: {k: x for k, x in v.items() if k != "name"} for v in vary}
    if not isinstance(vary, dict):
        raise BadInput(f"{where}: vary must be a table of tables ([vary.kp] ...)")
    variations = []
    for name, table in vary.items():
        variations.append(_variation(name, table, device, names, f"{where}: [vary.{name}]"))
    targets = [(v.param if v.target == "device" else (v.controller, v.param)) for v in variations]
    for v in variations:  # kp and "pid.kp" together would set one parameter twice
        if v.target == "controller" and v.controller is not None and (None, v.param) in targets:
            raise BadInput(f"{where}: [vary.{v.name}] and [vary.{v.param}] both set {v.param}")
    engine = data.get("engine", "track")
    if engine not in ENGINES:
        raise BadInput(f"{where}: engine must be one of {', '.join(ENGINES)}, not {engine!r}")
    if engine == "loopsim":
        if device == "sim":
            raise BadInput(f"{where}: engine = \"loopsim\" simulates model devices only (the sim rig runs by \"track\")")
        noisy = [v.name for v in variations if v.param == "noise_m"] + (["noise_m"] if fixed["model"].get("noise_m") else [])
        if noisy:
            raise BadInput(f"{where}: engine = \"loopsim\" has no sensor noise ({noisy[0]}): use engine = \"track\"")
    spec = SweepSpec(device=device, engine=engine, rig=rig, controllers=controllers, controller_names=names,
                     references=tuple(refs), protocol=protocol, ts=ts, samples=samples, seed=seed,
                     sim=fixed["sim"], model=fixed["model"], vary=tuple(variations), source=str(source))
    from pservo.sweep.cases import case_count

    rows = case_count(spec) * len(spec.controllers) * len(spec.references)
    if rows > MAX_ROWS:
        raise BadInput(f"{where}: {rows} simulations is more than {MAX_ROWS}: fewer samples or coarser grids")
    return spec


def load_spec(path) -> SweepSpec:
    """Read and check a sweep file (BadInput with one line on any problem)."""
    from pservo.store.modelfile import read_toml

    path = Path(path)
    if not path.is_file():
        raise BadInput(f"no sweep file {path}")
    data = read_toml(path, "sweep file")
    return parse_spec(data, path)

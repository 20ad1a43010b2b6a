"""Protocol files (TOML, ``protocols/*.toml``): what to do, as data.

One file per acquisition command, shipped under ``protocols/``:
``warmup.toml``, ``identify-step.toml``, ``identify-dft.toml``, ``track.toml``
(one table per reference: ``[sine]``, ``[step]``, ``[ramp]``, ``[multistep]``).
Every file has ``kind``, ``ts`` (s), ``controller`` (a controller spec, e.g.
``"4"`` for a P loop of 4 V/m) and an ``[approach]`` table (``speed_m_s``,
``settle_s``); the other tables are the kind's. A protocol is named by a
shipped name (``warmup``) or by a path to a file of the same layout.
Every key is checked here; a malformed file is BadInput naming file and key.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pservo.errors import BadInput
from pservo.paths import protocols_dir
from pservo.store.schema import Num, Nums, Text, check_table, is_dir, is_file, read_toml, shown

#: the shipped protocol of each run kind
DEFAULT_PROTOCOLS = {
    "warmup": "warmup",
    "identify-step": "identify-step",
    "identify-dft": "identify-dft",
    "track": "track",
}

#: sample times accepted (s): 10 us .. 100 ms
TS_RANGE = (1e-5, 0.1)
#: longest tracking test (s): 24 h, an endurance run
MAX_DURATION_S = 24 * 3600.0
#: longest hold, dwell or settling phase (s)
MAX_HOLD_S = 600.0

_POSITION = Num("m", -5.0, 5.0)
_SPEED = Num("m/s", 1e-3, 2.0)
_AMPLITUDE = Num("m", -5.0, 5.0)
_DURATION = Num("s", 0.0, MAX_DURATION_S, low_open=True)
#: every table of each kind: key -> field (unit, range). A plan may add checks
#: that involve several keys or the sample time (pservo.protocols.plans).
FIELDS = {
    "warmup": {"moves": {
        "count": Num("", 1, 10_000, integer=True),
        "range_m": Nums(_POSITION, length=2),
        "min_distance_m": Num("m", 0.0, 5.0),
        "speed_m_s": _SPEED,
        "dwell_s": Nums(Num("s", 0.0, MAX_HOLD_S, low_open=True), length=2),
    }},
    "identify-step": {"steps": {
        "levels_m": Nums(_POSITION, min_length=2, max_length=100_000),
        "hold_s": Num("s", 0.0, MAX_HOLD_S, low_open=True),
    }},
    "identify-dft": {"square": {
        "offset_m": _POSITION,
        "amplitude_m": Num("m", 0.0, 5.0, low_open=True),
        "period_s": Num("s", 0.0, 3600.0, low_open=True),
        "settle_periods": Num("", 0, 1000, integer=True),
        "M": Num("", 1, 1000, integer=True),
    }},
    "track": {
        "sine": {"offset_m": _POSITION, "amplitude_m": _AMPLITUDE, "duration_s": _DURATION,
                 "frequency_hz": Num("Hz", 0.0, 0.5 / TS_RANGE[0], low_open=True)},
        "step": {"offset_m": _POSITION, "amplitude_m": _AMPLITUDE, "duration_s": _DURATION},
        "ramp": {"offset_m": _POSITION, "amplitude_m": _AMPLITUDE, "duration_s": _DURATION},
        "multistep": {"offset_m": _POSITION, "amplitude_m": _AMPLITUDE, "duration_s": _DURATION,
                      "levels": Nums(Num("", -1000.0, 1000.0), max_length=100_000)},
    },
}
APPROACH_FIELDS = {"speed_m_s": _SPEED, "settle_s": Num("s", 0.0, MAX_HOLD_S)}
TOP_FIELDS = {
    "kind": Text(),
    "ts": Num("s", *TS_RANGE),
    "controller": Text(nonempty=True, max_length=10_000),
    "description": Text(required=False),
}
#: keys allowed in each kind's tables (besides kind, ts, controller, description)
_TABLES = {kind: {name: set(fields) for name, fields in tables.items()} for kind, tables in FIELDS.items()}
_APPROACH = set(APPROACH_FIELDS)
_TOP = {*TOP_FIELDS, "approach"}


@dataclass(frozen=True)
class ProtocolFile:
    """A checked protocol file."""

    name: str  #: the shipped name or the file's stem
    path: Path
    data: dict  #: the TOML content

    def table(self, name: str) -> dict:
        return self.data.get(name, {})

    @property
    def kind(self) -> str:
        return self.data["kind"]

    @property
    def ts(self) -> float:
        return float(self.data["ts"])

    @property
    def controller(self) -> str:
        return str(self.data["controller"])


def shipped_protocols() -> list[str]:
    return sorted(p.stem for p in protocols_dir().glob("*.toml"))


def _locate(spec: str | Path) -> tuple[str, Path]:
    text = str(spec)
    if "/" not in text and "\\" not in text and not text.endswith(".toml"):
        path = protocols_dir() / f"{text}.toml"
        if not is_file(path):
            if is_dir(text):
                raise BadInput(f"{text} is a directory, not a protocol file or a shipped protocol name")
            raise BadInput(f"unknown protocol {text!r}; shipped: {', '.join(shipped_protocols())}, or give a file path")
        return text, path
    path = Path(text)
    return path.stem, path


def number(table: dict, key: str, where: str, *, low: float | None = None, high: float | None = None,
           low_open: bool = False, integer: bool = False, unit: str = "") -> float:
    """``table[key]`` as a finite number in [low, high] (``low_open``: > low); BadInput if not."""
    return Num(unit, low, high, low_open=low_open, integer=integer).check(table.get(key), key, where)


def numbers(table: dict, key: str, where: str, *, length: int | None = None, min_length: int = 1) -> list[float]:
    """``table[key]`` as a list of finite numbers."""
    return Nums(Num(), length=length, min_length=min_length).check(table.get(key), key, where)


def check_ts(ts: float, where: str) -> float:
    return TOP_FIELDS["ts"].check(ts, "ts", where)


def load_protocol(spec: str | Path | None, kind: str) -> ProtocolFile:
    """The protocol ``spec`` (a shipped name or a path; None: the kind's
    default), checked to be of ``kind``; BadInput naming the problem."""
    if kind not in DEFAULT_PROTOCOLS:
        raise BadInput(f"unknown run kind {kind!r}")
    name, path = _locate(spec if spec is not None else DEFAULT_PROTOCOLS[kind])
    data = read_toml(path, "protocol")
    where = f"protocol file {path}"
    if "kind" not in data:
        raise BadInput(f"{where}: missing key kind (this command needs kind = {kind!r})")
    if data.get("kind") != kind:
        raise BadInput(f"{where}: kind is {shown(data.get('kind'))}, this command needs {kind!r}")
    tables = _TABLES[kind]
    unknown = set(data) - _TOP - set(tables)
    if unknown:
        raise BadInput(f"{where}: unknown key(s) {', '.join(sorted(unknown))}")
    check_ts(data.get("ts"), where)
    if not isinstance(data.get("controller"), str) or not data["controller"].strip():
        raise BadInput(f"{where}: controller must be a controller spec (text), not {shown(data.get('controller'))}")
    check_table({k: data[k] for k in TOP_FIELDS if k in data}, TOP_FIELDS, where)
    for table, allowed in {**tables, "approach": _APPROACH}.items():
        value = data.get(table)
        if value is None:
            if table == "approach" or kind != "track":
                raise BadInput(f"{where}: missing table [{table}]")
            continue
        if not isinstance(value, dict):
            raise BadInput(f"{where}: [{table}] must be a table")
        extra = set(value) - allowed
        if extra:
            raise BadInput(f"{where} [{table}]: unknown key(s) {', '.join(sorted(extra))}")
        missing = allowed - set(value)
        if missing:
            raise BadInput(f"{where} [{table}]: missing key(s) {', '.join(sorted(missing))}")
        check_table(value, APPROACH_FIELDS if table == "approach" else FIELDS[kind][table], f"{where} [{table}]")
    return ProtocolFile(name=name, path=path, data=data)

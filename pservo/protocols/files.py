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

import math
from dataclasses import dataclass
from pathlib import Path

from pservo.errors import BadInput
from pservo.paths import protocols_dir
from pservo.store.modelfile import read_toml

#: the shipped protocol of each run kind
DEFAULT_PROTOCOLS = {
    "warmup": "warmup",
    "identify-step": "identify-step",
    "identify-dft": "identify-dft",
    "track": "track",
}

#: keys allowed in each kind's tables (besides kind, ts, controller, description)
_TABLES = {
    "warmup": {"moves": {"count", "range_m", "min_distance_m", "speed_m_s", "dwell_s"}},
    "identify-step": {"steps": {"levels_m", "hold_s"}},
    "identify-dft": {"square": {"offset_m", "amplitude_m", "period_s", "settle_periods", "M"}},
    "track": {
        "sine": {"offset_m", "amplitude_m", "frequency_hz", "duration_s"},
        "step": {"offset_m", "amplitude_m", "duration_s"},
        "ramp": {"offset_m", "amplitude_m", "duration_s"},
        "multistep": {"offset_m", "amplitude_m", "duration_s", "levels"},
    },
}
_APPROACH = {"speed_m_s", "settle_s"}
_TOP = {"kind", "ts", "controller", "description", "approach"}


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
        if not path.is_file():
            if Path(text).is_dir():
                raise BadInput(f"{text} is a directory, not a protocol file or a shipped protocol name")
            raise BadInput(f"unknown protocol {text!r}; shipped: {', '.join(shipped_protocols())}, or give a file path")
        return text, path
    path = Path(text)
    return path.stem, path


def number(table: dict, key: str, where: str, *, low: float | None = None, high: float | None = None,
           low_open: bool = False, integer: bool = False) -> float:
    """``table[key]`` as a finite number in [low, high] (``low_open``: > low); BadInput if not."""
    value = table.get(key)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise BadInput(f"{where}: {key} must be a number, not {value!r}")
    if integer and not (isinstance(value, int) or float(value).is_integer()):
        raise BadInput(f"{where}: {key} must be a whole number, not {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise BadInput(f"{where}: {key} must be finite, not {value!r}")
    if low is not None and (value <= low if low_open else value < low):
        raise BadInput(f"{where}: {key} = {value:g} must be {'>' if low_open else '>='} {low:g}")
    if high is not None and value > high:
        raise BadInput(f"{where}: {key} = {value:g} must be <= {high:g}")
    return int(value) if integer else value


def numbers(table: dict, key: str, where: str, *, length: int | None = None, min_length: int = 1) -> list[float]:
    """``table[key]`` as a list of finite numbers."""
    value = table.get(key)
    if not isinstance(value, list) or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value):
        raise BadInput(f"{where}: {key} must be a list of numbers, not {value!r}")
    if length is not None and len(value) != length:
        raise BadInput(f"{where}: {key} must have {length} numbers, not {len(value)}")
    if len(value) < min_length:
        raise BadInput(f"{where}: {key} needs at least {min_length} number{'s' if min_length > 1 else ''}")
    if not all(math.isfinite(v) for v in value):
        raise BadInput(f"{where}: {key} must be finite numbers")
    return [float(v) for v in value]


#: sample times accepted (s): 10 us .. 100 ms
TS_RANGE = (1e-5, 0.1)


def check_ts(ts: float, where: str) -> float:
    return number({"ts": ts}, "ts", where, low=TS_RANGE[0], high=TS_RANGE[1])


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
        raise BadInput(f"{where}: kind is {data.get('kind')!r}, this command needs {kind!r}")
    tables = _TABLES[kind]
    unknown = set(data) - _TOP - set(tables)
    if unknown:
        raise BadInput(f"{where}: unknown key(s) {', '.join(sorted(unknown))}")
    check_ts(data.get("ts"), where)
    if not isinstance(data.get("controller"), str) or not data["controller"].strip():
        raise BadInput(f"{where}: controller must be a controller spec (text), not {data.get('controller')!r}")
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
    approach = data["approach"]
    number(approach, "speed_m_s", f"{where} [approach]", low=0.0, low_open=True, high=2.0)
    number(approach, "settle_s", f"{where} [approach]", low=0.0, high=600.0)
    return ProtocolFile(name=name, path=path, data=data)

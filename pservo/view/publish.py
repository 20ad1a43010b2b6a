"""The runner's side of the live view: decimated samples over UDP on loopback.

A :class:`Publisher` is the observer that :func:`pservo.runner.loop.run_loop`
calls once per sample (``observer.sample(k, t, reference, position, p1, p2,
age, valve, lateness)``), once at the start (``observer.start(...)``) and once after the
orderly stop (``observer.end(...)``). It never waits for anybody:

- every :data:`POINTS_PER_S`-th of a run second a sample is kept (a plain
  pick, no averaging: a plotted point is a sample of the run file);
- about every :data:`SEND_EVERY_S` of wall time (or when
  :data:`MAX_POINTS` are kept) the kept points go out in one datagram on a
  non-blocking UDP socket to the ``pservo view`` server on 127.0.0.1; a full
  socket buffer, or nobody listening, drops the datagram: the run file stays
  the only record;
- every sample it counts the overruns and the largest lateness (a compare
  each), so that the page shows them exactly although it sees few samples.

Datagrams (``docs/view.md``): 4 bytes of kind (``PSVH`` hello, ``PSVD`` data,
``PSVE`` end), the server's token (ASCII, :data:`TOKEN_BYTES`), then a JSON
object (hello, end) or, for data, a little-endian header ``<IIIddI`` (run id,
samples done, points, lateness max since the last datagram, lateness max of
the run, overruns) and the points as float64 rows of :data:`POINT_FIELDS`.

The server writes where it listens and its token into the runs folder
(:data:`DISCOVERY_NAME`, mode 0600); :func:`find_server` reads it.
"""

from __future__ import annotations

import json
import math
import os
import secrets
import socket
import struct
import time
from dataclasses import dataclass
from pathlib import Path

#: the file in the runs folder that says where ``pservo view`` listens
DISCOVERY_NAME = ".pservo-view.json"
#: points per second of run time sent to the page (decimation by picking samples)
POINTS_PER_S = 100.0
#: a datagram at least this often (s of wall time) while points wait: 25 page updates a second
SEND_EVERY_S = 1 / 25
#: the hello (what the run is) is repeated this often (s of wall time), for pages that join late
HELLO_EVERY_S = 0.5
#: at most this many points in one datagram (8 float64 each: 4 kB)
MAX_POINTS = 64
#: length of the token (secrets.token_urlsafe(16))
TOKEN_BYTES = 22
POINT_FIELDS = ("t", "reference", "position", "valve", "p1", "p2", "lateness", "age")
DATA_HEADER = struct.Struct("<IIIddI")
HELLO, DATA, END = b"PSVH", b"PSVD", b"PSVE"


def new_token() -> str:
    token = secrets.token_urlsafe(16)
    assert len(token) == TOKEN_BYTES
    return token


@dataclass(frozen=True)
class ServerInfo:
    """Where a running ``pservo view`` listens (its discovery file)."""

    pid: int
    http_port: int
    udp_port: int
    token: str

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.http_port}/?token={self.token}"


def discovery_path(runs_dir: Path) -> Path:
    return Path(runs_dir) / DISCOVERY_NAME


def write_discovery(runs_dir: Path, info: ServerInfo) -> Path:
    """Write the discovery file atomically, readable by this user only."""
    path = discovery_path(runs_dir)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        json.dump({"pid": info.pid, "http_port": info.http_port, "udp_port": info.udp_port, "token": info.token}, fh)
    os.replace(tmp, path)
    return path


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def find_server(runs_dir: Path) -> ServerInfo | None:
    """The ``pservo view`` serving ``runs_dir``, if its file is there and its process alive."""
    try:
        raw = json.loads(discovery_path(runs_dir).read_text())
        info = ServerInfo(int(raw["pid"]), int(raw["http_port"]), int(raw["udp_port"]), str(raw["token"]))
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if len(info.token) != TOKEN_BYTES or not _alive(info.pid):
        return None
    try:  # a stale file whose pid was reused by another process: nobody listens on the port
        socket.create_connection(("127.0.0.1", info.http_port), timeout=2.0).close()
    except OSError:
        return None
    return info


class Publisher:
    """The loop's observer (module docstring). Cheap when nobody listens; never raises into the loop."""

    def __init__(self, udp_port: int, token: str, host: str = "127.0.0.1"):
        self._addr = (host, int(udp_port))
        self._token = token.encode("ascii")
        if len(self._token) != TOKEN_BYTES:
            raise ValueError("bad view token")
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setblocking(False)
        self.run_id = secrets.randbelow(2**32)
        self.sent = 0  #: datagrams handed to the kernel
        self.dropped = 0  #: datagrams the kernel refused (buffer full, nobody listening)
        self._hello = b""
        self._reset(1e-3)

    def _reset(self, ts: float) -> None:
        self.ts = ts
        self._step = max(1, int(round(1.0 / (POINTS_PER_S * ts))))
        self._next_k = 0
        self._points: list[float] = []
        self._late_max = -math.inf
        self._late_batch = -math.inf
        self._overruns = 0
        self._last_send = 0.0
        self._last_hello = 0.0

    # the loop's calls -----------------------------------------------------
    def start(self, plan, *, path, limits=None, paced: bool = False, pid: int | None = None) -> None:
        """Before the first sample: what the run is (sent now and every HELLO_EVERY_S)."""
        self._reset(plan.ts)
        info = {
            "run": self.run_id,
            "pid": os.getpid() if pid is None else pid,
            "file": Path(path).name,
            "kind": plan.kind,
            "ts": plan.ts,
            "n": plan.n,
            "duration_s": plan.duration_s,
            "phases": [[p.name, p.start, p.stop] for p in plan.phases],
            "test_window_s": list(plan.window_s),
            "paced": bool(paced),
            "step": self._step,
            "controller": plan.controller,
            "ref": plan.description.get("ref") if isinstance(plan.description, dict) else None,
        }
        if limits is not None:
            info["limits"] = {k: getattr(limits, k) for k in
                              ("position_min_m", "position_max_m", "max_error_m", "watchdog_s") if hasattr(limits, k)}
        try:
            self._hello = HELLO + self._token + json.dumps(info, allow_nan=False, default=str).encode()
        except ValueError:  # a non-finite number in the description: no view for this run, the run goes on
            self._hello = b""
            return
        self._send(self._hello)
        self._last_hello = self._last_send = time.monotonic()

    def sample(self, k: int, t: float, reference: float, position: float, p1: float, p2: float, age: float,
               valve: float, late: float) -> None:
        """One sample (every tick): its time, set point and readings (m, Pa, Pa, sensor age s),
        the valve command (V) and the tick's lateness (s)."""
        if late > self._late_batch:  # NaN (virtual clock) compares false
            self._late_batch = late
        if late >= self.ts:
            self._overruns += 1
        if k < self._next_k:
            return
        self._next_k = k + self._step
        self._points += (t, reference, position, valve, p1, p2, late, age)
        now = time.monotonic()
        if now - self._last_send >= SEND_EVERY_S or len(self._points) >= MAX_POINTS * len(POINT_FIELDS):
            self._flush(k + 1, now)

    def end(self, status: str, reason: str = "", samples: int = 0, metrics: dict | None = None) -> None:
        """After the orderly stop: the rest of the points and how the run ended."""
        self._flush(samples, time.monotonic())
        body = {"run": self.run_id, "status": status, "reason": reason, "samples": samples,
                "metrics": {k: (v if isinstance(v, (int, float)) and math.isfinite(v) else None)
                            for k, v in (metrics or {}).items()}}
        message = END + self._token + json.dumps(body, default=str).encode()
        for _ in range(3):  # loopback rarely drops, but a page must learn that the run ended
            self._send(message)

    def close(self) -> None:
        self._sock.close()

    # ------------------------------------------------------------------------
    def _flush(self, k: int, now: float) -> None:
        if now - self._last_hello >= HELLO_EVERY_S and self._hello:
            self._send(self._hello)
            self._last_hello = now
        pts = self._points
        if not pts and self._late_batch == -math.inf:
            return
        if self._late_batch > self._late_max:
            self._late_max = self._late_batch
        n = len(pts) // len(POINT_FIELDS)
        head = DATA_HEADER.pack(self.run_id, k, n, _finite(self._late_batch), _finite(self._late_max), self._overruns)
        self._send(DATA + self._token + head + struct.pack(f"<{len(pts)}d", *pts))
        self._points = []
        self._late_batch = -math.inf
        self._last_send = now

    def _send(self, message: bytes) -> None:
        try:
            self._sock.sendto(message, self._addr)
            self.sent += 1
        except OSError:  # BlockingIOError (buffer full), ConnectionRefused (nobody there): drop it
            self.dropped += 1


def _finite(x: float) -> float:
    return x if math.isfinite(x) else math.nan


def parse(datagram: bytes, token: bytes):
    """The server's reading of a datagram: (kind, body) or None if not ours (wrong token, damaged).

    kind ``hello``/``end``: body a dict; kind ``data``: (header tuple, list of point tuples)."""
    import hmac

    kind = datagram[:4]
    if kind not in (HELLO, DATA, END) or not hmac.compare_digest(datagram[4:4 + TOKEN_BYTES], token):
        return None
    body = datagram[4 + TOKEN_BYTES:]
    try:
        if kind == DATA:
            head = DATA_HEADER.unpack_from(body)
            rest = body[DATA_HEADER.size:]
            width = len(POINT_FIELDS)
            if len(rest) != head[2] * width * 8:
                return None
            values = struct.unpack(f"<{head[2] * width}d", rest)
            return "data", (head, [values[i:i + width] for i in range(0, len(values), width)])
        obj = json.loads(body)
        if not isinstance(obj, dict) or "run" not in obj:
            return None
        return ("hello" if kind == HELLO else "end"), obj
    except (struct.error, ValueError, UnicodeDecodeError):
        return None

"""``pservo view``: the live view and the runs folder in the browser (Starlette + uvicorn).

One process serves one runs folder on 127.0.0.1:

- it receives the running loop's datagrams (:mod:`pservo.view.publish`) on a
  UDP socket on loopback, keeps the current run's points in memory (the run
  file stays the only record) and streams them to every open page as
  server-sent events (``/api/live``);
- it lists the runs folder (``/api/runs``: :func:`pservo.analysis.report.run_row`
  of every run file), draws a run's figure (:func:`pservo.analysis.figures.report_figures`),
  gives its metadata (:func:`pservo.analysis.export.metadata`), the report
  tables of a selection (:func:`pservo.analysis.report.tables`) and downloads
  of the run file and its csv / mat export (:func:`pservo.analysis.export.export_files`);
- the stop button (``POST /api/stop``) sends SIGINT to the live run's
  process, which is exactly Ctrl-C there (pservo.runner.stopping).

Guards: it binds 127.0.0.1 only, answers only clients on loopback whose Host
header names this machine, and every ``/api`` call needs the token printed
in the page's URL (a fresh one per server; the runner's datagrams carry it too).
"""

from __future__ import annotations

import asyncio
import hmac
import json
import math
import os
import signal
import socket
import tempfile
import threading
import time
from pathlib import Path

from pservo.errors import BadInput
from pservo.view import publish

STATIC = Path(__file__).resolve().parent / "static"
#: a run is live while its datagrams keep coming (s)
LIVE_TIMEOUT_S = 3.0
#: points kept of the current run (250 a second: 40 min)
MAX_LIVE_POINTS = 600_000
#: points of a whole run sent to the page on demand (every n-th sample beyond)
MAX_WHOLE_POINTS = 40_000
LOOPBACK = ("127.0.0.1", "::1", "localhost")


def _num(x):
    return x if isinstance(x, (int, float)) and math.isfinite(x) else None


class LiveRun:
    def __init__(self, hello: dict):
        self.hello = hello
        self.cols: dict[str, list] = {name: [] for name in publish.POINT_FIELDS}
        self.k = 0
        self.late_max = None
        self.overruns = 0
        self.end: dict | None = None
        self.last_seen = time.monotonic()

    @property
    def live(self) -> bool:
        return self.end is None and time.monotonic() - self.last_seen < LIVE_TIMEOUT_S


class LiveState:
    """What the UDP side knows, fanned out to the pages' queues."""

    def __init__(self, token: str):
        self.token = token.encode("ascii")
        self.runs: dict[int, LiveRun] = {}
        self.current: LiveRun | None = None
        self.clients: set[asyncio.Queue] = set()
        self.datagrams = 0
        self.last_activity = time.monotonic()

    def _broadcast(self, event: str, body: dict) -> None:
        message = f"event: {event}\ndata: {json.dumps(body, allow_nan=False)}\n\n"
        for q in list(self.clients):
            try:
                q.put_nowait(message)
            except asyncio.QueueFull:  # a page that does not read: it misses points, the loop never waits
                pass

    def receive(self, datagram: bytes) -> None:
        parsed = publish.parse(datagram, self.token)
        if parsed is None:
            return
        self.datagrams += 1
        self.last_activity = time.monotonic()
        kind, body = parsed
        if kind == "hello":
            run = self.runs.get(body["run"])
            if run is None:
                run = self.runs[body["run"]] = LiveRun(body)
                if len(self.runs) > 20:
                    self.runs.pop(next(iter(self.runs)))
                self.current = run
                self._broadcast("hello", self.hello_body(run))
            run.last_seen = time.monotonic()
            return
        if kind == "end":
            run = self.runs.get(body["run"])
            if run is not None and run.end is None:
                run.end = body
                self._broadcast("end", body)
            return
        (run_id, k, _n, late_batch, late_max, overruns), points = body
        run = self.runs.get(run_id)
        if run is None or run.end is not None:
            return  # its hello has not come yet (or it ended): nothing to attach the points to
        run.last_seen = time.monotonic()
        run.k, run.late_max, run.overruns = k, _num(late_max), overruns
        cols = {name: [_num(p[i]) for p in points] for i, name in enumerate(publish.POINT_FIELDS)}
        for name, values in cols.items():
            store = run.cols[name]
            store.extend(values)
            if len(store) > MAX_LIVE_POINTS:
                del store[: len(store) - MAX_LIVE_POINTS]
        self._broadcast("data", {"run": run_id, "k": k, "late_batch": _num(late_batch), "late_max": run.late_max,
                                 "overruns": overruns, "cols": cols})

    def hello_body(self, run: LiveRun) -> dict:
        return {**run.hello, "live": run.live}

    def backlog(self) -> list[str]:
        """What a page that opens now gets first: the current run so far."""
        run = self.current
        if run is None:
            return []
        out = [f"event: hello\ndata: {json.dumps(self.hello_body(run), allow_nan=False)}\n\n"]
        if run.cols["t"]:
            body = {"run": run.hello["run"], "k": run.k, "late_batch": None, "late_max": run.late_max,
                    "overruns": run.overruns, "cols": run.cols}
            out.append(f"event: data\ndata: {json.dumps(body, allow_nan=False)}\n\n")
        if run.end is not None:
            out.append(f"event: end\ndata: {json.dumps(run.end, allow_nan=False)}\n\n")
        return out


class _Udp(asyncio.DatagramProtocol):
    def __init__(self, state: LiveState):
        self.state = state

    def datagram_received(self, data, addr) -> None:
        if addr[0] in ("127.0.0.1", "::1"):
            try:
                self.state.receive(data)
            except (ValueError, TypeError, KeyError):  # a datagram with the token but odd contents: dropped
                pass


class RunsFolder:
    """The runs folder as the page sees it (reads through pservo.analysis)."""

    def __init__(self, runs_dir: Path):
        self.dir = Path(runs_dir)
        self._rows: dict[str, tuple] = {}
        self._lock = threading.Lock()  # matplotlib's pyplot is not thread-safe
        self._tmp = tempfile.TemporaryDirectory(prefix="pservo-view-")
        self.tmp = Path(self._tmp.name)

    def path(self, name: str) -> Path:
        """The run file ``name`` of this folder; BadInput for anything else (no paths, no other files)."""
        if not name.endswith(".h5") or "/" in name or "\\" in name or name.startswith("."):
            raise BadInput(f"not a run file name: {name!r}")
        path = self.dir / name
        if not path.is_file():
            raise BadInput(f"no run file {name} in {self.dir}")
        return path

    def rows(self) -> list[dict]:
        from pservo.analysis.report import run_row
        from pservo.store.runfile import open_run

        out = []
        names = sorted((p.name for p in self.dir.glob("*.h5") if p.is_file()), reverse=True)
        for name in names:
            p = self.dir / name
            try:
                st = p.stat()
            except OSError:
                continue
            key = (st.st_mtime_ns, st.st_size)
            cached = self._rows.get(name)
            if cached is not None and cached[0] == key:
                out.append(cached[1])
                continue
            try:
                record = open_run(p)
                row = run_row(record)
                row["started"] = record.attrs.get("started")
                row["interrupted"] = record.interrupted
            except BadInput as exc:
                text = str(exc)
                status = "running" if "still going" in text else "unreadable"
                row = {"file": str(p), "kind": None, "status": status, "reason": text, "interrupted": False}
            row["name"] = name
            row["ref_params"] = None
            if row["status"] != "running":
                self._rows[name] = (key, row)
            out.append(row)
        return out

    def figure(self, name: str) -> Path:
        from pservo.analysis.figures import report_figures

        path = self.path(name)
        st = path.stat()
        folder = self.tmp / "figures" / f"{path.stem}-{st.st_mtime_ns}-{st.st_size}"
        existing = sorted(folder.glob("*.png")) if folder.is_dir() else []
        if existing:
            return existing[0]
        with self._lock:
            written = report_figures([path], folder)
        if not written:
            raise BadInput(f"{name}: no figure for this run (too short, or an identification that cannot be fitted)")
        return written[0]

    def export(self, name: str, fmt: str) -> Path:
        """fmt csv, events.csv or mat: the export in a temporary folder (never beside the run file)."""
        from pservo.analysis.export import export_files

        path = self.path(name)
        out = self.tmp / "export" / f"{os.getpid()}-{time.monotonic_ns()}"
        out.mkdir(parents=True)
        paths, _ = export_files(path, "mat" if fmt == "mat" else "csv", out / f"{path.stem}.{'mat' if fmt == 'mat' else 'csv'}")
        return paths[1] if fmt == "events.csv" else paths[0]

    def close(self) -> None:
        self._tmp.cleanup()


def build_app(runs_dir: Path, token: str, state: LiveState | None = None, udp_sock: socket.socket | None = None,
              idle_exit_s: float | None = None, on_idle=None):
    """The Starlette app. ``udp_sock``: the bound datagram socket to read the loop's samples from."""
    from contextlib import asynccontextmanager

    from starlette.applications import Starlette
    from starlette.requests import Request
    from starlette.responses import FileResponse, JSONResponse, PlainTextResponse, Response, StreamingResponse
    from starlette.routing import Mount, Route
    from starlette.staticfiles import StaticFiles

    state = state or LiveState(token)
    folder = RunsFolder(runs_dir)
    token_b = token.encode()

    def guard(request: Request) -> Response | None:
        host = request.client.host if request.client else ""
        if host not in LOOPBACK:
            return PlainTextResponse("pservo view answers this machine only\n", status_code=403)
        hostname = request.headers.get("host", "").rsplit(":", 1)[0].strip("[]")
        if hostname not in LOOPBACK:
            return PlainTextResponse("pservo view answers 127.0.0.1 and localhost only\n", status_code=403)
        given = request.query_params.get("token") or request.headers.get("x-pservo-token", "")
        if not hmac.compare_digest(given.encode(), token_b):
            return PlainTextResponse("missing or wrong token: open the URL that pservo view printed\n",
                                     status_code=403)
        return None

    def guarded(handler):
        async def endpoint(request: Request):
            refused = guard(request)
            if refused is not None:
                return refused
            try:
                return await handler(request)
            except BadInput as exc:
                return JSONResponse({"error": str(exc)}, status_code=404)
        return endpoint

    async def index(request: Request):
        return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-store"})

    async def live(request: Request):
        q: asyncio.Queue = asyncio.Queue(maxsize=4000)
        state.clients.add(q)
        backlog = state.backlog()

        async def stream():
            try:
                yield "retry: 1000\n\n"
                for message in backlog:
                    yield message
                while True:
                    try:
                        yield await asyncio.wait_for(q.get(), 10.0)
                    except asyncio.TimeoutError:
                        yield ": keep-alive\n\n"
            finally:
                state.clients.discard(q)
                state.last_activity = time.monotonic()

        return StreamingResponse(stream(), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})

    async def status(request: Request):
        run = state.current
        return JSONResponse({"runs_dir": str(Path(runs_dir).resolve()), "datagrams": state.datagrams,
                             "pages": len(state.clients),
                             "current": None if run is None else {**state.hello_body(run), "k": run.k,
                                                                   "end": run.end}})

    async def stop(request: Request):
        if request.method != "POST":
            return JSONResponse({"error": "POST only"}, status_code=405)
        run = state.current
        if run is None or not run.live:
            return JSONResponse({"error": "no run in progress"}, status_code=409)
        pid = int(run.hello.get("pid", 0))
        if pid <= 1:
            return JSONResponse({"error": "the run gave no process id"}, status_code=409)
        try:
            os.kill(pid, signal.SIGINT)  # the runner's Ctrl-C: stop at the end of the sample, valve centred
        except ProcessLookupError:
            return JSONResponse({"error": f"the run's process {pid} is gone"}, status_code=409)
        return JSONResponse({"ok": True, "pid": pid, "file": run.hello.get("file")})

    from starlette.concurrency import run_in_threadpool

    async def runs(request: Request):
        return JSONResponse(_clean(await run_in_threadpool(folder.rows)))

    async def run_meta(request: Request):
        from pservo.analysis.export import metadata
        from pservo.store.runfile import open_run

        path = folder.path(request.path_params["name"])
        record = await run_in_threadpool(open_run, path)
        return JSONResponse({"name": path.name, "metadata": metadata(record), "events": [list(e) for e in record.events][:500]})

    async def run_figure(request: Request):
        return FileResponse(await run_in_threadpool(folder.figure, request.path_params["name"]), media_type="image/png")

    async def run_file(request: Request):
        path = folder.path(request.path_params["name"])
        return FileResponse(path, filename=path.name, media_type="application/x-hdf5")

    async def run_export(request: Request):
        fmt = request.path_params["fmt"]
        if fmt not in ("csv", "events.csv", "mat"):
            raise BadInput(f"unknown export {fmt!r} (csv, events.csv, mat)")
        out = await run_in_threadpool(folder.export, request.path_params["name"], fmt)
        return FileResponse(out, filename=out.name,
                            media_type="application/octet-stream" if fmt == "mat" else "text/csv")

    async def run_signals(request: Request):
        from pservo.store.runfile import open_run

        path = folder.path(request.path_params["name"])
        record = await run_in_threadpool(open_run, path)
        n = record.signals["t"].size if "t" in record.signals else 0
        step = max(1, math.ceil(n / MAX_WHOLE_POINTS))
        cols = {k: [_num(float(x)) for x in v[::step]] for k, v in record.signals.items()}
        return JSONResponse({"name": path.name, "step": step, "samples": n, "status": record.status_text,
                             "reason": record.reason, "cols": cols})

    async def report(request: Request):
        from pservo.analysis.report import rows_of, tables

        names = request.query_params.getlist("run")
        paths = [folder.path(n) for n in names]
        rows = await run_in_threadpool(rows_of, paths)
        return JSONResponse(_clean([{"title": t.title, "columns": t.columns, "rows": t.rows} for t in await
                                    run_in_threadpool(tables, rows)]))

    @asynccontextmanager
    async def lifespan(app):
        transport = None
        watcher = None
        if udp_sock is not None:
            loop = asyncio.get_running_loop()
            transport, _ = await loop.create_datagram_endpoint(lambda: _Udp(state), sock=udp_sock)
        if idle_exit_s is not None and on_idle is not None:
            async def watch():
                while True:
                    await asyncio.sleep(1.0)
                    run = state.current
                    busy = state.clients or (run is not None and run.live)
                    if not busy and time.monotonic() - state.last_activity > idle_exit_s:
                        on_idle()
                        return
            watcher = asyncio.create_task(watch())
        try:
            yield
        finally:
            if watcher is not None:
                watcher.cancel()
            if transport is not None:
                transport.close()
            folder.close()

    routes = [
        Route("/", guarded(index)),
        Route("/api/live", guarded(live)),
        Route("/api/status", guarded(status)),
        Route("/api/stop", guarded(stop), methods=["POST", "GET"]),
        Route("/api/runs", guarded(runs)),
        Route("/api/report", guarded(report)),
        Route("/api/runs/{name}/meta", guarded(run_meta)),
        Route("/api/runs/{name}/figure.png", guarded(run_figure)),
        Route("/api/runs/{name}/file", guarded(run_file)),
        Route("/api/runs/{name}/signals", guarded(run_signals)),
        Route("/api/runs/{name}/export/{fmt}", guarded(run_export)),
        Route("/favicon.ico", lambda request: Response(status_code=204)),
        Mount("/static", app=StaticFiles(directory=STATIC), name="static"),
    ]
    app = Starlette(routes=routes, lifespan=lifespan)
    app.state.live = state
    return app


def _clean(value):
    """JSON-safe: NaN and infinities as null."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    return value


def bind(port: int) -> tuple[socket.socket, socket.socket]:
    """The HTTP socket on 127.0.0.1:``port`` (0: any free port) and the UDP one; BadInput if taken."""
    http = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    http.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        http.bind(("127.0.0.1", port))
    except OSError as exc:
        http.close()
        raise BadInput(f"cannot listen on 127.0.0.1:{port}: {exc.strerror or exc}") from None
    http.listen(64)
    http.set_inheritable(True)
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    udp.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    udp.setblocking(False)
    return http, udp


def serve(runs_dir: Path, port: int = 8765, *, idle_exit_s: float | None = None, on_ready=None) -> None:
    """Serve ``runs_dir`` until SIGINT/SIGTERM (or ``idle_exit_s`` without a page or a run).

    ``on_ready(info)`` is called with the :class:`~pservo.view.publish.ServerInfo` once it listens."""
    import uvicorn

    from pservo.store.runfile import ensure_runs_dir

    http, udp = bind(port)  # first: a port in use leaves no runs folder behind
    try:
        runs_dir = ensure_runs_dir(Path(runs_dir))
    except BaseException:
        http.close()
        udp.close()
        raise
    token = publish.new_token()
    info = publish.ServerInfo(os.getpid(), http.getsockname()[1], udp.getsockname()[1], token)
    holder: dict = {}

    def idle() -> None:
        server = holder.get("server")
        if server is not None:
            server.should_exit = True

    app = build_app(runs_dir, token, udp_sock=udp, idle_exit_s=idle_exit_s, on_idle=idle)
    config = uvicorn.Config(app, log_level="warning", access_log=False, lifespan="on", timeout_graceful_shutdown=1,
                            timeout_keep_alive=5)
    server = uvicorn.Server(config)
    holder["server"] = server
    found = publish.discovery_path(runs_dir)
    publish.write_discovery(runs_dir, info)
    try:
        if on_ready is not None:
            on_ready(info)
        server.run(sockets=[http])
    finally:
        try:
            current = json.loads(found.read_text())
            if current.get("pid") == os.getpid() and current.get("token") == token:
                found.unlink()
        except (OSError, ValueError):
            pass
        http.close()
        udp.close()

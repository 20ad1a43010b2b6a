"""pservo view without a browser: the publisher's decimation and counts, the
server's guards (loopback, Host, token), the runs folder's table, figure,
report and downloads, and the CLI's edges. The browser test is test_view_browser.py."""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from pservo.analysis.metrics import lateness_stats
from pservo.store.runfile import RunFile, open_run
from pservo.view import publish
from pservo.view.server import LiveState

PSERVO = [sys.executable, "-m", "pservo"]


# a pservo view in a subprocess ------------------------------------------------
class ViewServer:
    """``pservo --runs RUNS view --port 0`` in a subprocess; its URL from the discovery file."""

    def __init__(self, runs: Path):
        self.runs = Path(runs)
        self.proc = subprocess.Popen([*PSERVO, "--runs", str(runs), "view", "--port", "0"], stdin=subprocess.DEVNULL,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            info = publish.find_server(self.runs)
            if info is not None and info.pid == self.proc.pid:
                self.info = info
                break
            if self.proc.poll() is not None:
                pytest.fail(f"pservo view ended early: {self.proc.communicate()}")
            time.sleep(0.05)
        else:
            self.stop()
            pytest.fail("pservo view did not start listening within 90 s")
        self.base = f"http://127.0.0.1:{self.info.http_port}"

    def url(self, path: str, token: bool = True) -> str:
        if not token:
            return self.base + path
        return self.base + path + ("&" if "?" in path else "?") + "token=" + self.info.token

    def get(self, path: str, token: bool = True, headers: dict | None = None, method: str = "GET"):
        """(status, body bytes)"""
        req = urllib.request.Request(self.url(path, token), headers=headers or {}, method=method)
        try:
            with urllib.request.urlopen(req, timeout=60) as res:
                return res.status, res.read()
        except urllib.error.HTTPError as exc:
            return exc.code, exc.read()

    def json(self, path: str):
        status, body = self.get(path)
        assert status == 200, body
        return json.loads(body)

    def stop(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@pytest.fixture
def server(tmp_path):
    srv = ViewServer(tmp_path / "runs")
    yield srv
    srv.stop()


# the publisher ------------------------------------------------------------------
def _plan(ts=1e-3, n=3000):
    phase = SimpleNamespace(name="sine", start=0, stop=n)
    return SimpleNamespace(kind="track", ts=ts, n=n, duration_s=n * ts, phases=[phase], window_s=(0.0, (n - 1) * ts),
                           controller="pid", description={"ref": "sine"})


def _receive_all(sock: socket.socket, token: str) -> list:
    out = []
    sock.settimeout(0.5)
    while True:
        try:
            data = sock.recv(65536)
        except socket.timeout:
            return out
        parsed = publish.parse(data, token.encode())
        assert parsed is not None
        out.append(parsed)


def test_publisher_sends_every_step_th_sample_exactly_and_counts_every_overrun():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    token = publish.new_token()
    pub = publish.Publisher(rx.getsockname()[1], token)
    ts, n = 1e-3, 3000
    rng = np.random.default_rng(5)
    late = rng.exponential(5e-5, n)  # none of these reaches 1 ms (e^-20)
    late[rng.choice(n, 17, replace=False)] = rng.uniform(1e-3, 5e-3, 17)  # overruns: >= one sample late
    late[0] = math.nan  # tick 0 anchors the schedule
    pos = rng.normal(0.3, 0.01, n)
    pub.start(_plan(ts, n), path=Path("x.h5"), limits=None, paced=True)
    for k in range(n):
        pub.sample(k, k * ts, 0.3, pos[k], 2e5 + k, 3e5 - k, 1e-4 * (k % 7), 5.0 + 1e-4 * k, late[k])
    pub.end("complete", "", n, {"ise": 1.0})
    msgs = _receive_all(rx, token)
    rx.close()
    assert pub.dropped == 0
    kinds = [m[0] for m in msgs]
    assert kinds[0] == "hello" and kinds[-1] == "end"
    hello = msgs[0][1]
    assert hello["n"] == n and hello["ts"] == ts and hello["step"] == 10  # 100 points a second at 1 kHz
    points = [p for kind, body in msgs if kind == "data" for p in body[1]]
    ks = [round(p[0] / ts) for p in points]
    assert ks == list(range(0, n, 10))
    for p, k in zip(points, ks):  # the very samples, bit for bit
        assert p[2] == pos[k] and p[3] == 5.0 + 1e-4 * k and p[4] == 2e5 + k and p[5] == 3e5 - k
        assert (math.isnan(p[6]) and math.isnan(late[k])) or p[6] == late[k]
    last = [body[0] for kind, body in msgs if kind == "data"][-1]
    reference = lateness_stats(late, ts)
    assert last[5] == reference["overruns"] == 17
    assert last[4] == reference["lateness_max"]
    assert msgs[-1][1]["metrics"] == {"ise": 1.0}


def test_publisher_with_nobody_listening_never_raises():
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()  # nobody on that port now
    pub = publish.Publisher(port, publish.new_token())
    pub.start(_plan(), path=Path("x.h5"), paced=False)
    for k in range(3000):
        pub.sample(k, k * 1e-3, 0.3, 0.3, math.nan, math.nan, 0.0, 5.0, math.nan)
    pub.end("aborted", "test", 3000)
    assert pub.sent + pub.dropped >= 4


def test_live_state_ignores_datagrams_without_the_token():
    token = publish.new_token()
    state = LiveState(token)
    other = publish.new_token()
    for t in (other, token):
        hello = publish.HELLO + t.encode() + json.dumps({"run": 7, "pid": 1, "file": "a.h5"}).encode()
        state.receive(hello)
        if t == other:
            assert state.current is None and state.datagrams == 0
    assert state.current is not None and state.current.hello["file"] == "a.h5"
    state.receive(b"PSVD" + token.encode() + b"short")  # damaged: ignored, no exception
    assert state.datagrams == 1


# the server ----------------------------------------------------------------------
@pytest.mark.subprocess
def test_server_answers_only_with_the_token_and_a_local_host_name(server):
    assert server.get("/api/runs", token=False)[0] == 403
    status, body = server.get("/", token=False)
    assert status == 403 and b"token" in body
    assert server.get("/api/runs?token=" + "x" * publish.TOKEN_BYTES, token=False)[0] == 403
    assert server.get("/api/runs", headers={"Host": "evil.example:80"})[0] == 403  # DNS rebinding
    assert server.get("/api/runs")[0] == 200
    assert server.get("/")[0] == 200
    assert server.get("/api/stop", method="POST")[0] == 409  # no run in progress: nothing to stop
    assert server.get("/api/runs/..%2F..%2Fetc%2Fpasswd/file")[0] == 404
    assert server.get("/api/runs/.pservo-view.json/file")[0] == 404


@pytest.mark.subprocess
def test_second_view_on_one_folder_is_refused_in_one_line(server):
    out = subprocess.run([*PSERVO, "--runs", str(server.runs), "view", "--port", "0"], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("pservo: error: pservo view") and "already serves" in lines[0]


@pytest.mark.subprocess
def test_runs_table_figure_report_and_downloads(server):
    from scipy.io import loadmat

    from pservo.runner import run_track

    done = run_track("step", "pid", duration=0.5, device="sim", runs_dir=server.runs, seed=2)
    # a run whose writer died: its file still says running
    dead = RunFile.create(server.runs, "warmup", device={"kind": "sim"}, rig={}, protocol={}, controller={}, seed=1)
    dead.abandon()  # the writer dies: the file keeps its data and says running
    rows = {r["name"]: r for r in server.json("/api/runs")}
    rec = open_run(done.path)
    row = rows[done.path.name]
    assert (row["kind"], row["status"], row["ref"], row["controller"]) == ("track", "complete", "step", "pid")
    assert row["ise"] == pytest.approx(float(rec.metrics["ise"]), rel=1e-12)
    w = rec.attrs["test_window_s"]
    assert row["duration"] == pytest.approx(w[1] - w[0], rel=1e-12)
    assert rows[dead.path.name]["status"] == "interrupted" and rows[dead.path.name]["interrupted"] is True

    status, png = server.get(f"/api/runs/{done.path.name}/figure.png")
    assert status == 200 and png[:8] == b"\x89PNG\r\n\x1a\n"
    meta = server.json(f"/api/runs/{done.path.name}/meta")["metadata"]
    assert meta["kind"] == "track" and float(meta["metrics.ise"]) == pytest.approx(float(rec.metrics["ise"]))

    tables = server.json(f"/api/report?run={done.path.name}&run={dead.path.name}")
    assert any("pid" in t["columns"] for t in tables)
    assert any(any("interrupted" in str(c) for c in r) for t in tables for r in t["rows"])

    status, h5 = server.get(f"/api/runs/{done.path.name}/file")
    assert status == 200 and h5 == done.path.read_bytes()
    status, text = server.get(f"/api/runs/{done.path.name}/export/csv")
    assert status == 200
    data = np.genfromtxt(text.decode().splitlines(), delimiter=",", names=True, comments="#")
    np.testing.assert_array_equal(data["position"], rec.signals["position"])
    status, ev = server.get(f"/api/runs/{done.path.name}/export/events.csv")
    assert status == 200 and ev.decode().splitlines()[0] == "t,code,text" and b"stop" in ev
    status, mat = server.get(f"/api/runs/{done.path.name}/export/mat")
    assert status == 200
    tmp = server.runs.parent / "x.mat"
    tmp.write_bytes(mat)
    m = loadmat(tmp, squeeze_me=True, struct_as_record=False)
    np.testing.assert_array_equal(m["signals"].position, rec.signals["position"])
    whole = server.json(f"/api/runs/{done.path.name}/signals")
    assert whole["step"] == 1 and whole["cols"]["position"] == rec.signals["position"].tolist()
    # nothing was written beside the run files
    assert sorted(p.name for p in server.runs.iterdir()) == sorted([done.path.name, dead.path.name,
                                                                    publish.DISCOVERY_NAME])


@pytest.mark.subprocess
def test_a_port_in_use_is_bad_input(server):
    out = subprocess.run([*PSERVO, "--runs", str(server.runs.parent / "other"), "view", "--port",
                          str(server.info.http_port)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    assert out.stderr.strip() == (f"pservo: error: cannot listen on 127.0.0.1:{server.info.http_port}: "
                                  "Address already in use")
    assert not (server.runs.parent / "other").exists()


def test_a_stale_discovery_file_is_not_a_server(tmp_path):
    probe = socket.socket()
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    # a live pid (this test's) but nobody listening on the port: the file outlived its server
    publish.write_discovery(tmp_path, publish.ServerInfo(os.getpid(), port, port, publish.new_token()))
    assert publish.find_server(tmp_path) is None


@pytest.mark.subprocess
def test_help_does_not_import_the_web_stack():
    probe = ("import sys; from pservo.cli.app import cli; "
             "print([m for m in sys.modules if m.split('.')[0] in ('starlette', 'uvicorn', 'anyio', 'playwright')])")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


@pytest.mark.subprocess
def test_view_option_with_bad_input_fails_before_anything(tmp_path):
    out = subprocess.run([*PSERVO, "--runs", str(tmp_path), "track", "--ref", "nope", "--view"], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 2 and out.stderr.startswith("pservo: error:")
    assert not (tmp_path / publish.DISCOVERY_NAME).exists()


def test_vendored_plotting_library_is_there_with_its_licence():
    static = Path(publish.__file__).parent / "static"
    js = (static / "uPlot.iife.min.js").read_text()
    assert js.startswith("/*! https://github.com/leeoniya/uPlot (v1.6.32) */")
    assert "MIT License" in (static / "uPlot.LICENSE").read_text()
    assert "http" not in (static / "index.html").read_text().replace("http-equiv", "")  # nothing fetched from outside


@pytest.mark.subprocess
def test_view_option_starts_a_server_then_the_next_run_attaches_to_it(tmp_path):
    runs = tmp_path / "runs"
    cmd = [*PSERVO, "--runs", str(runs), "--seed", "3", "track", "--ref", "step", "--controller", "pid",
           "--duration", "0.3", "--view"]
    first = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    info = publish.find_server(runs)
    try:
        assert first.returncode == 0, first.stderr
        assert info is not None, "no pservo view left serving the folder"
        assert f"live view: started pservo view (process {info.pid}): {info.url}" in first.stderr
        second = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        assert second.returncode == 0, second.stderr
        assert f"live view: attached to pservo view (process {info.pid})" in second.stderr
        path = Path(second.stdout.strip())

        def status():
            req = urllib.request.urlopen(f"http://127.0.0.1:{info.http_port}/api/status?token={info.token}", timeout=60)
            return json.loads(req.read())

        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:  # the end datagram of the second run
            cur = status()["current"]
            if cur and cur["file"] == path.name and cur["end"]:
                break
            time.sleep(0.1)
        assert cur["file"] == path.name and cur["end"]["status"] == "complete"
        assert cur["end"]["samples"] == open_run(path).signals["t"].size
    finally:
        if info is not None:
            os.kill(info.pid, 15)  # the server this test started (through --view)
    deadline = time.monotonic() + 60
    while publish.discovery_path(runs).exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not publish.discovery_path(runs).exists()  # it cleans up after itself


def test_the_loop_calls_its_observer_once_per_sample_with_the_recorded_values(tmp_path):
    from pservo.runner import run_track

    class Recorder:
        def __init__(self):
            self.calls, self.started, self.ended = [], None, None

        def start(self, plan, *, path, limits, paced):
            self.started = (plan.n, Path(path), limits, paced)

        def sample(self, k, t, reference, position, p1, p2, age, valve, late):
            self.calls.append((k, t, reference, position, valve, p1, p2, late))

        def end(self, status, reason, samples, metrics):
            self.ended = (status, samples, metrics)

    rec_obs = Recorder()
    result = run_track("step", "pid", duration=0.3, device="sim", runs_dir=tmp_path, seed=4, observer=rec_obs)
    rec = open_run(result.path)
    n = rec.signals["t"].size
    assert rec_obs.started[0] == n - 1 and rec_obs.started[1] == result.path and rec_obs.started[3] is False
    assert rec_obs.ended == ("complete", n, result.metrics)
    calls = np.array(rec_obs.calls)
    assert calls.shape == (n - 1, 8)  # every sample but the final centring one, which the loop records after
    np.testing.assert_array_equal(calls[:, 0], np.arange(n - 1))
    for col, name in zip(range(1, 8), ("t", "reference", "position", "valve", "p1", "p2", "lateness")):
        np.testing.assert_array_equal(calls[:, col], rec.signals[name][:-1])

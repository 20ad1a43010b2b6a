"""Make the README's screenshots of `pservo view` (docs/img/view-live.png, view-runs.png).

    .venv/bin/python docs/view_screenshots.py

A few simulated runs fill a temporary runs folder; a realtime sine is shown
live; the runs table is shown with a report of a selection. Needs Debian's
chromium (see pservo.view.browser)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pservo.runner import run_track, run_warmup  # noqa: E402
from pservo.view import publish  # noqa: E402
from pservo.view.browser import browser_context  # noqa: E402

OUT = ROOT / "docs" / "img"


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        runs = Path(tmp) / "runs"
        for controller in ("pid", "fopid"):
            run_track("sine", controller, device="sim", runs_dir=runs, seed=7)
            run_track("step", controller, device="sim", runs_dir=runs, seed=7)
        run_warmup(device="sim", runs_dir=runs, seed=7, moves=6)
        # a run whose writer dies (SIGKILL): its file still says running, the table marks it interrupted
        victim = subprocess.Popen([sys.executable, "-m", "pservo", "--runs", str(runs), "--seed", "5", "--realtime",
                                   "-q", "track", "--ref", "ramp", "--controller", "pid"])
        while len(list(runs.glob("*.h5"))) < 6:
            time.sleep(0.05)
        time.sleep(2.0)
        victim.kill()
        victim.wait()
        server = subprocess.Popen([sys.executable, "-m", "pservo", "--runs", str(runs), "-q", "view", "--port", "0"])
        try:
            while (info := publish.find_server(runs)) is None or info.pid != server.pid:
                time.sleep(0.1)
            with browser_context(1400, 900) as context:
                page = context.new_page()
                page.goto(info.url)
                page.wait_for_function("window.pservoView !== undefined")
                run = subprocess.Popen([sys.executable, "-m", "pservo", "--runs", str(runs), "--seed", "3", "--realtime",
                                        "-q", "track", "--ref", "sine", "--view"])
                page.wait_for_function("window.pservoView.raw.t.length && "
                                       "window.pservoView.raw.t[window.pservoView.raw.t.length - 1] > 9", timeout=120_000)
                page.screenshot(path=str(OUT / "view-live.png"))
                run.send_signal(signal.SIGINT)
                run.wait(timeout=60)
                page.click("#tab-runs")
                page.wait_for_selector("#runs-table tbody tr")
                for row in page.query_selector_all("#runs-table tbody tr")[:5]:
                    row.query_selector("input").check()
                page.click("#report-btn")
                page.wait_for_selector("#report table")
                page.screenshot(path=str(OUT / "view-runs.png"), full_page=False)
        finally:
            server.send_signal(signal.SIGTERM)
            server.wait(timeout=30)
    for name in ("view-live.png", "view-runs.png"):
        print(OUT / name, os.path.getsize(OUT / name), "bytes")


if __name__ == "__main__":
    main()

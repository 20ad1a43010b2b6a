"""The live view in a real browser: Debian's Chromium, headless, driven by playwright.

A ``pservo view`` serves a runs folder; a ``pservo --realtime track --view``
runs in another process; the page opened on it must plot a position that
advances and whose points are samples of the run file; its stop button must
end the run as Ctrl-C does: ``aborted``, the valve's last command the centre.
Without a browser the test fails and says what to install (``.ci/run``
installs it)."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np
import pytest

from pservo.store.runfile import open_run
from pservo.view.browser import NoBrowser, browser_context, chromium_path
from test_view import PSERVO, ViewServer

pytestmark = [pytest.mark.subprocess, pytest.mark.realtime]

#: generous: the machine may be loaded; every wait polls a condition
DEADLINE_S = 120.0


def _poll(what: str, condition, deadline_s: float = DEADLINE_S, every_s: float = 0.1):
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        value = condition()
        if value:
            return value
        time.sleep(every_s)
    pytest.fail(f"timed out after {deadline_s:g} s waiting for {what}")


def test_live_page_plots_the_run_and_its_stop_button_aborts_it_with_the_valve_centred(tmp_path):
    try:
        chromium_path()
        import playwright  # noqa: F401
    except (NoBrowser, ImportError) as exc:
        pytest.fail(f"the browser test cannot get a browser: {exc}")
    server = ViewServer(tmp_path / "runs")
    run = None
    try:
        with browser_context() as context:
            page = context.new_page()
            errors = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(server.url("/"))
            page.wait_for_function("window.pservoView !== undefined", timeout=DEADLINE_S * 1e3)
            cmd = [*PSERVO, "--runs", str(server.runs), "--seed", "11", "--realtime", "track", "--ref", "sine",
                   "--duration", "60", "--view"]
            run = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                   text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))

            def plotted():
                """(t, reference mm, position mm) as the position chart holds them."""
                return page.evaluate("(() => { const d = window.pservoView.charts[0].data;"
                                     " return [Array.from(d[0]), Array.from(d[1]), Array.from(d[2])]; })()")

            def last_t():
                if run.poll() is not None:
                    pytest.fail(f"the run ended before it was stopped: {run.communicate()}")
                t = plotted()[0]
                return t[-1] if t else None

            page.wait_for_function("window.pservoView.hello !== null", timeout=DEADLINE_S * 1e3)
            assert page.text_content("#state") == "live"
            t1 = _poll("the first plotted points", last_t)
            # past the approach's 1 s hold and into the sine
            t2 = _poll("the plotted position to advance by 1 s, into the sine",
                       lambda: (last_t() or 0) > max(t1 + 1.0, 2.0) and last_t())
            assert t2 > t1
            t_before, ref_mm, pos_mm = plotted()
            assert len(t_before) > 100
            page.click("#stop")
            rc = _poll("the run to end after the stop button", lambda: run.poll() is not None)
            assert rc
            out, err = run.communicate()
            assert run.returncode == 130, err  # aborted, as after Ctrl-C
            page.wait_for_function("document.getElementById('state').textContent === 'aborted'",
                                   timeout=DEADLINE_S * 1e3)
            assert page.evaluate("window.pservoView.stopAnswer.ok") is True
            page.click("#whole")  # the whole run, from its file now that it has ended
            page.wait_for_function("window.pservoView.mode === 'whole' && window.pservoView.charts[0].data[0].length > 0",
                                   timeout=DEADLINE_S * 1e3)
            whole_t, _, whole_pos = plotted()
            assert not errors, errors
    finally:
        if run is not None and run.poll() is None:
            run.kill()
            run.wait()
        server.stop()

    path = server.runs / out.strip().splitlines()[-1].split("/")[-1]
    rec = open_run(path)
    assert rec.status == "aborted" and "SIGINT" in rec.reason
    centre = rec.attrs["rig"]["valve"]["centre_v"]
    assert rec.signals["valve"][-1] == centre  # the final sample records the centring command
    assert rec.events_with("stop") and rec.events_with("stop")[-1][2].startswith("aborted")
    # what the page plotted are samples of the file, bit for bit up to the mm scaling
    ts = rec.ts
    t = rec.signals["t"]
    idx = np.rint(np.asarray(t_before) / ts).astype(int)
    assert idx.max() < t.size
    np.testing.assert_allclose(t[idx], t_before, rtol=0, atol=1e-12)
    np.testing.assert_allclose(rec.signals["position"][idx] * 1e3, pos_mm, rtol=1e-12, atol=0)
    np.testing.assert_allclose(rec.signals["reference"][idx] * 1e3, ref_mm, rtol=1e-12, atol=0)
    # and the position moved: it is not a flat line that would match anything
    assert np.ptp(pos_mm) > 1.0
    # "whole run": every sample of the file (under 40 000 of them)
    assert len(whole_t) == t.size
    np.testing.assert_array_equal(np.asarray(whole_t), t)
    np.testing.assert_allclose(np.asarray(whole_pos), rec.signals["position"] * 1e3, rtol=1e-12, atol=0)

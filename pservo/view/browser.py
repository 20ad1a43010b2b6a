"""The system's Chromium driven by playwright: for the browser test, the README's
screenshots and the benchmark's open page. Never downloads a browser
(no ``playwright install``): it uses Debian's ``chromium`` package."""

from __future__ import annotations

import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path

#: flags for a headless run with no network of its own (no updates, sync, QUIC...)
CHROMIUM_ARGS = ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--disable-dev-shm-usage")


class NoBrowser(RuntimeError):
    """No Chromium or no playwright here: says what to install."""


def chromium_path() -> str:
    for candidate in (os.environ.get("PSERVO_CHROMIUM"), shutil.which("chromium"), "/usr/bin/chromium",
                      shutil.which("chromium-browser")):
        if candidate and Path(candidate).is_file() and os.access(candidate, os.X_OK):
            return candidate
    raise NoBrowser("no Chromium found: install Debian's package (apt-get install -y chromium; .ci/run does) "
                    "or set PSERVO_CHROMIUM to its executable")


@contextmanager
def browser_context(width: int = 1280, height: int = 900):
    """A fresh headless Chromium profile (a new user-data-dir), as a playwright BrowserContext."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError as exc:
        raise NoBrowser(f"playwright is not installed ({exc}); `make install` installs it with the test extra") from None
    executable = chromium_path()
    with tempfile.TemporaryDirectory(prefix="pservo-chromium-") as profile, sync_playwright() as pw:
        context = pw.chromium.launch_persistent_context(
            profile, executable_path=executable, headless=True, args=list(CHROMIUM_ARGS),
            viewport={"width": width, "height": height}, accept_downloads=True)
        try:
            yield context
        finally:
            context.close()

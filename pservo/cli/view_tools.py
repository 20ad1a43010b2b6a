"""``pservo view`` and the ``--view`` of the acquisition commands (the live view in the browser).

``pservo view`` serves the runs folder of the global ``--runs`` on
127.0.0.1 (pservo.view.server) and prints its URL, token included, until
Ctrl-C. ``--view`` on ``warmup``, ``identify`` and ``track`` attaches the run
to the ``pservo view`` of that folder, starting one in the background when
there is none (it stops by itself once no page and no run has used it for
:data:`SPAWNED_IDLE_EXIT_S`). The web stack is imported only here, inside the
commands.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time

import click

from pservo.cli.context import AppContext, plain
from pservo.errors import BadInput, RunFailed

#: a server started by --view exits after this long without a page or a run (s)
SPAWNED_IDLE_EXIT_S = 600.0
#: how long --view waits for the server it started to listen (s)
SPAWN_TIMEOUT_S = 60.0


@click.command("view")
@click.option("--port", type=click.IntRange(0, 65535), default=8765, show_default=True,
              help="TCP port on 127.0.0.1 (0: any free port).")
@click.option("--idle-exit", type=click.FloatRange(min=1), hidden=True,
              help="Exit after this many seconds without a page or a run (used by --view).")
@click.pass_obj
def view_cmd(app: AppContext, port, idle_exit):
    """Watch the run in progress live in the browser, and browse the runs folder (--runs)."""
    from pservo.view.publish import find_server
    from pservo.view.server import serve

    other = find_server(app.runs)
    if other is not None:
        raise BadInput(f"pservo view (process {other.pid}) already serves {app.runs}: {other.url}")

    def ready(info) -> None:
        app.err.print(f"pservo view: serving {plain(app.runs)} at the URL below (127.0.0.1 only; Ctrl-C stops it)")
        click.echo(info.url)
        sys.stdout.flush()

    serve(app.runs, port, idle_exit_s=idle_exit, on_ready=ready)


def observer_for(app: AppContext, enabled: bool):
    """The live view's publisher for a run (``--view``), or None; prints the page's URL on stderr."""
    if not enabled:
        return None
    from pservo.store.runfile import ensure_runs_dir
    from pservo.view.publish import Publisher, find_server

    ensure_runs_dir(app.runs)
    info = find_server(app.runs)
    if info is None:
        info = _spawn(app)
        how = "started"
    else:
        how = "attached to"
    app.err.print(f"live view: {how} pservo view (process {info.pid}): {plain(info.url)}")
    return Publisher(info.udp_port, info.token)


def _spawn(app: AppContext):
    from pservo.view.publish import find_server

    command = [sys.executable, "-m", "pservo", "--runs", str(app.runs), "-q", "view", "--port", "0",
               "--idle-exit", f"{SPAWNED_IDLE_EXIT_S:g}"]
    # its own session: the terminal's Ctrl-C stops the run, not the page showing it; its stderr an
    # unnamed temporary file (a pipe would break once this process ends), read if it fails to start
    with tempfile.TemporaryFile() as log:
        proc = subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=log,
                                start_new_session=True)
        deadline = time.monotonic() + SPAWN_TIMEOUT_S
        while time.monotonic() < deadline:
            info = find_server(app.runs)
            if info is not None and info.pid == proc.pid:
                return info
            if proc.poll() is not None:
                log.seek(0)
                err = log.read().decode(errors="replace").strip().splitlines()
                raise RunFailed(f"could not start pservo view for --view: {err[-1] if err else f'exit {proc.returncode}'}")
            time.sleep(0.05)
    proc.kill()
    raise RunFailed(f"pservo view for --view did not start listening within {SPAWN_TIMEOUT_S:g} s")


COMMANDS: list = [view_cmd]

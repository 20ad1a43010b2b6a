"""Run a sweep on Dask (``distributed``): a local cluster started and stopped
here (one single-threaded worker process per core by default), or an existing
scheduler (``tcp://HOST:PORT``).

The pending rows are cut into chunks of consecutive rows; each chunk is one
task (:func:`pservo.sweep.simulate.run_chunk`). The first task per worker holds
one row; from then on a chunk holds as many rows as the measured cost per row
fits in ``chunk_seconds`` (1 s by default), so that a task is about a second of
work whatever the sweep: long enough that the scheduler's overhead (~1 ms a
task) does not matter, short enough that a kill loses little and the progress
moves. At most two tasks per worker are in flight; each finished chunk is
written to the results file and flushed before the next is handed out
(the results stream to the file). Which chunk lands where does not change any
row: every row depends on its case's values and seed only.
"""

from __future__ import annotations

import logging
import math
import os
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from pservo.errors import BadInput

#: rows per chunk at most
MAX_CHUNK = 2000


@dataclass
class SweepProgress:
    done: int  #: rows finished (this session and before)
    total: int
    failed: int  #: rows finished with status failed or error (this session)
    rate: float  #: rows per second (this session)
    workers: int


@dataclass
class SweepSummary:
    path: object
    status: str
    rows: int
    ran: int  #: rows simulated in this session
    failed: int
    seconds: float
    workers: int
    cost_per_row: float  #: mean wall seconds of one row in its worker
    cpu_per_row: float = math.nan  #: mean CPU seconds of one row (the cost whatever the load)


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def open_client(scheduler: str | None, workers: int | None):
    """(client, cluster or None): the existing scheduler's, or a new LocalCluster's."""
    try:
        from distributed import Client, LocalCluster
    except ImportError as exc:  # pragma: no cover - distributed is a dependency
        raise BadInput(f"pservo sweep needs Dask's distributed package: {exc}") from None
    if scheduler is not None:
        if not scheduler.startswith(("tcp://", "tls://", "inproc://", "ucx://")):
            raise BadInput(f"--scheduler must be an address such as tcp://127.0.0.1:8786, not {scheduler!r}")
        try:
            client = Client(scheduler, timeout="30s")
        except (OSError, TimeoutError) as exc:
            raise BadInput(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
        return client, None
    n = workers if workers is not None else _cores()
    # ":0": the scheduler's HTTP routes on a free port (None still binds 8787 for them)
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                           silence_logs=logging.ERROR)
    return Client(cluster), cluster


def run_sweep(spec, out_path, *, scheduler: str | None = None, workers: int | None = None, resume: bool = False,
              chunk_seconds: float = 1.0, progress: Callable[[SweepProgress], None] | None = None,
              client=None) -> SweepSummary:
    """Run every pending row of ``spec`` into ``out_path`` (see the module doc).

    ``client``: an open distributed.Client to use (left open); otherwise one is
    made from ``scheduler`` / ``workers`` and closed at the end. Bad input
    (the spec's controllers, rig or model; an existing output without
    ``resume``) raises BadInput before any file is written."""
    from pservo.sweep.cases import case_seeds, case_values
    from pservo.sweep.results import ResultsWriter
    from pservo.sweep.simulate import prepare

    if not (chunk_seconds > 0 and math.isfinite(chunk_seconds)):
        raise BadInput(f"chunk time must be positive, not {chunk_seconds}")
    if workers is not None and workers < 1:
        raise BadInput(f"--workers must be at least 1, not {workers}")
    prepare(spec)  # bad controllers, rig or model: one line, nothing written
    values = case_values(spec)
    seeds = case_seeds(spec)
    from pathlib import Path

    if not resume and Path(out_path).exists():
        raise BadInput(f"{out_path} exists: give another -o, or --resume to finish it")
    if resume:
        ResultsWriter.reopen(out_path, spec, mark=False).h5.close()  # checked before a cluster starts
    own = client is None
    cluster = None
    if own:  # before the file: an unreachable scheduler leaves nothing behind
        client, cluster = open_client(scheduler, workers)
    try:
        writer = ResultsWriter.reopen(out_path, spec) if resume else ResultsWriter.create(out_path, spec, values, seeds)
    except BaseException:
        if own:
            _close(client, cluster)
        raise
    pending = writer.pending()
    total = int(writer.rows["status"].shape[0])
    done0 = total - len(pending)
    nc, nr = len(spec.controllers), len(spec.references)
    spec_dict = {**spec.to_dict(), "_fingerprint": spec.fingerprint()}
    names = [v.name for v in spec.vary]

    def row_item(r: int):
        case = r // (nc * nr)
        return [int(r), {n: float(values[n][case]) for n in names}, int((r // nr) % nc),
                spec.references[r % nr], int(seeds[case])]

    t0 = time.perf_counter()
    ran = failed = 0
    compute = cpu = 0.0
    status, reason = "aborted", "interrupted"
    n_workers = 0
    try:
        from distributed import as_completed

        if scheduler is not None or not own:
            _wait_for_workers(client)
        n_workers = max(1, len(client.scheduler_info().get("workers", {})))
        next_i = 0
        per_row = math.nan
        futures = as_completed()

        def submit(size: int):
            nonlocal next_i
            rows = [row_item(int(r)) for r in pending[next_i: next_i + size]]
            next_i += size
            futures.add(client.submit(_task, spec_dict, rows, pure=False))

        for _ in range(min(n_workers, len(pending))):
            submit(1)
        if progress:
            progress(SweepProgress(done0, total, 0, 0.0, n_workers))
        for future in futures:
            results = future.result()
            writer.write(results)
            for _, d in results:
                ran += 1
                compute += d.get("seconds", 0.0)
                cpu += d.get("cpu_seconds", 0.0)
                failed += d["status"] != "complete"
            per_row = compute / max(ran, 1)
            size = max(1, min(MAX_CHUNK, int(round(chunk_seconds / per_row)) if per_row > 0 else 1))
            in_flight = futures.count()
            while next_i < len(pending) and in_flight < 2 * n_workers:
                submit(size)
                in_flight += 1
            if progress:
                elapsed = time.perf_counter() - t0
                progress(SweepProgress(done0 + ran, total, failed, ran / elapsed if elapsed > 0 else 0.0, n_workers))
        status, reason = "complete", ""
    except KeyboardInterrupt:
        status, reason = "aborted", "interrupted (Ctrl-C or SIGTERM): --resume finishes it"
        raise
    except Exception as exc:
        status, reason = "failed", f"{type(exc).__name__}: {exc}"
        raise
    finally:
        writer.close(status, reason)
        if own and client is not None:
            _close(client, cluster)
    return SweepSummary(writer.path, status, total, ran, failed, time.perf_counter() - t0, n_workers,
                        compute / max(ran, 1), cpu / max(ran, 1))


def _task(spec_dict, rows):
    from pservo.sweep.simulate import run_chunk

    return run_chunk(spec_dict, rows)


def _wait_for_workers(client, timeout_s: float = 60.0) -> None:
    try:
        client.wait_for_workers(1, timeout=timeout_s)
    except (TimeoutError, OSError) as exc:
        raise BadInput(f"the Dask scheduler has no workers ({exc})") from None


def _close(client, cluster) -> None:
    try:
        client.close()
    finally:
        if cluster is not None:
            cluster.close()

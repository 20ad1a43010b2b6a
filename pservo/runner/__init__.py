"""The runner: executes a protocol's plan against a Device with a Controller,
on a virtual or a wall clock, always safely, recording one run file.

- :func:`run_warmup`, :func:`run_identify`, :func:`run_track`: one call per
  acquisition command (a device spec or an open Device), returning a
  :class:`RunResult` (path, status, reason, metrics, summary);
- :func:`execute_plan`: any :class:`~pservo.protocols.Plan`;
- :mod:`.loop` (the sampled loop), :mod:`.clock` (virtual and deadline
  clocks), :mod:`.safety` (limits, watchdog, divergence, stuck sensor),
  :mod:`.stopping` (Ctrl-C, SIGTERM).
"""

from pservo.runner.loop import Progress
from pservo.runner.run import RunResult, draw_seed, execute_plan, run_identify, run_track, run_warmup

__all__ = ["Progress", "RunResult", "draw_seed", "execute_plan", "run_identify", "run_track", "run_warmup"]

"""Start-up time of pservo's commands (issue 12): median of 7 wall times each.

Every row is a fresh process, as a user at the shell starts it: the time is
the whole command's, from exec to exit (imports, reading files, the work).
Each is also given as a ratio to ``python -c "import numpy"`` measured in the
same run: on a loaded machine the absolute times stretch, the ratios much
less. The load average is printed before and after.

Goals (issue 12, quiet machine): --help / --version within 2x of import numpy;
check and the model track within 0.6 s; the sim track within 1.0 s; report
on 10 runs within 1.0 s; report --figures within 0.3 s per figure (the
figures row's time minus the report row's, over the number of figures).

Untimed first, as ``make install`` and the first run of a fresh clone do:
pservo is byte-compiled, and an untimed sim track fills numba's cache where
the sim kernel is not built ahead of time. The sim kernel's back end (aot or
jit) is printed.

Usage: ``python bench/startup.py [--repeats N]``
"""

from __future__ import annotations

import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPEATS = 7


def loadavg() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "n/a"


def pservo_exe() -> str:
    exe = Path(sys.executable).with_name("pservo")
    if exe.exists():
        return str(exe)
    found = shutil.which("pservo")
    if not found:
        sys.exit("bench/startup.py: no pservo next to this python or on PATH (make install)")
    return found


def timed(cmd: list[str], cwd: Path, env: dict) -> tuple[float, float]:
    """(wall s, CPU s: user + system of the child and its threads) of one run of ``cmd``."""
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    done = subprocess.run(cmd, cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t1 = time.perf_counter()
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if done.returncode != 0:
        sys.exit(f"bench/startup.py: {' '.join(cmd)} failed ({done.returncode}): {done.stderr.decode()[-400:]}")
    return t1 - t0, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def wall(cmd: list[str], cwd: Path, env: dict) -> float:
    return timed(cmd, cwd, env)[0]


def main(argv: list[str]) -> None:
    repeats = int(argv[argv.index("--repeats") + 1]) if "--repeats" in argv else REPEATS
    py = sys.executable
    ps = pservo_exe()
    work = Path(tempfile.mkdtemp(prefix="pservo-startup-"))
    env = dict(os.environ)
    env.setdefault("XDG_CACHE_HOME", str(work / "cache"))  # the controller cache (empty: shipped files are stored)
    try:
        runs = work / "runs10"
        # untimed, as make install and a fresh clone's first runs do: byte-compile pservo (this
        # machine sets PYTHONDONTWRITEBYTECODE, which would make every run compile it from source),
        # fill the numba cache where the kernel is not built ahead of time, and make 10 runs to report
        subprocess.run([py, "-m", "compileall", "-q", str(Path(__file__).resolve().parents[1] / "pservo")], check=True)
        wall([ps, "-q", "--runs", str(work / "warm"), "track", "--ref", "step", "--duration", "0.1"], work, env)
        for i in range(10):
            ref = ("step", "sine", "ramp", "multistep", "step")[i % 5]
            ctrl = ("pid", "fopid")[i % 2]
            wall([ps, "-q", "--seed", str(i), "--device", "model:H", "--runs", str(runs), "track", "--ref", ref,
                  "--duration", "0.5", "--controller", ctrl], work, env)
        run_files = sorted(str(p) for p in runs.glob("*.h5"))
        figs = work / "figs"
        wall([ps, "report", *run_files, "--figures", str(figs)], work, env)
        n_figures = len(list(figs.glob("*.png")))

        rows = [
            ("python -c pass", [py, "-c", "pass"], None),
            ("python -c 'import numpy'", [py, "-c", "import numpy"], None),
            ("pservo --help", [ps, "--help"], "2x numpy"),
            ("pservo --version", [ps, "--version"], "2x numpy"),
            ("pservo check", [ps, "check"], 0.6),
            ("pservo -q --device model:H track --ref step --duration 0.1 --controller fopid",
             [ps, "-q", "--device", "model:H", "--runs", str(work / "r1"), "track", "--ref", "step",
              "--duration", "0.1", "--controller", "fopid"], 0.6),
            ("pservo -q track --ref step --duration 0.1 (sim)",
             [ps, "-q", "--runs", str(work / "r2"), "track", "--ref", "step", "--duration", "0.1"], 1.0),
            ("pservo report (10 runs)", [ps, "report", *run_files], 1.0),
            (f"pservo report --figures (10 runs, {n_figures} figures)",
             [ps, "report", *run_files, "--figures", str(work / "figs2")], "figures"),
        ]
        backend = subprocess.run([py, "-c", "from pservo.devices.sim import kernel; kernel.advance; print(kernel.backend)"],
                                 capture_output=True, text=True, env=env, cwd=work).stdout.strip() or "numba (jit)"
        print(f"load average before: {loadavg()} ({os.cpu_count()} cores); median of {repeats} runs each; "
              f"sim kernel: {backend}")
        medians: dict[str, float] = {}
        cpus: dict[str, float] = {}
        for label, cmd, _ in rows:
            times = [timed(cmd, work, env) for _ in range(repeats)]
            medians[label] = statistics.median(w for w, _ in times)
            cpus[label] = statistics.median(c for _, c in times)
        numpy_s = medians["python -c 'import numpy'"]

        def verdict(t: float, goal, label: str, by: dict) -> str:
            if goal is None:
                return ""
            if goal == "2x numpy":
                return "yes" if t / by["python -c 'import numpy'"] <= 2.0 else "no"
            if goal == "figures":
                per = (t - by["pservo report (10 runs)"]) / max(n_figures, 1)
                return f"{'yes' if per <= 0.3 else 'no'} ({per:.3f} s/figure)"
            return "yes" if t <= goal else "no"

        print()
        print("| command | median wall (s) | / import numpy | median CPU (s) | goal | met (wall) | met (CPU) |")
        print("| --- | --- | --- | --- | --- | --- | --- |")
        for label, _, goal in rows:
            t = medians[label]
            goal_text = {None: "", "2x numpy": "<= 2x import numpy", "figures": "<= 0.3 s per figure"}.get(
                goal, f"<= {goal} s")
            print(f"| `{label}` | {t:.3f} | {t / numpy_s:.2f} | {cpus[label]:.3f} | {goal_text} | "
                  f"{verdict(t, goal, label, medians)} | {verdict(cpus[label], goal, label, cpus)} |")
        print()
        print(f"load average after: {loadavg()}. The goals are for a quiet machine: under load compare the "
              "ratios, and the CPU time (user + system of the process: what a quiet machine's wall time "
              "would be, less waiting for the disk)")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main(sys.argv[1:])

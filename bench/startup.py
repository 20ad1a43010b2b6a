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


def wall(cmd: list[str], cwd: Path, env: dict) -> float:
    t0 = time.perf_counter()
    done = subprocess.run(cmd, cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t1 = time.perf_counter()
    if done.returncode != 0:
        sys.exit(f"bench/startup.py: {' '.join(cmd)} failed ({done.returncode}): {done.stderr.decode()[-400:]}")
    return t1 - t0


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
                                 capture_output=True, text=True, env=env).stdout.strip()
        print(f"load average before: {loadavg()} ({os.cpu_count()} cores); median of {repeats} runs each; "
              f"sim kernel: {backend}")
        medians: dict[str, float] = {}
        for label, cmd, _ in rows:
            medians[label] = statistics.median(wall(cmd, work, env) for _ in range(repeats))
        numpy_s = medians["python -c 'import numpy'"]
        report_s = medians["pservo report (10 runs)"]

        print()
        print("| command | median wall (s) | / import numpy | goal | met |")
        print("| --- | --- | --- | --- | --- |")
        for label, _, goal in rows:
            t = medians[label]
            ratio = t / numpy_s
            if goal is None:
                goal_text, met = "", ""
            elif goal == "2x numpy":
                goal_text, met = "<= 2x import numpy", "yes" if ratio <= 2.0 else "no"
            elif goal == "figures":
                per = (t - report_s) / max(n_figures, 1)
                goal_text = f"<= 0.3 s per figure (here {per:.3f} s)"
                met = "yes" if per <= 0.3 else "no"
            else:
                goal_text, met = f"<= {goal} s", "yes" if t <= goal else "no"
            print(f"| `{label}` | {t:.3f} | {ratio:.2f} | {goal_text} | {met} |")
        print()
        print(f"load average after: {loadavg()}; the goals are for a quiet machine: under load compare the ratios")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main(sys.argv[1:])

"""QA's defects of the command line's error contract (docs/CONTRACTS.md): bad usage or
bad input is ONE line ``pservo: error: ...`` on stderr and exit 2, never a
traceback; an interrupted command exits 130 with one line; results print as
they are (rich markup never eats them)."""

import json
import random
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from pservo.cli.main import cli
from pservo.store.runfile import RunFile

ROOT = Path(__file__).resolve().parents[1]


def _invoke(*args):
    return CliRunner().invoke(cli, [str(a) for a in args], prog_name="pservo")


def _one_error_line(result, code=2):
    lines = result.stderr.strip().splitlines()
    assert result.exit_code == code, (result.exit_code, result.output)
    assert len(lines) == 1 and lines[0].startswith("pservo: error: "), result.stderr
    assert "Traceback" not in result.output and "internal error" not in lines[0]
    return lines[0]


def _python(code: str, *args, timeout=120, **kw):
    """Run ``code`` in a fresh interpreter (real stderr, real signals)."""
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code), *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, cwd=kw.get("cwd"))


def _track_run(tmp, status="complete", controller="pid", n=500):
    rf = RunFile.create(tmp, "track", device={"kind": "sim", "valve": {"centre_v": 5.0}}, rig={},
                        protocol={"ref": "sine", "controller": controller}, controller={"type": controller}, seed=3,
                        attrs={"ref": "sine", "test_window_s": [0.0, 0.5]})
    t = np.arange(n) * 1e-3
    rf.append(np.vstack([t, 0.3 + 0.1 * np.sin(t), 0.3 + 0.09 * np.sin(t), 5 + np.cos(t), np.full(n, 6e5),
                         np.full(n, np.nan), np.full(n, np.nan)]))
    rf.event(0.1, "phase", "test")
    rf.set_metrics({"ise": 1.5e-4, "iae": 1e-3, "max_abs_error": 0.01})
    rf.close(status, "" if status == "complete" else "interrupted by SIGINT (Ctrl-C)")
    return rf.path


# 1: rich markup ate "[aborted]" ------------------------------------------------
def test_report_table_shows_runs_that_are_not_complete(tmp_path):
    paths = [_track_run(tmp_path, "complete", "pid"), _track_run(tmp_path, "aborted", "pid"),
             _track_run(tmp_path, "aborted", "fopid")]
    res = _invoke("report", *paths)
    assert res.exit_code == 0, res.output
    (line,) = [row for row in res.stdout.splitlines() if "sine" in row]
    cells = [c.strip() for c in line.strip("│ ").split("│")]
    assert cells[0] == "sine"
    assert cells[1] == "[aborted]"  # fopid: aborted only (was an empty cell)
    assert cells[2] == "0.00015 [aborted]"  # pid: the complete run's ISE and the aborted one


# 2: Ctrl-C while the command line is imported ------------------------------------
def test_ctrl_c_during_imports_is_one_line_and_130():
    # A KeyboardInterrupt raised while the commands are imported and registered,
    # exactly where Ctrl-C in the first half-second lands.
    code = """
        import sys
        class CtrlC:
            def find_spec(self, name, path=None, target=None):
                if name == "pservo.cli.acquire":
                    raise KeyboardInterrupt
        sys.meta_path.insert(0, CtrlC())
        sys.argv = ["pservo", "track", "--ref", "sine"]
        from pservo.cli.main import main
        main()
    """
    res = _python(code)
    assert res.returncode == 130, res.stderr
    assert res.stderr == "pservo: error: interrupted\n" and res.stdout == ""


def test_real_sigint_early_never_prints_a_traceback(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "pservo", "track", "--ref", "sine"], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out, err = proc.communicate(timeout=0.3)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    # killed before Python's handler exists (-SIGINT, silent), interrupted while
    # importing (one line), or an aborted run (its summary): never a traceback
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert proc.returncode in (130, -signal.SIGINT), err
    if len(err.strip().splitlines()) == 1:
        assert err == "pservo: error: interrupted\n"


# 9: SIGTERM is one Ctrl-C for the analysis commands too ----------------------------
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_tune_interrupted_by_a_signal_is_one_line_and_130(tmp_path, signum):
    proc = subprocess.Popen([sys.executable, "-m", "pservo", "tune", "H", "--controller", "pid"], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first = proc.stderr.readline()  # "tuning pid on H ...": the work has begun
    assert first.startswith("tuning pid on H"), first
    proc.send_signal(signum)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, (proc.returncode, err)
    assert err.strip().splitlines() == ["pservo: error: interrupted"], err
    assert out == "" and not (tmp_path / "pid-tuned.toml").exists()


# 3: a TOML argument that is not UTF-8 (a run file, say) ------------------------------
@pytest.mark.parametrize(
    "args, what",
    [
        (["tune", "{f}", "--controller", "pid"], "model"),
        (["--device", "model:{f}", "check"], "model"),
        (["track", "--ref", "sine", "--controller", "{f}"], "controller"),
        (["--rig", "{f}", "check"], "rig"),
        (["response", "{f}"], "model"),
        (["bode", "{f}"], "model or controller"),
        (["export-controller", "{f}"], "controller"),
    ],
)
def test_toml_that_is_not_utf8_is_bad_input(tmp_path, args, what):
    run = _track_run(tmp_path)
    latin1 = tmp_path / "latin1.toml"
    latin1.write_bytes('expression = "1/s"  # d\xe9bit\n'.encode("latin-1"))
    for f, hint in ((run, True), (latin1, False)):
        res = _invoke(*[a.format(f=f) for a in args])
        line = _one_error_line(res)
        assert f"{what} file {f} is not a UTF-8 TOML file" in line, line
        assert ("this looks like an HDF5 run file" in line) == hint, line


# 4: damaged HDF5 internals --------------------------------------------------------
def test_damaged_run_files_are_bad_input(tmp_path):
    """Fuzz-style, with a fixed seed: damaged copies of a run file written by the
    real writer. Run in a child process: a damaged file may crash HDF5 itself."""
    src = _track_run(tmp_path).read_bytes()
    rnd = random.Random(7)
    files = []
    for k in range(6):
        d = bytearray(src)
        start, step = (2000, 997) if k == 0 else (rnd.randrange(1000, 4000), rnd.randrange(97, 1500))
        for i in range(start, len(d), step):
            d[i] ^= 0xFF if k == 0 else rnd.randrange(1, 256)
        f = tmp_path / f"damaged{k}.h5"
        f.write_bytes(bytes(d))
        files.append(str(f))
    code = """
        import json, sys
        from click.testing import CliRunner
        from pservo.cli.main import cli
        out = []
        for f in sys.argv[2:]:
            for cmd in (["report", f], ["report", f, "--format", "json"],
                        ["export", f, "--format", "csv", "-o", sys.argv[1] + "/x.csv"],
                        ["fit", f, "--model", "tf3", "-o", sys.argv[1] + "/x.toml"]):
                r = CliRunner().invoke(cli, cmd)
                out.append([cmd[0], f, r.exit_code, r.stderr, r.stdout])
        print(json.dumps(out))
    """
    res = _python(code, tmp_path, *files)
    assert res.returncode == 0, res.stderr[-2000:]
    results = json.loads(res.stdout)
    assert len(results) == 4 * len(files)
    for command, f, code, err, out in results:
        lines = err.strip().splitlines()
        if command == "report":  # issue 10: the damaged file is listed as unreadable with its reason, exit 1
            assert code == 1 and len(lines) == 1, (command, f, code, err)
            assert lines[0].startswith("pservo: error: 1 of 1 run files unreadable: ") and f in lines[0], lines[0]
            assert "unreadable" in out and ("not a readable HDF5 run file" in lines[0] or "damaged run file" in lines[0])
            continue
        assert code == 2 and len(lines) == 1, (command, f, code, err)
        assert lines[0].startswith(f"pservo: error: {f}") and ("not a readable HDF5 run file" in lines[0]
                                                                or "damaged run file" in lines[0]), lines[0]
        assert out == ""
    assert not (tmp_path / "x.csv").exists() and not (tmp_path / "x.toml").exists()


def test_open_run_names_the_file_for_damaged_values(tmp_path):
    import h5py

    from pservo.errors import BadInput
    from pservo.store.runfile import open_run

    path = _track_run(tmp_path)
    with h5py.File(path, "r+") as h5:
        h5.attrs["status"] = "complet"
    with pytest.raises(BadInput, match=r"damaged run file: status 'complet'"):
        open_run(path)


# 5: every file write goes one way --------------------------------------------------
@pytest.fixture(scope="module")
def step_run(tmp_path_factory):
    from pservo.runner import run_identify

    result = run_identify("step", runs_dir=tmp_path_factory.mktemp("step"), seed=3)
    assert result.ok, result.reason
    return result.path


def test_fit_into_a_missing_folder_is_bad_input(step_run, tmp_path):
    out = tmp_path / "nonexistent" / "G.toml"
    line = _one_error_line(_invoke("fit", step_run, "--model", "tf3", "-o", out))
    assert f"cannot write the model file {out}: No such file or directory" in line
    assert not out.parent.exists()


def test_controller_file_into_a_missing_folder_is_bad_input(tmp_path):
    from pservo.controllers import load_controller, save_controller_file
    from pservo.errors import BadInput

    with pytest.raises(BadInput, match="cannot write"):
        save_controller_file(tmp_path / "no" / "c.toml", load_controller("pid"))


# 6: usage errors are one line; a bare group shows its help ---------------------------
@pytest.mark.parametrize("args, words", [([], "Usage: pservo [OPTIONS] COMMAND"),
                                         (["identify"], "Usage: pservo identify [OPTIONS] COMMAND")])
def test_a_bare_group_prints_its_help(args, words):
    res = _invoke(*args)
    assert res.exit_code == 0 and res.stderr == ""
    assert res.stdout.startswith(words) and "Commands:" in res.stdout


@pytest.mark.parametrize(
    "args, expected",
    [
        (["track"], "pservo: error: Missing option '--ref' (choose from sine, step, ramp, multistep) "
                    "(see 'pservo track --help')"),
        (["--device", "sim"], "pservo: error: Missing command. (see 'pservo --help')"),
        (["report"], "pservo: error: Missing argument 'RUNS...'. (see 'pservo report --help')"),
        (["identify", "nosuch"], "pservo: error: No such command 'nosuch'. (see 'pservo identify --help')"),
    ],
)
def test_usage_errors_are_one_line(args, expected):
    assert _one_error_line(_invoke(*args)) == expected


# 8: messages that say what is wrong -----------------------------------------------------
def test_a_step_too_large_is_said_to_be_the_reference(tmp_path):
    line = _one_error_line(_invoke("--runs", tmp_path / "runs", "track", "--ref", "step", "--amplitude", "0.3"))
    assert "the approach to the start jumps" not in line
    assert line.startswith("pservo: error: the track reference, with the approach to its start at ")
    assert "jumps by 0.3000 m in one sample" in line
    assert not (tmp_path / "runs").exists() or not list((tmp_path / "runs").iterdir())


@pytest.mark.parametrize(
    "args, what",
    [
        (["track", "--ref", "sine", "--controller", "{d}"], "a controller file or expression"),
        (["response", "H", "--controller", "{d}"], "a controller file or expression"),
        (["export-controller", "{d}"], "a controller file or expression"),
        (["bode", "{d}"], "a model or controller file or expression"),
        (["response", "{d}"], "a model file or expression"),
        (["tune", "{d}", "--controller", "pid"], "a model file or expression"),
    ],
)
def test_a_directory_is_said_to_be_one(tmp_path, args, what):
    d = tmp_path / "adir"
    d.mkdir()
    line = _one_error_line(_invoke("--runs", tmp_path / "runs", *[a.format(d=d) for a in args]))
    assert line == f"pservo: error: {d} is a directory, not {what}"


# 10: a zero model ------------------------------------------------------------------------
def test_tune_a_zero_model_is_one_line(tmp_path):
    zero = tmp_path / "zero.toml"
    zero.write_text('expression = "0"\n')
    res = subprocess.run([sys.executable, "-m", "pservo", "tune", str(zero), "--controller", "pid"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2
    assert res.stderr.splitlines() == [f"pservo: error: the model {zero} is zero: the valve does not move the "
                                       "position, there is nothing to tune"], res.stderr
    assert not (tmp_path / "pid-tuned.toml").exists()


def test_a_protocol_directory_is_said_to_be_one(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "adir").mkdir()
    line = _one_error_line(_invoke("--runs", tmp_path / "runs", "track", "--ref", "sine", "--protocol", "adir"))
    assert line == "pservo: error: adir is a directory, not a protocol file or a shipped protocol name"


def test_a_reference_just_outside_the_soft_limits_says_by_how_much(tmp_path):
    # sine about 0.3 m, amplitude 0.25 + 1e-4: 0.0499..0.5501 against 0.05..0.55
    line = _one_error_line(_invoke("--runs", tmp_path / "runs", "track", "--ref", "sine", "--amplitude", "0.2501"))
    assert "0.0499..0.5501 m" in line and "by 0.0001 m" in line


def test_a_run_of_the_wrong_kind_is_named_with_its_article(tmp_path):
    from pservo.analysis.fit import check_record

    class Record:
        path, kind, interrupted, status, reason = "r.h5", "identify-dft", False, "aborted", "Ctrl-C"

    from pservo.errors import BadInput, RunFailed

    with pytest.raises(BadInput, match="r.h5 is an identify-dft run; this needs an identify-step run"):
        check_record(Record(), "identify-step")
    with pytest.raises(RunFailed, match=r"r.h5 is an aborted run \(Ctrl-C\)"):
        check_record(Record())

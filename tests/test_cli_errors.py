"""QA's defects of the command line's error contract (design.md): bad usage or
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

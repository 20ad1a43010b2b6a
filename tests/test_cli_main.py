"""The command line's contract (docs/CONTRACTS.md): bad usage is one line on stderr and
exit 2, never a traceback; --help on every command."""

import subprocess
import sys

import pytest

from pservo.cli.main import cli


def _pservo(*args):
    return subprocess.run([sys.executable, "-m", "pservo", *args], capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize(
    "args, words",
    [
        (["track", "--ref", "square"], "Invalid value for '--ref'"),
        (["nosuch"], "No such command 'nosuch'"),
        (["--device", "bogus", "check"], "unknown device 'bogus'"),
        (["response", "1/(s+"], "column 6"),
        (["--rig", "nowhere.toml", "check"], "rig file not found"),
    ],
)
def test_bad_usage_is_one_line_and_exit_2(args, words):
    result = _pservo(*args)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("pservo: error: ") and words in lines[0], result.stderr
    assert "Traceback" not in result.stderr and result.stdout == ""


def test_every_command_has_help():
    def walk(group, path):
        for name, command in group.commands.items():
            yield [*path, name]
            if hasattr(command, "commands"):
                yield from walk(command, [*path, name])

    commands = list(walk(cli, []))
    assert {"warmup", "identify", "track", "check", "fit", "tune", "report", "export", "demo", "response",
            "bode", "export-controller", "emulate"} <= {c[0] for c in commands}
    from click.testing import CliRunner

    runner = CliRunner()
    for path in commands:
        result = runner.invoke(cli, [*path, "--help"])
        assert result.exit_code == 0 and "Usage:" in result.output, path

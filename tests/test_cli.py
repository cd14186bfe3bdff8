"""Every command of the CLI answers --help; bad input ends with a message and exit code 2."""

from __future__ import annotations

import subprocess
import sys

import typer
from typer.testing import CliRunner

from spinemotion.cli import build_app


def _command_paths(command, prefix: tuple[str, ...] = ()):
    yield prefix
    for name, sub in getattr(command, "commands", {}).items():
        yield from _command_paths(sub, (*prefix, name))


def test_every_command_has_help():
    app = build_app()
    root = typer.main.get_command(app)
    paths = list(_command_paths(root))
    assert ("bench", "bus") in paths and ("up",) in paths and ("record",) in paths
    runner = CliRunner()
    for path in paths:
        result = runner.invoke(app, [*path, "--help"])
        assert result.exit_code == 0, (path, result.output)
        assert "Usage" in result.output


def test_a_bad_config_is_reported_without_a_traceback(tmp_path):
    bad = tmp_path / "rig.yaml"
    bad.write_text("robot:\n  fri_port: 99999\n")
    result = subprocess.run([sys.executable, "-m", "spinemotion", "config", str(bad)],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert "rig.yaml:2: robot.fri_port" in result.stderr
    assert "Traceback" not in result.stderr

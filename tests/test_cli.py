"""The `rigd` entry point: every command is registered, start-up stays light, errors are one line."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from rig import __version__
from rig.app import cli
from rig.app.cli import COMMANDS
from tests.conftest import REPO


def test_version_and_help(capsys):
    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"rigd {__version__}"
    with pytest.raises(SystemExit) as e:
        cli.main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for name in cli.COMMANDS:
        assert name in out


def test_every_registered_module_defines_its_command():
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert sorted(sub.choices) == sorted(cli.COMMANDS)


def test_one_command_does_not_import_the_learner():
    code = "import sys; from rig.app import cli; cli.build_parser('devices'); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def test_command_found_after_global_options():
    assert cli._command_in(["--log-level", "debug", "capture", "--out", "x"]) == "capture"
    assert cli._command_in(["nonsense"]) is None


def test_log_level_after_the_command(tmp_path, capsys):
    parser = cli.build_parser("capture")
    args = parser.parse_args(["capture", "--out", str(tmp_path), "--scenes", "1", "--log-level", "debug"])
    assert args.log_level == "debug"
    args = parser.parse_args(["--log-level", "warning", "capture", "--out", str(tmp_path), "--scenes", "1"])
    assert args.log_level == "warning"


def test_logging_follows_stderr_so_a_late_thread_never_hits_a_closed_file(monkeypatch):
    """A record logged after stderr was swapped and its old stream closed (pytest's capture
    between tests) goes to the current stderr; no '--- Logging error ---'."""
    import io
    import logging

    old, new = io.StringIO(), io.StringIO()
    monkeypatch.setattr(sys, "stderr", old)
    cli.setup_logging("info")
    old.close()
    monkeypatch.setattr(sys, "stderr", new)
    logging.getLogger("rigd.test").warning("after the swap")
    assert "after the swap" in new.getvalue() and "Logging error" not in new.getvalue()


_HELP_IMPORTS = """
import sys
from rig.app.cli import main
try:
    main([sys.argv[1], "--help"])
except SystemExit as e:
    assert e.code == 0, e.code
print("torch" in sys.modules, file=sys.stderr)
"""


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_help_of_every_command_imports_no_torch(command):
    """`rigd COMMAND --help` answers at once: torch (seconds to import) stays unloaded."""
    p = subprocess.run([sys.executable, "-c", _HELP_IMPORTS, command], capture_output=True,
                       text=True, timeout=60, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert p.returncode == 0, p.stderr
    assert f"rigd {command}" in p.stdout
    assert p.stderr.strip().splitlines()[-1] == "False", f"{command} --help imported torch"

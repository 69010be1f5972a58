"""The `rigd` command line: one entry point, subcommands contributed by each package.

Each command module exposes ``add_parser(subparsers)`` (which sets ``func``) and ``run(args) ->
int``. Project errors (:class:`rig.errors.RigdError`) are printed as one line without a
traceback and exit 2; programming errors keep their traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from rig import __version__
from rig.errors import RigdError

# Command name → module, in `rigd --help` order. Only the module of the command being run is
# imported (the learner's pull in torch, seconds of start-up that `rigd devices` need not pay).
COMMANDS = {
    "capture": "rig.commands.capture",
    "finetune": "rig.commands.finetune",
    "devices": "capture.commands.devices",
    "rail": "capture.commands.rail",
    "calibrate": "calibration.commands.calibrate",
    "train": "online.commands.train",
    "eval": "online.commands.eval",
    "infer": "online.commands.infer",
}
COMMAND_MODULES = tuple(COMMANDS.values())

LOG_LEVELS = ("debug", "info", "warning", "error")
log = logging.getLogger("rigd")


def _load_commands(only: str | None = None) -> list:
    modules = []
    for command, name in COMMANDS.items():
        if only is not None and command != only:
            continue
        try:
            modules.append(importlib.import_module(name))
        except ModuleNotFoundError as e:
            # A command whose module is not installed in this build is left out; a missing
            # dependency *inside* a command module is a real error and keeps its traceback.
            if e.name is None or not name.startswith(e.name):
                raise
    return modules


def _command_in(argv: list[str]) -> str | None:
    """The subcommand named in ``argv`` (skipping global options), if it is a known one."""
    it = iter(argv)
    for a in it:
        if a == "--log-level":
            next(it, None)
        elif not a.startswith("-"):
            return a if a in COMMANDS else None
    return None


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The full parser, or (``only``) one holding just that subcommand."""
    parser = argparse.ArgumentParser(
        prog="rigd",
        description="Multiscopic stereo rig daemon: capture, calibrate, fine-tune online, stream to Rerun.",
    )
    parser.add_argument("--version", action="version", version=f"rigd {__version__}")
    parser.add_argument(
        "--log-level",
        default="info",
        choices=LOG_LEVELS,
        help="log verbosity (logs go to stderr, one line per event)",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in _load_commands(only):
        module.add_parser(sub)
    for cmd in sub.choices.values():
        # `rigd finetune --log-level debug` reads better than `rigd --log-level debug finetune`;
        # SUPPRESS so that an absent sub-option does not hide the global one.
        if not any("--log-level" in a.option_strings for a in cmd._actions):
            cmd.add_argument("--log-level", choices=LOG_LEVELS, default=argparse.SUPPRESS, help="log verbosity")
    return parser


def setup_logging(level: str) -> None:
    logging.basicConfig(
        level=getattr(logging, level.upper()),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
        force=True,
    )


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv == ["--version"]:  # answered without importing any command
        print(f"rigd {__version__}")
        return 0
    parser = build_parser(_command_in(argv))
    args = parser.parse_args(argv)
    setup_logging(args.log_level)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except RigdError as e:
        print(f"rigd {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"rigd {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

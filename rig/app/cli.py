"""The `rigd` command line: one entry point, one module per subcommand in :mod:`rig.app.commands`.

Each command module exposes ``add_parser(subparsers)`` (which sets ``func``) and ``run(args) ->
int``. Project errors (:class:`rig.errors.RigdError`) are printed as one line without a
traceback and exit 2; programming errors keep their traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from rig import __version__
from rig.app.commands.args import add_log_level_arg
from rig.errors import RigdError
from rig.malloc import keep_freed_memory

# Command name → module, in `rigd --help` order. Only the module of the command being run is
# imported (the learner's pull in torch, seconds of start-up that `rigd devices` need not pay).
COMMANDS = {name: f"rig.app.commands.{name}" for name in
            ("capture", "finetune", "devices", "rail", "calibrate", "train", "eval", "infer")}

log = logging.getLogger("rigd")


def _load_commands(only: str | None = None) -> list:
    return [importlib.import_module(name) for command, name in COMMANDS.items()
            if only is None or command == only]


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
    add_log_level_arg(parser, default="info")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in _load_commands(only):
        module.add_parser(sub)
    for cmd in sub.choices.values():
        # `rigd finetune --log-level debug` reads better than `rigd --log-level debug finetune`
        add_log_level_arg(cmd)
    return parser


class StderrHandler(logging.StreamHandler):
    """Writes each record to ``sys.stderr`` as it is *then*, not to the stream that was stderr
    when logging was set up: a thread logging after the caller swapped and closed stderr (a test
    runner's capture, an embedding program) must not hit a closed file."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, _value) -> None:
        pass


def setup_logging(level: str) -> None:
    handler = StderrHandler()
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    logging.basicConfig(level=getattr(logging, level.upper()), handlers=[handler], force=True)


def one_line(e: BaseException) -> str:
    """A project error as one line. An error re-raised from a DataLoader worker carries the
    worker's traceback in its message ("Caught DataError in DataLoader worker process 0.
    Original Traceback …"): its last line is the original message."""
    text = str(e).strip()
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    if len(lines) <= 1:
        return text
    if "Original Traceback" in text:
        last = lines[-1]
        return last.split(": ", 1)[1] if last.startswith(type(e).__name__ + ":") or \
            last.startswith("rig.errors.") else last
    return " ".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # OpenCV's own "[ WARN:0@…] findDecoder …" lines would come before rigd's one-line message;
    # its errors still show. Set before any command imports cv2 (an explicit setting wins).
    os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")
    if argv == ["--version"]:  # answered without importing any command
        print(f"rigd {__version__}")
        return 0
    parser = build_parser(_command_in(argv))
    args = parser.parse_args(argv)
    setup_logging(args.log_level)
    # every learner step frees and reallocates the same memory: keep it (rig/malloc.py)
    keep_freed_memory()
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except RigdError as e:
        print(f"rigd {args.command}: error: {one_line(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"rigd {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

"""Command-line flags that several ``rigd`` commands share, declared once."""

from __future__ import annotations

import argparse
from collections.abc import Callable, Iterable

LOG_LEVELS = ("debug", "info", "warning", "error")


def lazy_choice(load: Callable[[], Iterable[str]]) -> Callable[[str], str]:
    """An argparse ``type`` that accepts one of ``load()``'s names, read when a value is parsed,
    not while ``--help`` is printed (argparse lists ``choices`` in every help text): the names
    may live in a module that imports torch. Give the argument a ``metavar``."""
    def check(value: str) -> str:
        names = list(load())
        if value not in names:
            raise argparse.ArgumentTypeError(
                f"invalid choice: {value!r} (choose from {', '.join(map(repr, names))})")
        return value
    check.__name__ = "choice"
    return check


def add_log_level_arg(p: argparse.ArgumentParser, default=argparse.SUPPRESS) -> None:
    """``--log-level``: globally (default ``info``) and after any command (SUPPRESS, so that an
    absent sub-option does not hide the global one)."""
    p.add_argument("--log-level", choices=LOG_LEVELS, default=default,
                   help="log verbosity (logs go to stderr, one line per event)")


def add_rig_arg(p: argparse.ArgumentParser,
                help: str = "rig YAML file (default: the built-in simulated rig)") -> None:
    p.add_argument("--rig", help=help)


def add_device_arg(p: argparse.ArgumentParser, threads: bool = True) -> None:
    """``--device`` (torch device) and, unless ``threads`` is False, ``--threads``."""
    p.add_argument("--device", default=None,
                   help="torch device (default: cuda if available, else cpu)")
    if threads:
        p.add_argument("--threads", type=int, default=None,
                       help="CPU threads for torch (default: torch's choice); 1 on a busy shared CPU")


def apply_threads(args) -> None:
    import torch

    if getattr(args, "threads", None):
        torch.set_num_threads(max(1, int(args.threads)))


def add_min_width_arg(p: argparse.ArgumentParser) -> None:
    """``--min-width N``: upsample images narrower than N px by a power of two before the
    network (online/network.py ``match_many``)."""
    p.add_argument("--min-width", type=int, default=None, metavar="PX",
                   help="upsample images narrower than PX by a power of two (up to 8×) before "
                        "the network and bring the maps back: the shipped weights were trained "
                        "on 640-px-wide scenes and fail on much smaller ones (a 160×120 camera: "
                        "--min-width 640)")


# online.consistency.DEFAULT_TAU (chosen on the sim; tests/test_consistency.py checks they
# agree): a literal here, so that ``--help`` imports no torch
LR_CHECK_PX = 2.0


def _px_or_off(value: str) -> float:
    try:
        px = float(value)
    except ValueError:
        px = float("nan")
    if not px >= 0:
        raise argparse.ArgumentTypeError(f"expected a threshold in px ≥ 0 (0: off), got {value!r}")
    return px


def add_guide_arg(p: argparse.ArgumentParser) -> None:
    """``--no-guide``: run a guided net without its hint (the multiscopic SGBM proxy of the
    views, online/guide.py), which saves the two SGBM runs per image set; ``--lr-check PX``:
    the unguided net's own left–right check (online/consistency.py)."""
    p.add_argument("--no-guide", dest="guide", action="store_false",
                   help="do not pass the views' multiscopic SGBM proxy to a guided net as its "
                        "hint (faster: no SGBM runs; less accurate at depth edges)")
    p.add_argument("--lr-check", type=_px_or_off, default=LR_CHECK_PX, metavar="PX",
                   help="without the hint (--no-guide, or weights with no guided stage): match "
                        "each pair both ways and replace the center pixels whose two disparities "
                        "differ by more than PX, and the speckles (regions under 100 px), by the "
                        "row's background fill, as StereoSGBM's own left–right check and speckle "
                        f"filter (default {LR_CHECK_PX:g}; 0: off, half the network time)")

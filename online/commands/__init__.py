"""``rigd train``, ``rigd eval`` and ``rigd infer`` (registered in ``rig.cli``)."""

from __future__ import annotations

import argparse


def add_device_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", default=None,
                   help="torch device (default: cuda if available, else cpu)")
    p.add_argument("--threads", type=int, default=None,
                   help="CPU threads for torch (default: torch's choice); 1 on a busy shared CPU")


def apply_threads(args) -> None:
    import torch

    if getattr(args, "threads", None):
        torch.set_num_threads(max(1, int(args.threads)))

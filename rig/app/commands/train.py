"""``rigd train``: offline self-supervised training on recorded scenes.

Single process by default; under ``torchrun --nproc_per_node N -m rig.app.cli train ...``
(WORLD_SIZE > 1) every rank trains on its DistributedSampler share through
DistributedDataParallel and rank 0 prints and writes checkpoints.
"""

from __future__ import annotations

from rig.app.commands.args import add_device_arg, lazy_choice


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "train", help="self-supervised training on recorded scenes",
        description="Train the multiscopic network on recorded scenes (no ground truth used).",
    )
    p.add_argument("--data", action="append", required=True, metavar="DIR",
                   help="folder of scenes (ours or the paper's view0/1/2 layout); repeatable")
    p.add_argument("--preset", default="small", type=lazy_choice(_presets), metavar="PRESET",
                   help="network preset of online/network.py (default: small)")
    p.add_argument("--max-disp", type=int, default=None, help="override the preset's max disparity")
    p.add_argument("--steps", type=int, default=1000, help="optimizer steps in total")
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--crop", type=int, nargs=2, default=(256, 512), metavar=("H", "W"))
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--mode", default="full", type=lazy_choice(_modes), metavar="MODE",
                   help="loss ablation row of online/multiscopic.py (default: full)")
    p.add_argument("--proxy-weight", type=float, default=None, metavar="W",
                   help="weight of the multiscopic SGBM proxy term (default: the loss config's, "
                        "0.2; 0 = the paper's loss exactly; proxies are computed once per scene)")
    p.add_argument("--out", default="runs/train", help="folder for checkpoints (last.pt)")
    start = p.add_mutually_exclusive_group()
    start.add_argument("--resume", nargs="?", const="", default=None, metavar="CKPT",
                       help="continue from CKPT (default OUT/last.pt): weights, optimizer, step")
    start.add_argument("--init", nargs="?", const="", default=None, metavar="CKPT",
                       help="start from CKPT's weights only (default: the shipped "
                            "online/weights/<preset>.pt), fresh optimizer, step 0")
    p.add_argument("--checkpoint-every", type=int, default=200, metavar="STEPS")
    p.add_argument("--log-every", type=int, default=10, metavar="STEPS")
    p.add_argument("--workers", type=int, default=1, help="data loader processes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-amp", action="store_true", help="no mixed precision (CUDA) / bf16 (CPU)")
    p.add_argument("--cpu-bf16", choices=("auto", "true", "false"), default="auto",
                   help="CPU bf16 autocast: auto (where the numerics check finds it right on "
                        "this CPU, checked once per machine), true (without the check), false")
    add_device_arg(p)
    p.set_defaults(func=run)


def _presets() -> list[str]:
    from online.network import PRESETS

    return sorted(PRESETS)


def _modes() -> list[str]:
    from online.multiscopic import MODES

    return list(MODES)


def run(args) -> int:
    from rig.app.commands.train_run import run as run_train

    return run_train(args)

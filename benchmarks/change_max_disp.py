"""Adapter: a checkpoint's weights in a network of another max disparity.

The small preset's uncertainty head is a 3×3 conv over the cost volume's D/4 disparity planes
as channels, so its weight shape depends on ``max_disp`` and ``rigd train --resume`` /
``load_network(max_disp=...)`` refuse a checkpoint trained at another range. Every other tensor
is independent of it. This copies them all, re-initialises only the uncertainty head (as a fresh
network of the new range has it) and drops the optimizer state (Adam's moments of that head
would not fit). Used by the default weights' curriculum (online/weights/README.md).

    python -m benchmarks.change_max_disp IN.pt OUT.pt --max-disp 64 [--no-optimizer]
"""

from __future__ import annotations

import argparse

import torch

from online.checkpoint import read_checkpoint, save_checkpoint
from online.trainer import TrainConfig, Trainer


def change_max_disp(src, dst, max_disp: int, seed: int = 0, optimizer: bool = True) -> list[str]:
    """Write ``dst``: ``src``'s weights in a net with ``max_disp``. Returns the names of the
    re-initialised tensors (those whose shape changed). ``optimizer=False`` leaves the
    optimizer state out entirely: Adam's saved param groups carry a learning rate, which would
    override the lr of a run that loads the file (the daemon's fine-tuning, say)."""
    payload = read_checkpoint(src)
    cfg = TrainConfig.from_dict(payload["config"])
    cfg.max_disp = max_disp
    torch.manual_seed(seed)
    trainer = Trainer(cfg, device="cpu")
    own = trainer.net.state_dict()
    reinit = []
    for k, v in payload["trainer"]["model"].items():
        if k in own and own[k].shape == v.shape:
            own[k] = v
        else:
            reinit.append(k)
    trainer.net.load_state_dict(own)
    trainer.step_count = int(payload["trainer"].get("step", 0))
    extra = dict(payload.get("extra", {}))
    extra["max_disp_changed_from"] = payload["preset_fields"].get("max_disp")
    extra["reinitialised"] = reinit
    if not optimizer:
        extra["note"] = "no optimizer state: a run starting here uses its own lr"
    save_checkpoint(dst, trainer, extra=extra, optimizer=optimizer)
    return reinit


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("src")
    ap.add_argument("dst")
    ap.add_argument("--max-disp", type=int, required=True)
    ap.add_argument("--no-optimizer", action="store_true",
                    help="leave Adam's state out (for shipped default weights)")
    a = ap.parse_args(argv)
    reinit = change_max_disp(a.src, a.dst, a.max_disp, optimizer=not a.no_optimizer)
    print(f"wrote {a.dst} (max disp {a.max_disp}); re-initialised: {', '.join(reinit) or 'none'}")


if __name__ == "__main__":
    main()

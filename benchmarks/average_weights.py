"""Stochastic weight averaging of saved checkpoints: one weights-only checkpoint whose network
is the uniform mean of the given checkpoints' (online/ema.py, ``average_states``).

For checkpoints of one run (one preset, one max disparity), e.g. a leg's ``step_*.pt``; the
output has no optimizer state (Adam's moments belong to none of the averaged weights) and its
step is the newest input's. ``extra["averaged"]`` names every input and its step.

    python -m benchmarks.average_weights OUT.pt IN1.pt IN2.pt [...]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from online.checkpoint import read_checkpoint, save_checkpoint
from online.ema import average_states
from online.trainer import TrainConfig, Trainer


def average_checkpoints(dst, srcs: list) -> dict:
    """Write ``dst``: the mean of ``srcs``' networks, with the config of the newest (largest
    step) input. Returns the extra dict written (the inputs and their steps)."""
    if len(srcs) < 2:
        raise ValueError("average_weights: give at least two checkpoints to average")
    payloads = [read_checkpoint(p) for p in srcs]
    steps = [int(p["trainer"].get("step", 0)) for p in payloads]
    presets = {p["preset"] for p in payloads}
    if len(presets) > 1:
        raise ValueError(f"average_weights: the checkpoints are of presets {sorted(presets)}: "
                         "average checkpoints of one run")
    newest = max(range(len(payloads)), key=steps.__getitem__)
    trainer = Trainer(TrainConfig.from_dict(payloads[newest]["config"]), device="cpu")
    trainer.step_count = steps[newest]
    avg = average_states(p["trainer"]["model"] for p in payloads)
    trainer.net.load_state_dict(avg)  # refuses a state that does not fit the preset
    extra = {"averaged": [{"file": Path(s).name, "step": st}
                          for s, st in zip(srcs, steps, strict=True)],
             "note": "uniform weight average (benchmarks/average_weights.py); no optimizer"}
    save_checkpoint(dst, trainer, extra=extra, model=avg)
    return extra


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dst")
    ap.add_argument("src", nargs="+")
    a = ap.parse_args(argv)
    extra = average_checkpoints(a.dst, a.src)
    print(f"wrote {a.dst}: mean of steps {[e['step'] for e in extra['averaged']]}")


if __name__ == "__main__":
    main()

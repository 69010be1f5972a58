"""Weight averages of one network: an exponential moving average along a run (Polyak–Ruppert
averaging) and the uniform mean of saved checkpoints (stochastic weight averaging).

Why: the held-out score of the default weights' continuation legs moves by ±0.04 × SGBM from
one checkpoint of a run to the next at the same learning rate (docs/RESULTS.md §0f), more than
any leg gained. An average of nearby iterates sits nearer the middle of the region the steps
wander in, and an EMA that starts at the run's initial weights keeps some of them (a
weight-space blend of the start and the fine-tuned net), which is what a fine-tuning leg loses
on the sets it does not train on. Measured once: the mean of the sixth leg's four step files
scored 1.280 × SGBM against 1.273 for its start (its steps 12000 and 13500: 1.227 and 1.303;
docs/RESULTS.md §0g): no gain from averaging there; the tools stay for runs whose iterates
do wander around a better centre.

A state here is a network ``state_dict()``: floating tensors are averaged; integer buffers
(BatchNorm's ``num_batches_tracked``) are counters, taken from the newest state. BatchNorm's
running mean and variance are averaged like the weights: the iterates being averaged are close
(one run, a small learning rate), so their statistics are too.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import Tensor, nn


class WeightEma:
    """``shadow ← decay · shadow + (1 − decay) · weights`` after every step.

    ``decay`` in [0, 1): the average's horizon is about ``1 / (1 − decay)`` steps (0.998: 500).
    The shadow starts as a copy of the net's weights when the EMA is made (the run's start).
    """

    def __init__(self, net: nn.Module, decay: float) -> None:
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"EMA decay {decay}: give a number in [0, 1), e.g. 0.998")
        self.decay = float(decay)
        self.updates = 0
        self.shadow: dict[str, Tensor] = {k: v.detach().clone()
                                          for k, v in net.state_dict().items()}

    @torch.no_grad()
    def update(self, net: nn.Module) -> None:
        """Fold the net's current weights into the shadow (call after each optimizer step)."""
        for k, v in net.state_dict().items():
            s = self.shadow[k]
            if s.is_floating_point():
                s.lerp_(v.detach().to(s.dtype), 1.0 - self.decay)
            else:
                s.copy_(v)
        self.updates += 1

    def load_shadow(self, state: dict[str, Tensor], updates: int) -> None:
        """Continue an EMA saved by a run that is resumed (its shadow and update count)."""
        missing = set(self.shadow) ^ set(state)
        if missing:
            raise ValueError(f"EMA state does not fit this network (tensors {sorted(missing)[:3]}"
                             "…): resume it with the network it was saved with")
        for k, v in state.items():
            self.shadow[k].copy_(v)
        self.updates = int(updates)


def average_states(states: Iterable[dict[str, Tensor]]) -> dict[str, Tensor]:
    """Uniform mean of N network states (same keys and shapes): floating tensors averaged in
    float64 then cast back, integer buffers from the last state."""
    states = list(states)
    if not states:
        raise ValueError("average_states: no states given")
    keys = set(states[0])
    for i, s in enumerate(states[1:], 1):
        if set(s) != keys:
            raise ValueError(f"state {i} has other tensors than state 0: average checkpoints "
                             "of one network preset")
    out: dict[str, Tensor] = {}
    for k, v0 in states[0].items():
        if v0.is_floating_point():
            acc = torch.zeros(v0.shape, dtype=torch.float64)
            for s in states:
                if s[k].shape != v0.shape:
                    raise ValueError(f"{k}: shape {tuple(s[k].shape)} vs {tuple(v0.shape)}: "
                                     "average checkpoints of one max disparity")
                acc += s[k].detach().to("cpu", torch.float64)
            out[k] = (acc / len(states)).to(v0.dtype)
        else:
            out[k] = states[-1][k].detach().clone()
    return out

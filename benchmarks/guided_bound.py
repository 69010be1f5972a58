"""How far below the no-network baseline any fusion of the hint and the network can go.

Issue 22 asks the guided output for Bad-2 ≤ 0.8× the no-network proxy + row fill's. The guided
stage passes the hint through where the hint is kept (online/guide.py), so its errors there are
the hint's; only the holes are its own. This splits every estimate's Bad-2 (% of all pixels
with ground truth) into the hint's kept pixels and its holes, on the held-out sets of
benchmarks/heldout_eval.py, and adds two fusions and a bound:

- ``hint | net``: the hint where kept, the unguided net in the holes (no learning);
- ``guided, border open``: the guided stage with a hole that reaches the image's border on its
  row (SGBM's blank strip at the left: the right view does not see it) left uncapped, the
  interior holes capped at the row's background + 1 px as shipped
  (``RefineStage.cap_border_holes = False``);
- ``oracle``: per pixel the best of the hint and the unguided net where the hint is kept, and
  the best of the row fill, the guided output and the unguided net in the holes — a selector
  that reads the ground truth. No fusion of these estimates can do better, so where
  ``oracle / proxy`` is above 0.8 the bar needs a better network, not a better fusion.

    RIGD_EVAL_DATA=... python -m benchmarks.guided_bound [--checkpoint C] [--threads 1]

Prints the table, writes benchmarks/results/guided_bound.json.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from benchmarks.common import report
from benchmarks.depth_results import net_predict
from benchmarks.heldout_eval import GUIDE_PROXY, fill_holes, proxied, require_sets, trainer_from
from online.checkpoint import DEFAULT_WEIGHTS


def error_budget(gt: np.ndarray, keep: np.ndarray, est: dict[str, np.ndarray],
                 thr: float = 2.0) -> dict[str, float]:
    """Bad-``thr`` of each estimate as a % of all pixels with ground truth (gt > 0), whole and
    split into the hint's kept pixels (``keep``) and its holes — so ``kept + holes = all``.

    ``est`` (each (H, W) px, like ``gt``) must hold ``hint`` (any value in the holes),
    ``fill`` (the hint with its holes filled), ``guided`` and ``unguided`` (other keys are
    scored too). Also returns the ``hint | net`` fusion and the ``oracle`` bound of the module
    docstring (over the four named estimates)."""
    known = np.isfinite(gt) & (gt > 0)
    n = max(1, int(known.sum()))
    kept, holes = known & keep, known & ~keep
    bad = {k: np.abs(np.nan_to_num(v, nan=1e9) - gt) > thr for k, v in est.items()}
    bad["hint | net"] = np.where(keep, bad["hint"], bad["unguided"])
    bad["oracle"] = np.where(keep, bad["hint"] & bad["unguided"],
                             bad["fill"] & bad["guided"] & bad["unguided"])
    out = {}
    for k, b in bad.items():
        if k == "hint":
            continue  # in the kept pixels it is the fill; in the holes it has no value
        out[f"{k} kept"] = float(b[kept].sum()) / n * 100
        out[f"{k} holes"] = float(b[holes].sum()) / n * 100
        out[k] = out[f"{k} kept"] + out[f"{k} holes"]
    out["kept share"] = float(kept.sum()) / n * 100
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default=str(DEFAULT_WEIGHTS))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="two scenes per set")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    sets = require_sets("guided_bound", args.quick)
    tr = trainer_from(Path(args.checkpoint), 0.0, 1e-4)  # inference only
    if not tr.guided:
        raise SystemExit(f"guided_bound: {args.checkpoint} has no guided stage")
    stage = tr.net.guide_stage
    rows, per_set = [], {}
    for name, scenes in sets:
        budgets = []
        for mv, hint in zip(scenes, proxied(scenes, GUIDE_PROXY), strict=True):
            gt = np.nan_to_num(mv.gt_disparity.astype(np.float32), nan=0.0)
            est = {"hint": hint.proxy, "fill": fill_holes(hint.proxy, hint.keep),
                   "guided": net_predict(tr, mv, hint), "unguided": net_predict(tr, mv)}
            stage.cap_border_holes = False
            try:
                est["guided, border open"] = net_predict(tr, mv, hint)
            finally:
                stage.cap_border_holes = True
            budgets.append(error_budget(gt, hint.keep, est))
        m = {k: float(np.mean([b[k] for b in budgets])) for k in budgets[0]}
        per_set[name] = m
        rows.append([name, len(scenes), m["fill"], m["fill kept"], m["guided"], m["guided holes"],
                     m["unguided"], m["unguided holes"], m["hint | net"],
                     m["guided, border open"], m["oracle"], m["guided"] / m["fill"],
                     m["guided, border open"] / m["fill"], m["oracle"] / m["fill"]])
        print(f"[guided_bound] {name}: done", flush=True)
    report("guided_bound",
           ["set", "scenes", "proxy+fill Bad-2 %", "of it in kept px", "guided", "guided in holes",
            "unguided", "unguided in holes", "hint | net", "guided, border open", "oracle",
            "guided / proxy", "border open / proxy", "oracle / proxy (bar 0.8)"],
           rows, {"checkpoint": args.checkpoint, "per_set": per_set})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

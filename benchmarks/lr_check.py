"""The unguided net with and without its own left–right check (online/consistency.py), on the
sim's validation scenes (ideal and hard) for the threshold τ, then — with one τ fixed — on the
held-out sets (``--heldout``; docs/RESULTS.md §0, the evaluation split).

Methods, center→right and (three views) both side pairs fused by σ: ``net`` plain; ``lr τ``
checked both ways, the failing pixels background-filled; ``lr τ+sp`` the same with
StereoSGBM's speckle filter after the check (what ``rigd infer --no-guide`` writes since
2026-12-24). Per set: EPE px, Bad-2 % over every pixel with ground truth, Bad-2 in the occluded
region (where the sim knows it) and the share of pixels filled.

    python -m benchmarks.lr_check --threads 1 [--tau 0.5 1 2] [--n 8] [--heldout --tau T]
        [--checkpoint C] [--out benchmarks/results/lr_check.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from benchmarks.depth_results import _occluded, _view_tensors, sim_set, trainer_from
from capture.multiview import Multiview
from online.checkpoint import DEFAULT_WEIGHTS
from online.consistency import MemoMatcher, checked_match, trainer_matcher
from online.fusion import fuse_sides
from online.metrics import disparity_metrics
from online.sgbm import SPECKLE_WINDOW
from online.trainer import Trainer

ROOT = Path(__file__).resolve().parent.parent
VAL_SEED = 777  # the training runs' validation scenes (benchmarks/train_default.py): never trained on


def predict(tr: Trainer, mv: Multiview, taus: list[float]) -> dict[str, dict[str, tuple]]:
    """method ("net", "lr τ", "lr τ+sp") → output ("right": center→right alone; with a left
    view also "both": the side pairs fused) → (disparity (H, W) reference px, share of pixels
    filled)."""
    views = [v for v in ("left", "right") if v in mv.images]
    t = _view_tensors(mv, ["center", *views])
    scales = {v: float(mv.scale(v)) for v in views}
    match = MemoMatcher(trainer_matcher(tr))
    outputs = {"right": ["right"], **({"both": views} if len(views) > 1 else {})}
    res: dict[str, dict[str, tuple]] = {"net": {}}
    for name, vs in outputs.items():
        sides = {v: t[v] for v in vs}
        d, _ = fuse_sides(match(t["center"], sides), scales)
        res["net"][name] = (d[0, 0].numpy(), 0.0)
        for tau in taus:
            for tag, window in ((f"lr {tau:g}", 0), (f"lr {tau:g}+sp", SPECKLE_WINDOW)):
                d, _, kept = checked_match(match, t["center"], sides, tau, scales, window)
                res.setdefault(tag, {})[name] = (d[0, 0].numpy(), float((~kept).float().mean()))
    return res


def score(scenes: list[Multiview], tr: Trainer, taus: list[float]) -> dict[str, dict[str, dict]]:
    """method → output → mean over scenes of epe, bad2 (% of pixels with ground truth),
    occluded bad2 (nan without an occlusion map) and the filled share (%)."""
    rows: dict[tuple[str, str], list[dict[str, float]]] = {}
    for mv in scenes:
        gt = np.nan_to_num(mv.gt_disparity.astype(np.float32), nan=0.0)
        known = np.isfinite(gt) & (gt > 0)
        occ = _occluded(mv)
        for method, outs in predict(tr, mv, taus).items():
            for name, (d, filled) in outs.items():
                m = disparity_metrics(d, gt, valid=known)
                occ_bad2 = (disparity_metrics(d, gt, valid=known & occ)["bad2"]
                            if occ is not None and (known & occ).any() else float("nan"))
                rows.setdefault((method, name), []).append(
                    {"epe": m["epe"], "bad2": m["bad2"], "occ_bad2": occ_bad2,
                     "filled": 100.0 * filled})
    out: dict[str, dict[str, dict]] = {}
    for (method, name), rs in rows.items():
        out.setdefault(method, {})[name] = {
            k: float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")
            for k in rs[0] for v in [np.array([r[k] for r in rs])]}
    return out


def table(results: list[dict]) -> str:
    lines = ["| set | output | method | EPE px | Bad-2 % | occluded Bad-2 % | filled % |",
             "|---|---|---|---|---|---|---|"]
    for r in results:
        for method, outs in r["methods"].items():
            for name, m in outs.items():
                lines.append(f"| {r['set']} | {name} | {method} | {m['epe']:.3f} | {m['bad2']:.2f} | "
                             f"{m['occ_bad2']:.2f} | {m['filled']:.1f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.lr_check", description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", type=Path, default=DEFAULT_WEIGHTS)
    p.add_argument("--tau", type=float, nargs="+", default=[0.5, 1.0, 2.0],
                   help="left–right thresholds to compare, px (default 0.5 1 2)")
    p.add_argument("--n", type=int, default=8, help="sim scenes per set (default 8)")
    p.add_argument("--heldout", action="store_true",
                   help="score the held-out sets instead of the sim (one τ: choose it on the sim)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "lr_check.json")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.heldout:
        from benchmarks.heldout_eval import require_sets

        if len(args.tau) != 1:
            p.error("--heldout: expected one --tau, chosen on the sim first")
        sets = require_sets(p.prog)
    else:
        sets = [(f"sim ideal (seed {VAL_SEED})", sim_set(VAL_SEED, args.n, hard=False)),
                (f"sim hard (seed {VAL_SEED})", sim_set(VAL_SEED, args.n, hard=True))]
    tr = trainer_from(args.checkpoint, 0.0, 1e-4)  # inference only: lr unused
    results = []
    for name, scenes in sets:
        t0 = time.monotonic()
        methods = score(scenes, tr, args.tau)
        results.append({"set": name, "n_scenes": len(scenes), "methods": methods,
                        "time_s": time.monotonic() - t0})
        print(f"[lr_check] {name}: {len(scenes)} scenes in {results[-1]['time_s']:.0f} s", flush=True)
    print(table(results))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"benchmark": "lr_check", "checkpoint": str(args.checkpoint),
                                    "date": time.strftime("%Y-%m-%d %H:%M"), "results": results},
                                   indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

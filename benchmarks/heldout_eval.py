"""The yardstick: every method on real scenes that no training run reads (docs/RESULTS.md §0,
"The evaluation split"), and where the guided stage's own estimate stands against the row fill.

Sets (each skipped when its data is absent): the shared Middlebury triplets (views one step
apart, ``../shared/data`` or ``$RIGD_DATA``), the shared KITTI 2015 frames, and under
``$RIGD_EVAL_DATA`` KITTI 2012 frames, more KITTI 2015 frames (both two views, half size) and
Middlebury 2014 quarter-size scenes (``middlebury2014/<scene>/im0.png, im1.png, disp0GT.pfm``).
Methods, all center→right:

- ``sgbm``: OpenCV StereoSGBM, invalid pixels background-filled (what a user runs instead);
- ``proxy_fill``: no network — the guided stage's hint (the multiscopic proxy, GUIDE_PROXY; on
  a pair SGBM's left–right check alone) with its holes filled by the row's background
  (online/baseline.py, ``rigd eval --method proxy``);
- ``net``: the weights unguided; ``net_lr``: unguided with the net's own left–right check
  (online/consistency.py: the pair matched both ways, disagreeing pixels background-filled —
  what ``rigd infer --no-guide`` writes for a pair); ``guided``: the weights with the hint (the guided stage);
  on three-view sets also ``both`` (unguided and guided): both side pairs matched, each pixel
  from the pair with the smaller σ — what ``rigd infer CENTER RIGHT LEFT`` writes.

Per set: EPE px, Bad-1 and Bad-2 % over every pixel with ground truth (per-scene means). Then
**the hint's holes** (pixels with ground truth where the hint has no value: occlusions,
textureless areas, SGBM's blank border): the row fill of the hint against the guided output
(there: the net's map re-anchored to the hints around it and capped at the fill + 1 px) and the
unguided net, over all hole pixels and split into occluded (in a side view) / low texture /
other. The guided stage keeps its place only where its holes beat the row fill.

    python -m benchmarks.heldout_eval --threads 1 [--checkpoint C ...] [--out docs/results/heldout.json]

``--checkpoint`` adds the ``net`` and ``guided`` rows of other weights (labelled by file name)
beside the shipped ones.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from benchmarks.common import eval_data_dir, shared_data_dir
from benchmarks.depth_results import (
    _occluded,
    middlebury_set,
    net_predict,
    net_predict_checked,
    net_predict_views,
    proxied,
    sgbm_predict,
    trainer_from,
)
from capture.multiview import Multiview
from online.adapt import ProxiedScene
from online.baseline import fill_holes
from online.checkpoint import DEFAULT_WEIGHTS
from online.guide import GUIDE_PROXY
from online.metrics import disparity_metrics
from online.regions import region_masks
from rig.malloc import keep_freed_memory

ROOT = Path(__file__).resolve().parent.parent
KEYS = ("epe", "bad1", "bad2")
HOLE_PARTS = ("holes", "holes_occluded", "holes_low_texture", "holes_other")


# ------------------------------------------------------------------------------- sets

def kitti_set(root: Path, set_name: str, n: int = 0, scale: float = 0.5) -> list[Multiview]:
    """The KITTI frames of ``root/<set_name>`` (capture.datasets.KITTI_LAYOUTS) at ``scale``."""
    from capture.datasets import kitti_frames, load_kitti

    frames = kitti_frames(root, set_name)
    return [load_kitti(f, scale) for f in (frames[:n] if n else frames)]


def middlebury2014_set(root: Path, n: int = 0, scale: float = 1.0) -> list[Multiview]:
    """The MiddEval3 quarter-size scenes of ``root/middlebury2014`` at ``scale`` of that size
    (at 1, their disparities, up to ~63 px, fit the small preset's 64)."""
    from capture.datasets import load_middlebury2014, middlebury2014_scenes

    scenes = middlebury2014_scenes(root)
    return [load_middlebury2014(d, scale) for d in (scenes[:n] if n else scenes)]


def _size(scale: float) -> str:
    return {1.0: "full", 0.5: "half", 0.25: "quarter", 0.125: "eighth"}.get(scale, f"{scale:g}×")


#: every held-out set, in the tables' order: the shared data's two, then $RIGD_EVAL_DATA's three
SET_KEYS = ("middlebury", "kitti2015", "kitti2012", "kitti2015more", "middlebury2014")
#: where each key's data lives (for the message when it is absent)
SHARED_KEYS = ("middlebury", "kitti2015")


def heldout_set(key: str, n: int = 0, scale: float = 1.0) -> tuple[str, list[Multiview]] | None:
    """(name, scenes with ground truth) of the held-out set ``key`` (:data:`SET_KEYS`), None
    when its data is not here; ``n``: its first n scenes (0: all); ``scale``: a two-view set at
    that fraction of its usual size (KITTI half, Middlebury 2014 quarter), the Middlebury
    triplets (one size) then None."""
    if key not in SET_KEYS:
        raise KeyError(key)
    root = shared_data_dir() if key in SHARED_KEYS else eval_data_dir()
    if root is None:
        return None
    k, m = 0.5 * scale, 0.25 * scale
    if key == "middlebury":
        return ("Middlebury triplets (shared)", middlebury_set(root, n)) if scale == 1.0 else None
    if key == "kitti2015":
        return f"KITTI 2015 (shared, {_size(k)} size)", kitti_set(root, "kitti2015", n, k)
    if key == "kitti2012":
        return f"KITTI 2012 (RIGD_EVAL_DATA, {_size(k)} size)", kitti_set(root, "kitti2012", n, k)
    if key == "kitti2015more":
        return (f"KITTI 2015 more (RIGD_EVAL_DATA, {_size(k)} size)",
                kitti_set(root, "kitti2015", n, k))
    return f"Middlebury 2014 (RIGD_EVAL_DATA, {_size(m)} size)", middlebury2014_set(root, n, scale)


def heldout_sets(quick: bool = False, scale: float = 1.0) -> list[tuple[str, list[Multiview]]]:
    """(name, scenes) of every held-out set whose data is here (:func:`heldout_set`);
    ``quick``: two scenes each."""
    sets = [heldout_set(key, 2 if quick else 0, scale) for key in SET_KEYS]
    return [s for s in sets if s is not None and s[1]]


def require_sets(prog: str, quick: bool = False,
                 scale: float = 1.0) -> list[tuple[str, list[Multiview]]]:
    """:func:`heldout_sets`, or exit with one line naming where the data is looked for."""
    sets = heldout_sets(quick, scale)
    if not sets:
        raise SystemExit(f"{prog}: no held-out set found: expected ../shared/data (or "
                         "$RIGD_DATA) and/or $RIGD_EVAL_DATA; see docs/RESULTS.md §0")
    return sets


# ------------------------------------------------------------------------------- scoring

def _masks(mv: Multiview, hint: ProxiedScene, gt: np.ndarray) -> dict[str, np.ndarray]:
    """"all" (ground truth known) and the hint's holes, whole and split by region type."""
    known = np.isfinite(gt) & (gt > 0)
    holes = known & ~hint.keep
    reg = region_masks(mv.images["center"], gt, _occluded(mv))
    occ, low = holes & reg["occluded"], holes & reg["low_texture"]
    return {"all": known, "holes": holes, "holes_occluded": occ, "holes_low_texture": low,
            "holes_other": holes & ~occ & ~low}


def _score(pred: np.ndarray, gt: np.ndarray, masks: dict[str, np.ndarray]) -> dict[str, float]:
    out = {}
    for part, m in masks.items():
        met = disparity_metrics(pred, gt, valid=m)
        out.update({f"{part}_{k}": met[k] for k in KEYS})
        out[f"{part}_n"] = met["n"]
    return out


def _mean(rows: list[dict]) -> dict[str, float]:
    keys = [k for k in rows[0] if k != "scene"]
    out = {}
    for k in keys:
        vals = [r[k] for r in rows if np.isfinite(r[k])]
        out[k] = float(np.mean(vals)) if vals else float("nan")
    return out


def evaluate_set(name: str, scenes: list[Multiview], weights: dict[str, Path],
                 auto: frozenset[str] = frozenset()) -> dict:
    """Every method of the module docstring on ``scenes`` (with ground truth); ``weights``:
    label → checkpoint, each scored unguided (``<label>``) and guided (``<label>_guided``, when
    the net has a guided stage); the labels in ``auto`` at the scale each scene's disparities
    suit the net (online/network.py ``match_auto``). Returns per-method per-scene rows and
    means, the hint's density and the share of ground-truth pixels in its holes."""
    t0 = time.monotonic()
    hints = proxied(scenes, GUIDE_PROXY)  # ground truth removed: the hint never sees it
    preds: dict[str, list[np.ndarray]] = {
        "sgbm": [sgbm_predict(mv) for mv in scenes],
        "proxy_fill": [fill_holes(h.proxy, h.keep) for h in hints],
    }
    three = all("left" in mv.images for mv in scenes)
    for label, path in weights.items():
        tr = trainer_from(Path(path), 0.0, 1e-4)  # inference only: lr unused
        runs = {label: None}
        if tr.guided:
            runs[f"{label}_guided"] = hints
        got: dict[str, list[np.ndarray]] = {}
        for tag, guides in runs.items():
            gs = guides or [None] * len(scenes)
            if three:
                # what `rigd infer` writes for a three-view set too: both side pairs, each
                # pixel from the pair with the smaller σ (a pixel hidden in the right view is
                # seen in the left); one match of both pairs gives center→right as well
                both = [net_predict_views(tr, mv, h, label in auto)
                        for mv, h in zip(scenes, gs, strict=True)]
                got[tag] = [r for r, _ in both]
                got[tag.replace(label, f"{label}_both", 1)] = [f for _, f in both]
            elif guides is None:  # the pair and its reverse: the plain and the checked row
                pairs = [net_predict_checked(tr, mv, label in auto) for mv in scenes]
                got[tag] = [p for p, _ in pairs]
                got[f"{label}_lr"] = [c for _, c in pairs]
            else:
                got[tag] = [net_predict(tr, mv, h, label in auto)
                            for mv, h in zip(scenes, gs, strict=True)]
        if f"{label}_lr" not in got:  # three views: the batched match above gave no reverse
            got[f"{label}_lr"] = [net_predict_checked(tr, mv, label in auto)[1] for mv in scenes]
        for tag in (label, f"{label}_lr", f"{label}_guided", f"{label}_both",
                    f"{label}_both_guided"):
            if tag in got:  # the tables' order: unguided, guided, then both side pairs
                preds[tag] = got[tag]
    res: dict = {"set": name, "n_scenes": len(scenes), "methods": {}}
    masks = []
    for mv, h in zip(scenes, hints, strict=True):
        gt = np.nan_to_num(mv.gt_disparity.astype(np.float32), nan=0.0)
        masks.append((gt, _masks(mv, h, gt)))
    for method, ps in preds.items():
        rows = [{"scene": str(mv.extra.get("scene", "?")), **_score(p, gt, m)}
                for mv, p, (gt, m) in zip(scenes, ps, masks, strict=True)]
        res["methods"][method] = {"mean": _mean(rows), "scenes": rows}
    res["hint_density"] = float(np.mean([h.keep.mean() for h in hints]))
    res["holes_share"] = float(np.mean([m["holes"].sum() / max(1, m["all"].sum())
                                        for _, m in masks]))
    res["time_s"] = time.monotonic() - t0
    return res


def run(sets: list[tuple[str, list[Multiview]]], weights: dict[str, Path],
        auto: frozenset[str] = frozenset()) -> dict:
    results = []
    for name, scenes in sets:
        r = evaluate_set(name, scenes, weights, auto)
        print(f"[heldout] {name}: {len(scenes)} scenes in {r['time_s']:.0f} s", flush=True)
        results.append(r)
    return {"results": results, "weights": {k: str(v) for k, v in weights.items()},
            "date": time.strftime("%Y-%m-%d %H:%M")}


# ------------------------------------------------------------------------------- tables

LABELS = {"sgbm": "StereoSGBM center→right", "proxy_fill": "no network: proxy + row fill"}


def _label(method: str) -> str:
    if method in LABELS:
        return LABELS[method]
    mode = "guided" if method.endswith("_guided") else "unguided"
    method = method.removesuffix("_guided")
    if method.endswith("_both"):
        return f"{method.removesuffix('_both')}, {mode}, both side pairs (rigd infer with LEFT)"
    if method.endswith("_lr"):
        return f"{method.removesuffix('_lr')}, unguided, own left–right check (rigd infer --no-guide)"
    return f"{method}, {mode}"


def _f(x: float) -> str:
    return "–" if not np.isfinite(x) else f"{x:.2f}"


def table_all(results: list[dict]) -> str:
    """Set × method: EPE px, Bad-1 %, Bad-2 % over every pixel with ground truth."""
    lines = ["| set | scenes | method | EPE px | Bad-1 % | Bad-2 % |",
             "| --- | --- | --- | --- | --- | --- |"]
    for r in results:
        for method, v in r["methods"].items():
            m = v["mean"]
            lines.append(f"| {r['set']} | {r['n_scenes']} | {_label(method)} | "
                         f"{_f(m['all_epe'])} | {_f(m['all_bad1'])} | {_f(m['all_bad2'])} |")
    return "\n".join(lines)


def table_holes(results: list[dict]) -> str:
    """In the hint's holes: the row fill against the guided output and the unguided net."""
    lines = ["| set | holes (% of GT px) | method | holes EPE | holes Bad-2 % | occluded EPE / "
             "Bad-2 | low texture EPE / Bad-2 | other EPE / Bad-2 |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        for method, v in r["methods"].items():
            if method == "sgbm":
                continue
            m = v["mean"]
            parts = " | ".join(f"{_f(m[f'{p}_epe'])} / {_f(m[f'{p}_bad2'])}"
                               for p in HOLE_PARTS[1:])
            lines.append(f"| {r['set']} | {r['holes_share'] * 100:.1f} | "
                         f"{'row fill of the hint' if method == 'proxy_fill' else _label(method)} | "
                         f"{_f(m['holes_epe'])} | {_f(m['holes_bad2'])} | {parts} |")
    return "\n".join(lines)


def verdict(results: list[dict], label: str = "default") -> list[str]:
    """One line per set: does the guided stage beat the row fill in the hint's holes?"""
    out = []
    for r in results:
        ms = r["methods"]
        if f"{label}_guided" not in ms:
            continue
        g, f = ms[f"{label}_guided"]["mean"], ms["proxy_fill"]["mean"]
        wins = (g["holes_bad2"] < f["holes_bad2"]) + (g["holes_epe"] < f["holes_epe"])
        say = {2: "the guided stage wins", 1: "mixed", 0: "the row fill wins"}[wins]
        out.append(f"{r['set']}: in the holes, {label} guided {g['holes_epe']:.2f} px / "
                   f"{g['holes_bad2']:.1f} % against the row fill's {f['holes_epe']:.2f} px / "
                   f"{f['holes_bad2']:.1f} %: {say}")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", action="append", default=[], metavar="C",
                    help="also score these weights (repeatable; label: the file's stem)")
    ap.add_argument("--weights", default=str(DEFAULT_WEIGHTS),
                    help="the weights of the 'default' rows (default: the shipped ones)")
    ap.add_argument("--quick", action="store_true", help="two scenes per set")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--scale", type=float, default=1.0,
                    help="the two-view sets at this fraction of their usual size (KITTI half, "
                         "Middlebury 2014 quarter): how the net holds at other widths")
    ap.add_argument("--auto-scale", action="store_true",
                    help="also score every set of weights at the scale each scene's "
                         "disparities suit the net (online/network.py match_auto; rows "
                         "'<label>-auto')")
    ap.add_argument("--out", default=str(ROOT / "docs" / "results" / "heldout.json"))
    args = ap.parse_args(argv)
    keep_freed_memory()
    torch.set_num_threads(args.threads)
    weights = {"default": Path(args.weights)}
    for c in args.checkpoint:
        label = Path(c).stem
        weights[label if label not in weights else f"{label}_{len(weights)}"] = Path(c)
    auto = frozenset(f"{label}-auto" for label in weights) if args.auto_scale else frozenset()
    weights.update({a: weights[a.removesuffix("-auto")] for a in sorted(auto)})
    sets = require_sets("heldout_eval", args.quick, args.scale)
    res = run(sets, weights, auto)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=1, default=float))
    print(table_all(res["results"]))
    print()
    print(table_holes(res["results"]))
    print()
    for label in weights:
        print("\n".join(verdict(res["results"], label)))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

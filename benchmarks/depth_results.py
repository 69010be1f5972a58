"""The depth the user gets: the learned matcher beside StereoSGBM on every set we have, per
region type, before and after adaptation (the ``depth`` section of make_results).

Sets: fresh sim scenes of seeds never used in training (the ideal sim, seed 4242, and the hard
sim, seed 4243: low texture, repeated patterns, thin structures, per-camera photometry), the
shared Middlebury triplets (views one step apart) and the shared KITTI 2015 frames (two views,
half size). Methods: the default weights (bf16, as the daemon runs them), StereoSGBM (OpenCV's
recommended P1/P2, invalid pixels background-filled, as a user would run it), and the default
weights after adaptation on the set itself (all scenes together, no ground truth: the
self-supervised loss + the multiscopic proxy, the held-back loss guarding a rollback), with the
paper's loss alone (proxy weight 0) as the ablation row. Regions: online/regions.py.

    python -m benchmarks.depth_results [--quick] [--weights W] [--out docs/results/depth.json]
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from benchmarks.common import shared_data_dir
from capture.multiview import Multiview
from online.adapt import AdaptConfig, ProxiedScene, adapt
from online.checkpoint import DEFAULT_WEIGHTS, load_checkpoint
from online.consistency import DEFAULT_TAU, MemoMatcher, checked_match, trainer_matcher
from online.fusion import fuse_sides
from online.guide import GUIDE_PROXY, map_guides
from online.multiscopic import LossConfig
from online.proxy import ProxyConfig, proxy_stats
from online.regions import REGIONS, metrics_by_region, region_masks
from online.sgbm import sgbm_disparity
from online.trainer import TrainConfig, Trainer
from rig.malloc import keep_freed_memory

ROOT = Path(__file__).resolve().parent.parent
SIM_SEED, HARD_SEED = 4242, 4243  # never used in training (benchmarks/train_default.py)
MAX_DISP = 64


# ------------------------------------------------------------------------------- sets

def sim_set(seed: int, n: int, hard: bool, size=(640, 480)) -> list[Multiview]:
    from capture.sim import SimConfig, SimRig

    w, h = size
    cfg = SimConfig(width=w, height=h, focal_px=0.875 * w, seed=seed, relayout_every=1,
                    realism=1.0 if hard else 0.0)
    rig = SimRig(cfg)
    out = []
    for i in range(n):
        mv = rig.capture()
        mv.extra["scene"] = f"{'hard' if hard else 'sim'}-{seed}-{i}"
        out.append(mv)
    return out


def middlebury_set(root: Path, n: int = 0) -> list[Multiview]:
    from capture.datasets import load_middlebury, middlebury_scenes

    scenes = [load_middlebury(d, step=1) for d in middlebury_scenes(root)]
    return scenes[:n] if n else scenes


def kitti_set(root: Path, n: int = 0) -> list[Multiview]:
    from capture.datasets import kitti_frames, load_kitti

    frames = kitti_frames(root)
    return [load_kitti(f, 0.5) for f in (frames[:n] if n else frames)]


# ------------------------------------------------------------------------------- scoring

def _occluded(mv: Multiview) -> np.ndarray | None:
    if not mv.occlusion:
        return None
    return np.logical_or.reduce([np.asarray(m, bool) for m in mv.occlusion.values()])


def _view_tensors(mv: Multiview, views) -> dict[str, torch.Tensor]:
    """The views' (1, 3, H, W) float images in [0, 1]."""
    return {v: torch.from_numpy(mv.images[v]).permute(2, 0, 1).float().div(255)[None]
            for v in views}


def _guides(mv: Multiview, ps: ProxiedScene | None, views) -> dict[str, torch.Tensor] | None:
    """The scene's proxy as each pair's hint (online/guide.py), or None (unguided)."""
    if ps is None:
        return None
    return map_guides(ps.proxy, ps.keep, {v: float(mv.scale(v)) for v in views}, views)


def net_predict(trainer: Trainer, mv: Multiview, ps: ProxiedScene | None = None,
                auto_scale: bool = False) -> np.ndarray:
    """Center–right disparity in reference px (bf16 autocast on CPU, as the daemon); with the
    scene's proxy ``ps`` as the hint of a guided net; ``auto_scale``: at the scale the scene's
    disparities suit the net (online/network.py ``match_auto``)."""
    d = trainer.predict(_view_tensors(mv, ("center", "right")), _guides(mv, ps, ["right"]),
                        auto_scale=auto_scale)["right"][0][0, 0].numpy()
    return d / float(mv.scale("right"))


def net_predict_checked(trainer: Trainer, mv: Multiview, auto_scale: bool = False,
                        tau: float = DEFAULT_TAU) -> tuple[np.ndarray, np.ndarray]:
    """(center–right disparity in reference px as :func:`net_predict` gives it unguided, the
    same with the net's own left–right check: the pair matched both ways, pixels that disagree
    by more than ``tau`` px background-filled, online/consistency.py — what ``rigd infer
    --no-guide`` writes for a pair), from one match of the pair and one of its reverse."""
    t = _view_tensors(mv, ("center", "right"))
    match = MemoMatcher(trainer_matcher(trainer, auto_scale=auto_scale))
    s = float(mv.scale("right"))
    plain = match(t["center"], {"right": t["right"]})["right"][0]
    d, _, _ = checked_match(match, t["center"], {"right": t["right"]}, tau)
    return plain[0, 0].numpy() / s, d[0, 0].numpy() / s


def net_predict_sides(trainer: Trainer, mv: Multiview, ps: ProxiedScene | None = None) -> np.ndarray:
    """Both side pairs matched, each pixel from the pair with the smaller σ (what ``rigd
    infer`` writes with a left image), in reference px; ``ps`` as in :func:`net_predict`."""
    return net_predict_views(trainer, mv, ps)[1]


def net_predict_views(trainer: Trainer, mv: Multiview, ps: ProxiedScene | None = None,
                      auto_scale: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(center–right alone as :func:`net_predict`, the side pairs fused as
    :func:`net_predict_sides`), both from one match of every side view, reference px."""
    views = [v for v in ("left", "center", "right") if v in mv.images]
    out = trainer.predict(_view_tensors(mv, views),
                          _guides(mv, ps, [v for v in views if v != "center"]),
                          auto_scale=auto_scale)
    d, _ = fuse_sides(out, {v: float(mv.scale(v)) for v in out})
    right = out["right"][0][0, 0].numpy() / float(mv.scale("right"))
    return right, d[0, 0].numpy()


def proxy_fused_predict(trainer: Trainer, mv: Multiview, ps: ProxiedScene) -> np.ndarray:
    """No learning in the fusion: the hint where it is kept, the unguided net elsewhere (the
    baseline the guided stage must beat)."""
    return np.where(ps.keep, ps.proxy, net_predict(trainer, mv))


def sgbm_predict(mv: Multiview) -> np.ndarray:
    return sgbm_disparity(mv.images["center"], mv.images["right"], MAX_DISP) / float(mv.scale("right"))


def score_set(predict, scenes: list[Multiview]) -> dict:
    """Per scene and mean: EPE and Bad-2 over all GT pixels and per region."""
    rows = []
    for mv in scenes:
        gt = np.nan_to_num(mv.gt_disparity.astype(np.float32), nan=0.0)
        masks = region_masks(mv.images["center"], gt, _occluded(mv))
        by = metrics_by_region(predict(mv), gt, masks)
        rows.append({"scene": mv.extra.get("scene", "?"),
                     **{f"{r}_{k}": by[r][k] for r in ("all", *REGIONS) for k in ("epe", "bad2")},
                     **{f"{r}_n": by[r]["n"] for r in ("all", *REGIONS)}})
    keys = [k for k in rows[0] if k != "scene"]
    mean = {}
    for k in keys:
        vals = [r[k] for r in rows if np.isfinite(r[k])]
        mean[k] = float(np.mean(vals)) if vals else float("nan")
    return {"mean": mean, "scenes": rows}


def trainer_from(weights: Path, w_proxy: float, lr: float) -> Trainer:
    """A fine-tuning trainer (BN frozen, full-resolution loss) from ``weights``."""
    loss = LossConfig(w_proxy=w_proxy, full_res_from_step=0)
    t = Trainer(TrainConfig(preset="small", lr=lr, batch=2, freeze_bn=True, loss=loss), device="cpu")
    load_checkpoint(weights, t)
    for g in t.optimizer.param_groups:
        g["lr"] = lr
    return t


def proxied(scenes: list[Multiview], cfg: ProxyConfig | None = None) -> list[ProxiedScene]:
    """The scenes with their proxy (the label configuration unless ``cfg``), ground truth
    removed (adaptation never sees it)."""
    cfg = replace(cfg or ProxyConfig(), max_disp=MAX_DISP)
    return [ProxiedScene.from_multiview(replace(mv, gt_disparity=None, occlusion={}),
                                        str(mv.extra.get("scene")), cfg)
            for mv in scenes]


def proxy_quality(scenes: list[Multiview], ps: list[ProxiedScene]) -> dict:
    rows = [proxy_stats(p.proxy, p.keep, np.nan_to_num(mv.gt_disparity, nan=0.0))
            for mv, p in zip(scenes, ps, strict=True)]
    return {k: float(np.mean([r[k] for r in rows if k in r])) for k in rows[0]}


def evaluate(name: str, scenes: list[Multiview], weights: Path, adapt_cfg: AdaptConfig | None,
             lr: float, w_proxy: float, ablate: bool = False) -> dict:
    t0 = time.monotonic()
    res: dict = {"set": name, "n_scenes": len(scenes)}
    res["sgbm"] = score_set(sgbm_predict, scenes)
    base = trainer_from(weights, w_proxy, lr)
    res["default"] = score_set(lambda mv: net_predict(base, mv), scenes)
    res["default_sides"] = score_set(lambda mv: net_predict_sides(base, mv), scenes)
    ps = proxied(scenes)
    res["proxy"] = proxy_quality(scenes, ps)
    # the hints: the proxy in its denser guide configuration (online/guide.py GUIDE_PROXY)
    hints = proxied(scenes, GUIDE_PROXY)
    res["hint"] = proxy_quality(scenes, hints)
    by = {id(mv): p for mv, p in zip(scenes, hints, strict=True)}
    res["proxy_fused"] = score_set(lambda mv: proxy_fused_predict(base, mv, by[id(mv)]), scenes)
    if base.guided:
        res["guided"] = score_set(lambda mv: net_predict(base, mv, by[id(mv)]), scenes)
        res["guided_sides"] = score_set(lambda mv: net_predict_sides(base, mv, by[id(mv)]),
                                        scenes)
    if adapt_cfg is not None:
        variants = [("adapted", w_proxy)] + ([("adapted_paper_loss", 0.0)] if ablate else [])
        for label, wp in variants:
            tr = trainer_from(weights, wp, lr)
            rep = adapt(tr, ps, adapt_cfg)
            res[label] = score_set(lambda mv, tr=tr: net_predict(tr, mv), scenes)
            if label == "adapted":
                res["adapted_sides"] = score_set(lambda mv, tr=tr: net_predict_sides(tr, mv),
                                                 scenes)
                if tr.guided:
                    res["adapted_guided"] = score_set(
                        lambda mv, tr=tr: net_predict(tr, mv, by[id(mv)]), scenes)
            res[label]["adaptation"] = {"steps": rep.steps, "heldback_before": rep.heldback_before,
                                        "heldback_after": rep.heldback_after,
                                        "rolled_back": rep.rolled_back, "w_proxy": wp}
            print(f"[depth] {name} {label}: {rep.line()}", flush=True)
    res["time_s"] = time.monotonic() - t0
    m = {k: res[k]["mean"] for k in ("sgbm", "default", "guided", "adapted", "adapted_guided")
         if k in res}
    print(f"[depth] {name}: " + " | ".join(
        f"{k} EPE {v['all_epe']:.3f} Bad-2 {v['all_bad2']:.2f}" for k, v in m.items()), flush=True)
    return res


# ------------------------------------------------------------------------------- tables

def _f(x: float, pct: bool = False) -> str:
    return "–" if not np.isfinite(x) else (f"{x:.1f} %" if pct else f"{x:.2f}")


def table_summary(results: list[dict]) -> str:
    """Set × method: EPE px and Bad-2 % over all pixels with ground truth."""
    lines = ["| set | scenes | method | EPE px | Bad-2 | textured EPE | low-texture EPE | "
             "near edges EPE | occluded EPE |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    labels = {"sgbm": "StereoSGBM", "default": "rigd default weights",
              "default_sides": "rigd default weights, both pairs by σ",
              "adapted": "rigd after adaptation (+ proxy)",
              "adapted_sides": "rigd after adaptation, both pairs by σ",
              "adapted_paper_loss": "rigd after adaptation (paper loss only)",
              "proxy_fused": "proxy where kept, else default weights (no learning)",
              "guided": "rigd default weights, guided by the proxy",
              "guided_sides": "rigd default weights, guided, both pairs by σ",
              "adapted_guided": "rigd after adaptation, guided by the proxy"}
    for r in results:
        for k, label in labels.items():
            if k not in r:
                continue
            m = r[k]["mean"]
            lines.append(f"| {r['set']} | {r['n_scenes']} | {label} | {_f(m['all_epe'])} | "
                         f"{_f(m['all_bad2'], True)} | {_f(m['textured_epe'])} | "
                         f"{_f(m['low_texture_epe'])} | {_f(m['edge_epe'])} | "
                         f"{_f(m['occluded_epe'])} |")
    return "\n".join(lines)


def table_scenes(r: dict) -> str:
    """Per scene of one set: EPE / Bad-2 of each method."""
    methods = [k for k in ("sgbm", "default", "guided", "adapted", "adapted_guided") if k in r]
    head = " | ".join(f"{k} EPE | {k} Bad-2" for k in methods)
    lines = [f"| scene | {head} |", "| --- |" + " --- |" * (2 * len(methods))]
    for i, row in enumerate(r["sgbm"]["scenes"]):
        cells = " | ".join(f"{_f(r[k]['scenes'][i]['all_epe'])} | "
                           f"{_f(r[k]['scenes'][i]['all_bad2'], True)}" for k in methods)
        lines.append(f"| {row['scene']} | {cells} |")
    return "\n".join(lines)


def table_proxy(results: list[dict]) -> str:
    """The proxy as training labels and as the guided stage's hint: density and accuracy."""
    lines = ["| set | use | density | EPE px | Bad-1 |", "| --- | --- | --- | --- | --- |"]
    for r in results:
        for key, use in (("proxy", "labels"), ("hint", "hint (guide)")):
            if key in r:
                p = r[key]
                lines.append(f"| {r['set']} | {use} | {p['density'] * 100:.1f} % | "
                             f"{_f(p.get('epe', np.nan))} | {_f(p.get('bad1', np.nan), True)} |")
    return "\n".join(lines)


def run(quick: bool = False, weights: Path = DEFAULT_WEIGHTS, lr: float = 1e-4,
        w_proxy: float = LossConfig.w_proxy, threads: int = 1) -> dict:
    torch.set_num_threads(threads)
    n_sim = 2 if quick else 8
    size = (320, 240) if quick else (640, 480)
    # the budget (≤ 200 steps on the nine Middlebury scenes together) with the paper-loss
    # ablation there; half of it on the other sets (CPU time)
    acfg = AdaptConfig(steps=2 if quick else 200, batch=2, crop=(128, 256))
    short = replace(acfg, steps=2 if quick else 100)
    results = []
    sets = [("sim (seed 4242)", lambda: sim_set(SIM_SEED, n_sim, False, size), None, False),
            ("hard sim (seed 4243)", lambda: sim_set(HARD_SEED, n_sim, True, size), short, False)]
    data = shared_data_dir()
    if data is not None:
        sets.append(("Middlebury triplets", lambda: middlebury_set(data, 2 if quick else 0),
                     acfg, True))
        sets.append(("KITTI 2015 (half size)", lambda: kitti_set(data, 1 if quick else 0),
                     short, False))
    for name, make, ac, ablate in sets:
        results.append(evaluate(name, make(), Path(weights), ac, lr, w_proxy, ablate))
    return {"results": results, "weights": str(weights), "lr": lr, "w_proxy": w_proxy,
            "adapt": {"steps": acfg.steps, "steps_other_sets": short.steps, "batch": acfg.batch,
                      "crop": list(acfg.crop)},
            "date": time.strftime("%Y-%m-%d %H:%M")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--weights", default=str(DEFAULT_WEIGHTS))
    ap.add_argument("--out", default=str(ROOT / "docs" / "results" / "depth.json"))
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    keep_freed_memory()  # the steps' freed memory stays for the next (rig/malloc.py)
    res = run(args.quick, Path(args.weights), threads=args.threads)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=1, default=float))
    print(table_summary(res["results"]))
    print(table_proxy(res["results"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

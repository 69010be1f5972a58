"""The guided stage alone, supervised on the sim's exact ground truth (issue 22, item 5: "the
guided stage learns, or goes").

The rest of the net stays as shipped, bit for bit (``TrainConfig.trainable: "guide"``); each
step passes the scene's hint exactly as inference does — the multiscopic proxy of the whole
rendered scene in its guide configuration (``online.guide.GUIDE_PROXY``), whose natural holes
are where the proxy fails (occlusions, low texture, SGBM's blank border), plus the training
dropout of ``online.guide.drop_guide`` — and the loss is benchmarks/pretrain.py's: the
supervised term (online/supervised.py) plus the self-supervised terms at a small weight
(``--w-self``). A share ``--p-pair`` of the scenes gets the hint of the center→right pair alone
(SGBM's left–right check, no cross-check): what a two-camera set such as KITTI gives.

``--hole-fill`` (the default) turns on ``GuideStage.hole_fill``: the holes start from the row
fill of the hint, so the stage learns a residual on top of the no-network baseline, and an
untrained stage is that baseline. ``--no-hole-fill`` trains the stage as built (holes from the
net's re-anchored, capped map).

Scenes: benchmarks/pretrain.py's rotating pool of photo-textured things renders (worker
processes), up to ``--max-width``. Validation every ``--eval-every`` steps on held-out things
scenes (pretrain.validation_sets: seeds no training scene uses), each with its three-view and
its pair hint: EPE / Bad-2 in the hint's holes of the guided output against the row fill, and
over the whole image. OUT/best.pt is the step with the lowest validation hole Bad-2 (sim only:
the real held-out sets are for the verdict, benchmarks/heldout_eval.py, never for selection).

    nohup nice -n 10 python -m benchmarks.pretrain_guide --out /root/rigd_guide \\
        --photos /root/rigd_data/photos --threads 1 > /root/rigd_guide/run.log 2>&1 &
    python -m benchmarks.pretrain_guide --out /root/rigd_guide --resume ...   # after a stop
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from benchmarks.pretrain import (
    ScenePool,
    lr_at,
    sample_gt_batch,
    stop_on_signals,
    validation_sets,
)
from benchmarks.pretrain_scenes import RenderedScene
from online.checkpoint import DEFAULT_WEIGHTS, load_checkpoint, save_checkpoint
from online.guide import GUIDE_PROXY, map_guides
from online.metrics import disparity_metrics
from online.multiscopic import LossConfig
from online.proxy import multiscopic_proxy
from online.refine import row_fill
from online.trainer import TrainConfig, Trainer
from rig.malloc import keep_freed_memory

HINT_CFG = replace(GUIDE_PROXY, max_disp=64)  # as benchmarks/heldout_eval.py's hints


def scene_hint(scene: RenderedScene, pair: bool) -> tuple[np.ndarray, np.ndarray]:
    """(proxy (H, W) float32 px, keep (H, W) bool): the guide-configuration proxy of the whole
    scene, of the center→right pair alone when ``pair``."""
    views = ("center", "right") if pair else ("left", "center", "right")
    images = {v: scene.images[v] for v in views if v in scene.images}
    return multiscopic_proxy(images, {v: 1.0 for v in images}, HINT_CFG)


def is_pair(name: str, p_pair: float) -> bool:
    """Whether a scene gets the pair hint: a fixed draw per scene name (stable on resume)."""
    h = int(hashlib.sha1(name.encode()).hexdigest()[:8], 16) / 0xFFFFFFFF
    return h < p_pair


class HintCache:
    """scene → {"hint", "hint_keep"} of :func:`scene_hint`, computed once per scene."""

    def __init__(self, p_pair: float):
        self.p_pair = p_pair
        self._maps: dict[str, dict[str, np.ndarray]] = {}
        self.compute_s = 0.0

    def __call__(self, scene: RenderedScene) -> dict[str, np.ndarray]:
        if scene.name not in self._maps:
            t = time.monotonic()
            proxy, keep = scene_hint(scene, is_pair(scene.name, self.p_pair))
            self._maps[scene.name] = {"hint": proxy.astype(np.float32), "hint_keep": keep}
            self.compute_s += time.monotonic() - t
        return self._maps[scene.name]

    def prune(self, scenes) -> None:
        live = {s.name for s in scenes}
        self._maps = {k: v for k, v in self._maps.items() if k in live}


def _hole_scores(pred: np.ndarray, fill: np.ndarray, gt: np.ndarray,
                 keep: np.ndarray) -> dict[str, float]:
    known = gt > 0
    holes = known & ~keep
    out = {}
    for name, d in (("guided", pred), ("fill", fill)):
        for part, m in (("holes", holes), ("all", known)):
            met = disparity_metrics(d, gt, valid=m)
            out[f"{name}_{part}_epe"], out[f"{name}_{part}_bad2"] = met["epe"], met["bad2"]
    return out


def guide_validation(sets: dict[str, list[RenderedScene]]) -> list[dict]:
    """Each validation scene with its three-view and its pair hint (computed once)."""
    items = []
    for key, scenes in sets.items():
        for s in scenes:
            for pair in (False, True):
                proxy, keep = scene_hint(s, pair)
                fill = row_fill(torch.from_numpy(proxy)[None, None],
                                torch.from_numpy(keep)[None, None])[0, 0].numpy()
                items.append({"set": f"{key}_{'pair' if pair else 'three'}", "scene": s,
                              "proxy": proxy, "keep": keep, "fill": fill})
    return items


def validate_guided(trainer: Trainer, items: list[dict]) -> dict[str, dict]:
    """Per validation set (and "mean"): the guided output against the row fill, in the hint's
    holes and over the whole image (center→right, per-scene means)."""
    rows: dict[str, list[dict]] = {}
    for it in items:
        s = it["scene"]
        imgs = {v: torch.from_numpy(s.images[v]).permute(2, 0, 1).float().div(255)[None]
                for v in ("center", "right")}
        g = map_guides(it["proxy"], it["keep"], {"right": 1.0}, ["right"])
        d = trainer.predict(imgs, g)["right"][0][0, 0].numpy()
        rows.setdefault(it["set"], []).append(_hole_scores(d, it["fill"], s.gt, it["keep"]))
    out = {k: {m: float(np.nanmean([r[m] for r in v])) for m in v[0]} for k, v in rows.items()}
    out["mean"] = {m: float(np.nanmean([v[m] for v in out.values()]))
                   for m in next(iter(out.values()))}
    return out


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="run folder (outside the repository)")
    ap.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    ap.add_argument("--init", default=str(DEFAULT_WEIGHTS),
                    help="the frozen net and the stage's start (default: the shipped weights)")
    ap.add_argument("--photos", default=os.environ.get("RIGD_PHOTOS"))
    ap.add_argument("--hole-fill", action=argparse.BooleanOptionalAction, default=True,
                    help="holes start from the row fill of the hint (GuideStage.hole_fill)")
    ap.add_argument("--p-pair", type=float, default=0.5,
                    help="share of scenes whose hint is the center→right pair alone")
    ap.add_argument("--w-self", type=float, default=0.1,
                    help="scale of the self-supervised terms (λ1..λ4)")
    ap.add_argument("--w-sup-nll", type=float, default=0.1)
    ap.add_argument("--steps", type=int, default=3000, help="steps of this run (schedule)")
    ap.add_argument("--hours", type=float, default=None, help="stop after this wall time")
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--lr-min", type=float, default=3e-5)
    ap.add_argument("--warmup", type=int, default=50)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--crop", type=int, nargs=2, default=(160, 320), metavar=("H", "W"))
    ap.add_argument("--drop-block", type=float, default=0.2,
                    help="guide_drop_block: share of hint tiles dropped in training")
    ap.add_argument("--drop-all", type=float, default=0.0, help="guide_drop_all")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--workers", type=int, default=1, help="render processes (0 = inline)")
    ap.add_argument("--pool", type=int, default=60)
    ap.add_argument("--min-pool", type=int, default=12)
    ap.add_argument("--render-every", type=int, default=4)
    ap.add_argument("--max-width", type=int, default=640)
    ap.add_argument("--p-things", type=float, default=1.0)
    ap.add_argument("--val-things", type=int, default=3)
    ap.add_argument("--eval-every", type=int, default=100)
    ap.add_argument("--checkpoint-every", type=int, default=25)
    ap.add_argument("--seed", type=int, default=1)
    return ap


def make_trainer(args) -> Trainer:
    base = LossConfig()
    loss = LossConfig(w_proxy=0.0, full_res_from_step=0, w_supervised=1.0,
                      w_sup_nll=args.w_sup_nll, w_photo=base.w_photo * args.w_self,
                      w_unc=base.w_unc * args.w_self, w_mutual=base.w_mutual * args.w_self,
                      w_smooth=base.w_smooth * args.w_self)
    cfg = TrainConfig(preset="small", lr=args.lr, batch=args.batch, crop=tuple(args.crop),
                      loss=loss, trainable="guide", guide_train=True,
                      guide_drop_all=args.drop_all, guide_drop_block=args.drop_block)
    return Trainer(cfg, device="cpu")


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    keep_freed_memory()
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    trainer = make_trainer(args)
    extra = {"args": {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(args).items()}}
    best = float("inf")
    if args.resume and (out / "last.pt").exists():
        payload = load_checkpoint(out / "last.pt", trainer)
        extra["start"] = int(payload.get("extra", {}).get("start", 0))
        best = float(payload.get("extra", {}).get("best", best))
    else:
        load_checkpoint(Path(args.init), trainer)
        trainer.net.guide_stage.hole_fill = args.hole_fill
        extra["start"] = trainer.step_count
    start = extra["start"]
    print(f"step {trainer.step_count} (run from {start}), hole_fill "
          f"{trainer.net.guide_stage.hole_fill}, photos {args.photos}", flush=True)
    t0 = time.monotonic()
    val = guide_validation(validation_sets(args.photos, args.val_things, 0))
    hints = HintCache(args.p_pair)
    pool = ScenePool(args.pool, args.workers, args.photos, args.seed, trainer.step_count,
                     args.p_things, args.max_width, 0.0)
    with contextlib.ExitStack() as stack:
        stack.callback(pool.close)
        stop = stack.enter_context(stop_on_signals())
        log = stack.enter_context((out / "log.jsonl").open("a"))
        if trainer.step_count == start:  # the start's validation: the row fill's own row
            v = validate_guided(trainer, val)
            log.write(json.dumps({"step": trainer.step_count, "val": v}) + "\n")
            print(f"step {trainer.step_count}: val {json.dumps(v['mean'])}", flush=True)
        while len(pool.scenes) < args.min_pool:
            pool.refill(wait=True)
        print(f"validation + {len(pool.scenes)} scenes in {time.monotonic() - t0:.0f} s",
              flush=True)
        rng = np.random.default_rng(np.random.SeedSequence([args.seed, 7, trainer.step_count]))
        t_start = time.monotonic()
        while trainer.step_count < start + args.steps and not stop.is_set():
            if args.hours and time.monotonic() - t_start > args.hours * 3600:
                break
            taken = pool.refill(submit=trainer.step_count % args.render_every == 0)
            if taken:
                hints.prune(pool.scenes)
            lr = lr_at(trainer.step_count - start, args.steps, args.lr, args.lr_min, args.warmup)
            for g in trainer.optimizer.param_groups:
                g["lr"] = lr
            th = hints.compute_s
            batch = sample_gt_batch(list(pool.scenes), args.batch, tuple(args.crop), rng,
                                    maps=hints)
            t = time.monotonic()
            terms = trainer.step(batch)
            rec = {"step": trainer.step_count, "lr": lr, "dt": time.monotonic() - t,
                   "hint_s": hints.compute_s - th, "renders": taken,
                   "hole_share": float(1.0 - batch["hint_keep"].float().mean()), **terms}
            if trainer.step_count % args.eval_every == 0:
                rec["val"] = v = validate_guided(trainer, val)
                print(f"step {trainer.step_count}: val {json.dumps(v['mean'])} "
                      f"sup {terms['sup']:.3f} dt {rec['dt']:.2f}", flush=True)
                if v["mean"]["guided_holes_bad2"] < best:
                    best = v["mean"]["guided_holes_bad2"]
                    extra["best"] = best
                    save_checkpoint(out / "best.pt", trainer, extra | {"best_step":
                                                                       trainer.step_count})
            log.write(json.dumps(rec) + "\n")
            log.flush()
            if trainer.step_count % args.checkpoint_every == 0:
                save_checkpoint(out / "last.pt", trainer, extra)
    save_checkpoint(out / "last.pt", trainer, extra)
    print(f"saved {out / 'last.pt'} at step {trainer.step_count}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

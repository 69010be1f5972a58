"""Train the shipped default weights (online/weights/small.pt): a resumable curriculum on the
built-in sim plus self-supervised steps on real triplets (their ground truth never used).

Every stage draws random crops (identical across views) from scenes held in memory, each with
its multiscopic SGBM proxy computed once (online/proxy.py). Training uses only the
self-supervised loss + proxy term; ground truth is read only to print a validation EPE every
``--eval-every`` steps (on sim scenes of a seed never used for training, and on the real
triplets), which is logged, never used to choose a checkpoint.

    python -m benchmarks.train_default --out /tmp/rigd_default --hours 2
    python -m benchmarks.train_default --out /tmp/rigd_default --resume   # after a stop

``--scene-cache DIR`` keeps the rendered sim scenes on disk (benchmarks/scene_cache.py; ~4 GB
for the 600 stage-2 scenes): a restart reads them in ~20 s instead of rendering for 8–9 min
on a 2-core CPU, and a code change that would alter them misses the cache.

Stages (``--stages``, step boundaries): sim 320×240 + real triplets at step 1, then sim
640×480 (+ the hard sim when available) + real triplets at steps 1 and 2. Log: OUT/log.jsonl,
checkpoints OUT/last.pt (every ``--checkpoint-every`` steps, atomic) and OUT/step_N.pt.
"""

from __future__ import annotations

import argparse
import inspect
import json
import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from benchmarks.common import evaluation_thumbnails, is_evaluation_image, shared_data_dir
from benchmarks.scene_cache import cached_scenes, source_digest
from online.adapt import ProxiedScene, sample_batch
from online.checkpoint import load_checkpoint, read_checkpoint, save_checkpoint
from online.ema import WeightEma
from online.guide import GUIDE_PROXY, map_guides
from online.metrics import disparity_metrics
from online.multiscopic import LossConfig
from online.proxy import ProxyConfig, proxy_stats
from online.trainer import TrainConfig, Trainer
from rig.errors import DataError
from rig.malloc import keep_freed_memory


def scene_from_multiview(mv, name: str, max_disp: int = 64) -> ProxiedScene:
    """The scene with its proxy; GT (validation prints only) and the proxy's accuracy in
    ``extra``."""
    s = ProxiedScene.from_multiview(mv, name, ProxyConfig(max_disp=max_disp),
                                    replace(GUIDE_PROXY, max_disp=max_disp))
    gt = mv.gt_disparity.astype(np.float32) if mv.gt_disparity is not None else None
    s.extra = {"gt": gt, "stats": proxy_stats(s.proxy, s.keep, gt)}
    return s


#: the wide-range sim of ``--sim-wide``: a longer baseline and a nearer background, so that
#: disparities span 10–62 px at 640 px wide (the default sim's stop at ~36 px, and a net
#: trained on it alone never outputs more than ~32: Middlebury 2014 and KITTI's near road
#: came out 10–30 px short)
WIDE_SIM = {"baseline_m": 0.06, "max_depth_m": 3.0}


def sim_scenes(n: int, width: int, height: int, focal: float, seed: int,
               hard: bool, cache: Path | None = None, **sim_kw) -> list[ProxiedScene]:
    """``n`` scenes of the sim (``hard``: its realism knob at 1), each with its proxy; read
    from the disk cache ``cache`` (benchmarks/scene_cache.py) when they are there."""
    params = dict(n=n, width=width, height=height, focal=focal, seed=seed, hard=hard, **sim_kw)
    if cache is None:  # no cache: no need to read and hash the renderer's sources
        return _render_sim(**params)
    digest = source_digest(extra=inspect.getsource(scene_from_multiview)
                           + inspect.getsource(_render_sim))
    return cached_scenes(cache, params, lambda: _render_sim(**params), digest)


def _render_sim(n: int, width: int, height: int, focal: float, seed: int,
                hard: bool, **sim_kw) -> list[ProxiedScene]:
    from capture.sim import SimConfig, SimRig

    kw = dict(width=width, height=height, focal_px=focal, seed=seed, relayout_every=1, **sim_kw)
    if hard:
        try:
            cfg = SimConfig(**kw, realism=1.0)
        except TypeError:  # the hard sim is not there yet
            return []
    else:
        cfg = SimConfig(**kw)
    rig = SimRig(cfg)
    out = []
    for i in range(n):
        mv = rig.capture()
        out.append(scene_from_multiview(mv, f"sim{width}-{seed}-{i}"))
    return out


def real_triplets(step: int, read_eval_data: bool = False) -> list[ProxiedScene]:
    """The shared Middlebury triplets (views ``step`` apart); GT kept for validation only.

    Every scene under the shared data is evaluation-only (docs/RESULTS.md §0): without
    ``read_eval_data`` (``--read-eval-data``, which contaminates every held-out figure on
    them) this reads nothing and returns []."""
    from capture.datasets import load_middlebury, middlebury_scenes

    if not read_eval_data:
        return []
    root = shared_data_dir()
    if root is None:
        return []
    out = []
    for d in middlebury_scenes(root):
        try:
            mv = load_middlebury(d, step=step)
        except Exception:  # noqa: BLE001 — a scene without views that far apart
            continue
        out.append(scene_from_multiview(mv, f"mb-{d.name}-s{step}"))
    return out


def real_pairs(dirs: list[str], widths: list[int], crop: tuple[int, int],
               mirror: bool = False) -> list[ProxiedScene]:
    """Unlabelled rectified pairs (``<dir>/**/left.*`` + ``right.*``, capture.datasets.load_pair;
    a folder with ``center.*`` too is a collinear three-view set) at each of ``widths`` px wide
    (a scale augmentation: the same scene at several sizes), each with its proxy (SGBM's
    left–right check on a pair, the three-view cross-check on a set). Sets smaller than
    ``crop`` at a width are left out there. ``mirror``: each two-view pair also mirrored
    (capture.datasets.mirrored_pair, name ``…-m``, its own proxy): the right view as a
    reference too. A three-view set is mirrored per batch already (online.adapt.sample_batch)."""
    from capture.datasets import load_pair, mirrored_pair, pair_at_width, pair_folders

    thumbs = evaluation_thumbnails()
    out = []
    for root in dirs:
        for folder in pair_folders(root):
            full = load_pair(folder)  # read once: the check and every width use it
            if any(is_evaluation_image(full.images[v], thumbs) for v in full.images):
                # a copy of a held-out image (another repository's sample of the same frame)
                print(f"left out {folder}: an evaluation image", flush=True)
                continue
            for w in widths:
                mv = pair_at_width(full, w)
                h = mv.images["center"].shape[0]
                if h < crop[0] or w < crop[1]:
                    continue
                name = f"pair-{folder.parent.name}-{folder.name}-w{w}"
                out.append(scene_from_multiview(mv, name))
                if mirror and "left" not in mv.images:
                    out.append(scene_from_multiview(mirrored_pair(mv), f"{name}-m"))
    return out


def split_by_views(scenes: list[ProxiedScene]) -> tuple[list[ProxiedScene], list[ProxiedScene]]:
    """(two-view pairs, three-view sets) of ``scenes``: a batch holds one set of views, so the
    two are drawn apart."""
    three = [s for s in scenes if "left" in s.images]
    return [s for s in scenes if "left" not in s.images], three


def validate(trainer: Trainer, scenes: list[ProxiedScene]) -> dict[str, float]:
    """Mean EPE / Bad-2 of the center–right prediction over ``scenes`` (GT > 0 pixels); for a
    guided net also with the scene's proxy as the hint (``g_epe``, ``g_bad2``)."""
    rows: dict[str, list[float]] = {}
    for s in scenes:
        t = {v: torch.from_numpy(s.images[v]).permute(2, 0, 1).float().div(255)[None]
             for v in ("center", "right")}
        runs = {"": None}
        if trainer.guided:
            hint, keep = (s.hint, s.hint_keep) if s.hint is not None else (s.proxy, s.keep)
            runs["g_"] = map_guides(hint, keep, s.scales, ["right"])
        for tag, guides in runs.items():
            d = trainer.predict(t, guides)["right"][0][0, 0].cpu().numpy() / s.scales["right"]
            m = disparity_metrics(d, s.extra["gt"])
            rows.setdefault(tag + "epe", []).append(m["epe"])
            rows.setdefault(tag + "bad2", []).append(m["bad2"])
    return {k: float(np.mean(v)) for k, v in rows.items()}


def lr_at(step: int, total: int, lr: float, lr_min: float, warmup: int = 200) -> float:
    """Linear warm-up, then cosine decay to ``lr_min`` at ``total``."""
    if step < warmup:
        return lr * (step + 1) / warmup
    t = min(1.0, (step - warmup) / max(1, total - warmup))
    return lr_min + 0.5 * (lr - lr_min) * (1.0 + math.cos(math.pi * t))


def start_ema(trainer: Trainer, out: Path, decay: float, resume: bool) -> WeightEma | None:
    """The run's weight EMA (online/ema.py), or None at ``decay`` 0. A resumed run continues
    the EMA saved in ``out/ema_last.pt``; otherwise it starts at the current weights (the
    ``--init`` weights of a leg)."""
    if decay <= 0.0:
        return None
    ema = WeightEma(trainer.net, decay)
    saved = out / "ema_last.pt"
    if resume and saved.exists():
        payload = read_checkpoint(saved)
        if int(payload["trainer"].get("step", -1)) != trainer.step_count:
            raise DataError(f"{saved}: EMA at step {payload['trainer'].get('step')} but "
                            f"last.pt at {trainer.step_count}: move ema_last.pt aside to restart the "
                            "EMA at last.pt's weights, then resume")
        ema.load_shadow(payload["trainer"]["model"], payload["extra"].get("ema_updates", 0))
        print(f"EMA resumed from {saved} ({ema.updates} updates)", flush=True)
    return ema


def save_run(out: Path, trainer: Trainer, ema: WeightEma | None, name: str = "last.pt") -> None:
    """Write ``out/name`` (the trainer, with Adam) and, with an EMA, ``out/ema_name`` (the
    averaged weights, no optimizer), the EMA first: a run killed between the two resumes with
    last.pt one checkpoint behind the EMA, which ``start_ema`` refuses by name rather than
    silently averaging from the wrong step."""
    if ema is not None:
        save_checkpoint(out / f"ema_{name}", trainer, model=ema.shadow,
                        extra={"ema_decay": ema.decay, "ema_updates": ema.updates})
    save_checkpoint(out / name, trainer)


def parser() -> argparse.ArgumentParser:
    """The command line (benchmarks/train_default_gpu.sh passes its flags here too)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="run folder (outside the repository)")
    ap.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    ap.add_argument("--init", default=None, help="start from these weights (no optimizer state)")
    ap.add_argument("--steps", type=int, default=12000)
    ap.add_argument("--hours", type=float, default=None, help="stop after this wall time")
    ap.add_argument("--stage2-at", type=int, default=3000, help="first step of the 640×480 stage")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--crop", type=int, nargs=2, default=[160, 320], metavar=("H", "W"),
                    help="stage-2 crop, px (real sets smaller than it are left out): a larger "
                         "crop trains the net on more context per step, at its cost")
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--lr-min", type=float, default=5e-5)
    ap.add_argument("--w-proxy", type=float, default=LossConfig.w_proxy)
    ap.add_argument("--w-proxy-fill", type=float, default=LossConfig.w_proxy_fill,
                    help="weight of the proxy's background fill in its holes (0 = off)")
    ap.add_argument("--w-smooth", type=float, default=LossConfig.w_smooth,
                    help="λ4, the edge-aware smoothness weight (the paper's 0.03)")
    ap.add_argument("--full-res-from", type=int, default=1500)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cpu-bf16", default="auto", choices=("auto", "true", "false"),
                    help="CPU precision (train.cpu_bf16). auto: the numerics guard's choice, which "
                         "times bf16 against float32 once per machine, so under another load the "
                         "same command can train in the other precision (leg 16's regeneration "
                         "on a loaded CPU did: online/weights/README.md); pin it to repeat a run")
    ap.add_argument("--device", default="cpu",
                    help="torch device of the trainer: cpu, cuda (mixed precision, "
                         "TrainConfig.amp) or cuda:N")
    ap.add_argument("--checkpoint-every", type=int, default=100)
    ap.add_argument("--eval-every", type=int, default=250)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ema-decay", type=float, default=0.0,
                    help="also keep an EMA of the weights (e.g. 0.998; 0 = off), saved as "
                         "OUT/ema_last.pt and OUT/ema_step_N.pt beside the raw checkpoints")
    ap.add_argument("--real-fraction", type=float, default=0.0,
                    help="share of stage-2 batches drawn from the real triplets alone (their "
                         "ground truth unused); 0 = sampled with the sim scenes by count")
    ap.add_argument("--train-only", choices=("all", "refine", "guide"), default="all",
                    help="TrainConfig.trainable: refine = the refinement and guided stages "
                         "alone; guide = the guided stage alone (the unguided net unchanged)")
    ap.add_argument("--real-from", type=int, default=0, help="first step of --real-fraction")
    ap.add_argument("--read-eval-data", action="store_true",
                    help="CONTAMINATES THE EVALUATION: also train (self-supervised) and validate "
                         "on the shared Middlebury triplets, which are evaluation-only "
                         "(docs/RESULTS.md §0); the held-out figures on them then mean nothing. "
                         "Off: no real triplets, --real-fraction has no effect")
    ap.add_argument("--sim-wide", type=int, default=0,
                    help="stage-2 scenes of the wide-range sim (WIDE_SIM: disparities to ~62 px)")
    ap.add_argument("--real-dir", action="append", default=[],
                    help="folder of unlabelled rectified pairs (<pair>/left.png + right.png, any "
                         "depth below; with center.png: a collinear three-view set; "
                         "repeatable), self-supervised with their proxy; drawn "
                         "alone in --real-fraction of the batches from --real-from on")
    ap.add_argument("--real-width", type=int, nargs="+", default=[620],
                    help="widths the pairs are resized to, px (each pair at each width)")
    ap.add_argument("--real-mirror", action="store_true",
                    help="each two-view pair also mirrored (the flipped right view as the "
                         "reference, the flipped left as its match): twice the reference views")
    ap.add_argument("--scene-cache", default=None,
                    help="folder (outside the repository) that keeps the rendered sim scenes "
                         "between starts (benchmarks/scene_cache.py): a restart then reads "
                         "them in seconds instead of rendering for minutes")
    ap.add_argument("--schedule-from", type=int, default=0,
                    help="step where the warm-up + cosine schedule starts (the --init weights' "
                         "step for a continuation run; repeat it with --resume)")
    return ap


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    keep_freed_memory()  # the steps' freed memory stays for the next (rig/malloc.py)
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    loss = LossConfig(w_proxy=args.w_proxy, w_proxy_fill=args.w_proxy_fill,
                      w_smooth=args.w_smooth,
                      full_res_from_step=args.full_res_from)
    cfg = TrainConfig(preset="small", lr=args.lr, batch=args.batch, loss=loss,
                      trainable=args.train_only, guide_train=args.train_only != "all",
                      cpu_bf16=args.cpu_bf16)
    trainer = Trainer(cfg, device=args.device)
    if args.resume and (out / "last.pt").exists():
        load_checkpoint(out / "last.pt", trainer)
    elif args.init:
        load_checkpoint(Path(args.init), trainer)
    # the precision is part of the recipe: bf16 and float32 runs of one command differ
    print(f"start at step {trainer.step_count}, {trainer.precision}", flush=True)
    ema = start_ema(trainer, out, args.ema_decay, args.resume)

    t0 = time.monotonic()
    real1, real2 = real_triplets(1, args.read_eval_data), real_triplets(2, args.read_eval_data)
    if args.read_eval_data:
        print("WARNING --read-eval-data: training on the evaluation-only shared Middlebury "
              "scenes; this run's held-out figures on them are contaminated", flush=True)
    pairs, multi = split_by_views(
        real_pairs(args.real_dir, args.real_width, tuple(args.crop), args.real_mirror)
        if args.real_dir else [])
    three = real1 + real2 + multi  # the real three-view scenes, drawn apart from the pairs
    if args.real_dir:
        print(f"real pairs: {len(pairs)} scene(s), three-view sets: {len(multi)} scene(s) from "
              f"{', '.join(args.real_dir)} at widths {args.real_width}", flush=True)
    cache = Path(args.scene_cache) if args.scene_cache else None
    val_sim = sim_scenes(6, 640, 480, 560.0, seed=777, hard=False, cache=cache)
    # a continuation run that starts in stage 2 never draws from stage 1
    stage1 = (sim_scenes(300, 320, 240, 280.0, seed=3, hard=False, cache=cache) + real1
              if trainer.step_count < args.stage2_at else [])
    print(f"scenes ready in {time.monotonic() - t0:.0f} s: stage1 {len(stage1)}, real "
          f"{len(real1)}+{len(real2)}", flush=True)
    for s in real1 + real2 + val_sim[:2]:
        print(f"proxy {s.name}: " + " ".join(f"{k} {v:.3f}" for k, v in s.extra["stats"].items()),
              flush=True)
    stage2: list[ProxiedScene] | None = None
    rng = np.random.default_rng(args.seed + trainer.step_count)
    log = (out / "log.jsonl").open("a")
    t_start = time.monotonic()
    while trainer.step_count < args.steps:
        step = trainer.step_count
        if args.hours and time.monotonic() - t_start > args.hours * 3600:
            break
        if step >= args.stage2_at and stage2 is None:
            stage2 = (sim_scenes(200, 640, 480, 560.0, seed=1, hard=False, cache=cache)
                      + sim_scenes(200, 640, 480, 560.0, seed=11, hard=True, cache=cache)
                      + sim_scenes(args.sim_wide, 640, 480, 560.0, seed=21, hard=False,
                                   cache=cache, **WIDE_SIM)
                      + real1 + real2)
            print(f"stage 2: {len(stage2)} scenes", flush=True)
        scenes, crop = ((stage1, (128, 256)) if step < args.stage2_at
                        else (stage2, tuple(args.crop)))
        if (step >= max(args.stage2_at, args.real_from) and (three or pairs)
                and rng.random() < args.real_fraction):
            # pairs and triplets never share a batch (a batch has one set of views); each
            # real scene is as likely as any other (a few three-view sets are not half the draws)
            scenes = pairs if rng.random() < len(pairs) / (len(pairs) + len(three)) else three
        lr = lr_at(step - args.schedule_from, args.steps - args.schedule_from, args.lr, args.lr_min)
        for g in trainer.optimizer.param_groups:
            g["lr"] = lr
        t = time.monotonic()
        terms = trainer.step(sample_batch(scenes, args.batch, crop, rng))
        if ema is not None:
            ema.update(trainer.net)
        rec = {"step": trainer.step_count, "lr": lr, "dt": time.monotonic() - t, **terms}
        if trainer.step_count % args.eval_every == 0:
            rec["val_sim"] = validate(trainer, val_sim)
            rec["val_real"] = validate(trainer, real1)  # {} without the shared data
            nan = float("nan")
            print(f"step {trainer.step_count}: sim EPE {rec['val_sim']['epe']:.3f} "
                  f"Bad-2 {rec['val_sim']['bad2']:.2f} | real EPE "
                  f"{rec['val_real'].get('epe', nan):.3f} "
                  f"Bad-2 {rec['val_real'].get('bad2', nan):.2f} | guided sim "
                  f"{rec['val_sim'].get('g_epe', float('nan')):.3f} / "
                  f"{rec['val_sim'].get('g_bad2', float('nan')):.2f} real "
                  f"{rec['val_real'].get('g_epe', float('nan')):.3f} / "
                  f"{rec['val_real'].get('g_bad2', float('nan')):.2f} | total {terms['total']:.4f} "
                  f"proxy {terms.get('proxy', 0):.3f} dt {rec['dt']:.2f}", flush=True)
        log.write(json.dumps(rec) + "\n")
        log.flush()
        if trainer.step_count % args.checkpoint_every == 0:
            save_run(out, trainer, ema)
        if trainer.step_count % 500 == 0:
            save_run(out, trainer, ema, f"step_{trainer.step_count}.pt")
    save_run(out, trainer, ema)
    print(f"saved {out / 'last.pt'} at step {trainer.step_count}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Supervised synthetic pretraining (issue 22): the sim's exact ground truth, FlyingThings3D-style
scenes textured with real photographs, at image sizes from 160 to 1280 px wide.

Each step is a batch of random crops (the same window in every view and in the ground truth,
random left↔right mirroring and up↔down flips) from a rotating pool of rendered scenes
(benchmarks/pretrain_scenes.py): worker processes render new scenes while the net trains, and
each new render replaces the oldest in the pool, so the renderer never sits in the step (its
time and the main loop's wait for it are logged). The loss is the supervised term
(online/supervised.py: smooth-L1 on disparity + the Laplacian NLL of log σ) plus the
self-supervised multiscopic loss of the online loop, so the net stays one that the online
loop's loss agrees with.

Validation (every ``--eval-every`` steps; logged, never used to pick a checkpoint): EPE and
Bad-2 on held-out things scenes (a seed range no training scene uses) at 640×480, 320×240 and
160×120, and on the ideal sim of seed 777 at 640×480 (the ideal-sim bar: ≤ 0.5 px).

    python -m benchmarks.pretrain --out /root/rigd_pretrain --init online/weights/small.pt \\
        --photos /root/rigd_data/photos --threads 1
    python -m benchmarks.pretrain --out /root/rigd_pretrain --resume ...   # after a stop

Log: OUT/log.jsonl (one record per step, ``val`` every eval). Checkpoints: OUT/last.pt every
``--checkpoint-every`` steps (atomic, online/checkpoint.py) and OUT/step_N.pt every
``--keep-every``. On CUDA the trainer uses mixed precision (benchmarks/pretrain_gpu.sh).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import threading
import time
from collections import deque
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import replace
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import torch

from benchmarks.pretrain_scenes import RenderedScene, SceneSpec, draw_spec, render_spec
from online.checkpoint import load_checkpoint, save_checkpoint
from online.metrics import disparity_metrics
from online.multiscopic import LossConfig
from online.trainer import TrainConfig, Trainer
from rig.malloc import keep_freed_memory

#: Seeds of training scenes are in [TRAIN_SEED_BASE, VAL_SEED_BASE); validation scenes use
#: seeds from VAL_SEED_BASE on, and the ideal sim's seed 777.
TRAIN_SEED_BASE = 1_000_000
VAL_SEED_BASE = 900_000_000
DIVISOR = 16


def lr_at(step: int, total: int, lr: float, lr_min: float, warmup: int) -> float:
    """Linear warm-up over ``warmup`` steps, then cosine decay to ``lr_min`` at ``total``."""
    if step < warmup:
        return lr * (step + 1) / warmup
    t = min(1.0, (step - warmup) / max(1, total - warmup))
    return lr_min + 0.5 * (lr - lr_min) * (1.0 + math.cos(math.pi * t))


def crop_shape(scene: RenderedScene, crop: tuple[int, int]) -> tuple[int, int]:
    """The crop (H, W) for a scene: ``crop`` clipped to the scene, multiples of 16."""
    h, w = scene.gt.shape
    return (min(crop[0], h) // DIVISOR * DIVISOR, min(crop[1], w) // DIVISOR * DIVISOR)


def sample_gt_batch(pool: list[RenderedScene], batch: int, crop: tuple[int, int],
                    rng: np.random.Generator, maps=None) -> dict:
    """A trainer batch with "gt": ``batch`` random crops of scenes of one crop shape (the
    shape of a random pool scene), each randomly mirrored (left and right views swapped, all
    flipped) and flipped upside down (rows of a rectified rig stay rows).

    Returns {"images": {view: (B, 3, h, w) float [0, 1]}, "scales": {view: (B,)},
    "gt": (B, 1, h, w) float32 px}; ``maps``: scene → {key: (H, W) map of the center view},
    each cropped and flipped with the ground truth into batch[key] (B, 1, h, w) (the guided
    stage's hint: benchmarks/pretrain_guide.py)."""
    shape = crop_shape(pool[int(rng.integers(len(pool)))], crop)
    same = [s for s in pool if crop_shape(s, crop) == shape]
    views = [v for v in ("left", "center", "right") if v in same[0].images]
    imgs: dict[str, list] = {v: [] for v in views}
    gts = []
    more: dict[str, list] = {}
    ch, cw = shape
    for _ in range(batch):
        s = same[int(rng.integers(len(same)))]
        h, w = s.gt.shape
        y, x = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
        win = (slice(y, y + ch), slice(x, x + cw))
        vs = {v: s.images[v][win] for v in views}
        g = s.gt[win]
        ms = {k: m[win] for k, m in (maps(s) if maps else {}).items()}
        if "left" in vs and rng.random() < 0.5:
            vs = {"left": vs["right"][:, ::-1], "center": vs["center"][:, ::-1],
                  "right": vs["left"][:, ::-1]}
            g = g[:, ::-1]
            ms = {k: m[:, ::-1] for k, m in ms.items()}
        if rng.random() < 0.5:
            vs = {v: im[::-1] for v, im in vs.items()}
            g = g[::-1]
            ms = {k: m[::-1] for k, m in ms.items()}
        for k, m in ms.items():
            more.setdefault(k, []).append(torch.from_numpy(np.ascontiguousarray(m))[None])
        for v in views:
            imgs[v].append(torch.from_numpy(np.ascontiguousarray(vs[v])).permute(2, 0, 1))
        gts.append(torch.from_numpy(np.ascontiguousarray(g))[None])
    return {
        "images": {v: torch.stack(t).float().div_(255.0).contiguous() for v, t in imgs.items()},
        "scales": {v: torch.ones(batch) for v in views if v != "center"},
        "gt": torch.stack(gts).float(),
        **{k: torch.stack(t) for k, t in more.items()},
    }


def validation_sets(photo_dir: str | None, n_things: int = 3,
                    n_ideal: int = 4) -> dict[str, list[RenderedScene]]:
    """Held-out scenes: ``n_things`` things scenes (seeds ≥ VAL_SEED_BASE) at 640×480 and
    their /2 and /4 copies, and ``n_ideal`` scenes of the ideal sim of seed 777 at 640×480
    (train_default's validation scenes). Empty sets are left out. Three scenes are noisy (8
    fresh ones showed the run's progress that its three hid): ask for more with a longer
    eval."""
    from capture.sim import SimConfig, SimRig

    sets: dict[str, list[RenderedScene]] = {"things640": [], "things320": [], "things160": []}
    for i in range(n_things):
        if i < 3:  # the run's first three, fixed by hand
            spec = SceneSpec(VAL_SEED_BASE + i, "things", 640, 480, (1, 2, 4), 560.0,
                             d_max=[56.0, 40.0, 24.0][i], d_min=[3.0, 6.0, 1.5][i],
                             n_surfaces=20, realism=[0.0, 0.5, 1.0][i], photo_dir=photo_dir)
        else:  # more, drawn as the training things scenes are, at 640×480
            drawn = draw_spec(np.random.default_rng(VAL_SEED_BASE + i), VAL_SEED_BASE + i,
                              photo_dir, p_things=1.0)
            spec = replace(drawn, width=640, height=480, factors=(1, 2, 4), focal_px=560.0)
        for s, key in zip(render_spec(spec), sets, strict=True):
            sets[key].append(s)
    rig = SimRig(SimConfig(width=640, height=480, focal_px=560.0, seed=777,
                           relayout_every=1)) if n_ideal else None
    sets["ideal640"] = []
    for i in range(n_ideal):
        mv = rig.capture()
        sets["ideal640"].append(RenderedScene(f"ideal-777-{i}", dict(mv.images),
                                              mv.gt_disparity.astype(np.float32), 0.0))
    return {k: v for k, v in sets.items() if v}


def validate(trainer: Trainer, sets: dict[str, list[RenderedScene]]) -> dict[str, dict]:
    """Unguided center→right EPE and Bad-2 per validation set (whole images)."""
    out = {}
    for key, scenes in sets.items():
        rows = []
        for s in scenes:
            t = {v: torch.from_numpy(s.images[v]).permute(2, 0, 1).float().div(255)[None]
                 for v in ("center", "right")}
            d = trainer.predict(t)["right"][0][0, 0].cpu().numpy()
            rows.append(disparity_metrics(d, s.gt))
        out[key] = {k: float(np.mean([r[k] for r in rows])) for k in ("epe", "bad2")}
    return out


class ScenePool:
    """A rotating pool of rendered scenes fed by worker processes (``workers`` = 0: rendered
    inline, for tests). ``refill()`` takes finished renders (each replaces the oldest scenes)
    and keeps up to ``workers`` renders in flight."""

    def __init__(self, size: int, workers: int, photo_dir: str | None, seed: int,
                 start_step: int, p_things: float = 0.85, max_width: int | None = None,
                 p_ideal: float = 0.0):
        self.size = size
        self.max_width = max_width
        self.scenes: deque[RenderedScene] = deque()
        self.photo_dir = photo_dir
        self.p_things = p_things
        self.p_ideal = p_ideal
        # scene seeds: a stream per (run seed, start step), so a resumed run draws new scenes
        self._rng = np.random.default_rng(np.random.SeedSequence([seed, 5, start_step]))
        self._serial = 0
        self._start = start_step
        self._exec = (ProcessPoolExecutor(workers, mp_context=get_context("spawn"))
                      if workers > 0 else None)
        self._workers = workers
        self._flight: list[Future] = []
        self.render_s: list[float] = []

    def _spec(self) -> SceneSpec:
        # from TRAIN_SEED_BASE up: never the ideal validation's seed 777 (an ideal spec of
        # that seed would be the validation scene itself)
        seed = TRAIN_SEED_BASE + (self._start * 1000 + self._serial) % (
            VAL_SEED_BASE - TRAIN_SEED_BASE)
        self._serial += 1
        return draw_spec(self._rng, seed, self.photo_dir, self.p_things, self.max_width,
                         self.p_ideal)

    def _add(self, scenes: list[RenderedScene]) -> None:
        for s in scenes:
            self.scenes.append(s)
        if scenes:
            self.render_s.append(scenes[0].render_s)
        while len(self.scenes) > self.size:
            self.scenes.popleft()

    def refill(self, wait: bool = False, submit: bool = True) -> int:
        """Collect finished renders; with ``submit`` keep ``workers`` renders in flight; with
        ``wait`` block for one. Returns the number of renders taken."""
        if self._exec is None:
            if not submit and not wait:
                return 0
            self._add(render_spec(self._spec()))
            return 1
        taken = 0
        if wait and not self._flight:
            self._flight.append(self._exec.submit(render_spec, self._spec()))
        if wait and not any(f.done() for f in self._flight):
            self._flight[0].result()
        for f in [f for f in self._flight if f.done()]:
            self._flight.remove(f)
            self._add(f.result())
            taken += 1
        while submit and len(self._flight) < self._workers:
            self._flight.append(self._exec.submit(render_spec, self._spec()))
        return taken

    def close(self) -> None:
        if self._exec is not None:
            for f in self._flight:
                f.cancel()
            self._exec.shutdown(wait=False, cancel_futures=True)


@contextlib.contextmanager
def stop_on_signals(signals=(signal.SIGTERM, signal.SIGINT)):
    """Yields an Event that SIGTERM / SIGINT set while the block runs (the handlers of before
    come back after it): the run then ends after its current step, saves last.pt and shuts
    its render workers down (dying on the signal would leave them running)."""
    stop = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield stop  # signals reach the main thread only
        return
    before = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in signals}
    try:
        yield stop
    finally:
        for sig, handler in before.items():
            signal.signal(sig, handler)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="run folder (outside the repository)")
    ap.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    ap.add_argument("--init", default=None, help="start from these weights (e.g. the shipped "
                                                 "online/weights/small.pt)")
    ap.add_argument("--photos", default=os.environ.get("RIGD_PHOTOS"),
                    help="folder of photographs for the things textures (default $RIGD_PHOTOS; "
                         "none: procedural textures)")
    ap.add_argument("--steps", type=int, default=60000, help="last step (of the schedule)")
    ap.add_argument("--hours", type=float, default=None, help="stop after this wall time")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--crop", type=int, nargs=2, default=(160, 320), metavar=("H", "W"))
    ap.add_argument("--lr", type=float, default=2e-4)
    ap.add_argument("--lr-min", type=float, default=1e-5)
    ap.add_argument("--warmup", type=int, default=300)
    ap.add_argument("--w-supervised", type=float, default=1.0)
    ap.add_argument("--w-sup-nll", type=float, default=0.1)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu", help="cpu or cuda (mixed precision)")
    ap.add_argument("--workers", type=int, default=1, help="render processes (0 = inline)")
    ap.add_argument("--pool", type=int, default=120, help="scenes kept (all sizes)")
    ap.add_argument("--render-every", type=int, default=2,
                    help="submit a new render every this many steps (1: as fast as the "
                         "workers go)")
    ap.add_argument("--w-self", type=float, default=1.0,
                    help="scale of the self-supervised terms (λ1..λ4) on the sim batches")
    ap.add_argument("--min-pool", type=int, default=24, help="scenes before the first step")
    ap.add_argument("--p-things", type=float, default=0.85,
                    help="share of things scenes (the rest: the live sim's planes)")
    ap.add_argument("--p-ideal", type=float, default=0.15,
                    help="share of scenes drawn as the ideal live sim exactly (rehearsal: "
                         "the ideal-sim bar must hold); the rest per --p-things")
    ap.add_argument("--checkpoint-every", type=int, default=50)
    ap.add_argument("--keep-every", type=int, default=1000)
    ap.add_argument("--eval-every", type=int, default=250)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--val-things", type=int, default=3,
                    help="held-out things scenes (3 fixed ones, then drawn ones)")
    ap.add_argument("--val-ideal", type=int, default=4, help="held-out ideal sim scenes")
    ap.add_argument("--eval-only", action="store_true",
                    help="validate the --init / --resume weights, log it, train nothing")
    ap.add_argument("--max-width", type=int, default=None,
                    help="render only the sizes up to this width (pretrain_scenes.SIZES)")
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    keep_freed_memory()
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    base = LossConfig()
    loss = LossConfig(w_proxy=0.0, full_res_from_step=0, w_supervised=args.w_supervised,
                      w_sup_nll=args.w_sup_nll, w_photo=base.w_photo * args.w_self,
                      w_unc=base.w_unc * args.w_self, w_mutual=base.w_mutual * args.w_self,
                      w_smooth=base.w_smooth * args.w_self)
    cfg = TrainConfig(preset="small", lr=args.lr, batch=args.batch, crop=tuple(args.crop),
                      loss=loss)
    trainer = Trainer(cfg, device=args.device)
    schedule_from = 0
    if args.resume and (out / "last.pt").exists():
        payload = load_checkpoint(out / "last.pt", trainer)
        schedule_from = int(payload.get("extra", {}).get("schedule_from", 0))
    elif args.init:
        load_checkpoint(Path(args.init), trainer)
        schedule_from = trainer.step_count
    extra = {"schedule_from": schedule_from, "args": {k: (list(v) if isinstance(v, tuple) else v)
                                                       for k, v in vars(args).items()}}
    print(f"start at step {trainer.step_count} (schedule from {schedule_from}), photos "
          f"{args.photos}", flush=True)
    t0 = time.monotonic()
    val_sets = validation_sets(args.photos, args.val_things, args.val_ideal)
    if args.eval_only:
        # the weights' validation without a step: the baseline row of a run's log
        rec = {"step": trainer.step_count, "val": validate(trainer, val_sets), "eval_only": True}
        with (out / "log.jsonl").open("a") as log:
            log.write(json.dumps(rec) + "\n")
        print(json.dumps(rec), flush=True)
        return 0
    pool = ScenePool(args.pool, args.workers, args.photos, args.seed, trainer.step_count,
                     args.p_things, args.max_width, args.p_ideal)
    with contextlib.ExitStack() as stack:
        stack.callback(pool.close)
        stop = stack.enter_context(stop_on_signals())
        while len(pool.scenes) < args.min_pool:
            pool.refill(wait=True)
        print(f"validation + first {len(pool.scenes)} scenes in {time.monotonic() - t0:.0f} s",
              flush=True)
        rng = np.random.default_rng(np.random.SeedSequence([args.seed, 6, trainer.step_count]))
        log = stack.enter_context((out / "log.jsonl").open("a"))
        run_steps(args, trainer, pool, val_sets, rng, log, extra, stop, time.monotonic())
    save_checkpoint(out / "last.pt", trainer, extra)
    print(f"saved {out / 'last.pt'} at step {trainer.step_count}", flush=True)
    return 0


def run_steps(args, trainer: Trainer, pool: ScenePool, val_sets, rng, log, extra: dict,
              stop: threading.Event, t_start: float) -> None:
    """The training loop of :func:`main` until --steps, --hours or a stop signal."""
    out = Path(args.out)
    schedule_from = int(extra["schedule_from"])
    while trainer.step_count < args.steps:
        if args.hours and time.monotonic() - t_start > args.hours * 3600:
            break
        if stop.is_set():
            print(f"stopped by a signal at step {trainer.step_count}", flush=True)
            break
        t = time.monotonic()
        # a new render every --render-every steps: the renderer's share of the machine
        taken = pool.refill(submit=trainer.step_count % args.render_every == 0)
        t_pool = time.monotonic() - t
        lr = lr_at(trainer.step_count - schedule_from, args.steps - schedule_from, args.lr,
                   args.lr_min, args.warmup)
        for g in trainer.optimizer.param_groups:
            g["lr"] = lr
        batch = sample_gt_batch(list(pool.scenes), args.batch, tuple(args.crop), rng)
        t = time.monotonic()
        terms = trainer.step(batch)
        rec = {"step": trainer.step_count, "lr": lr, "dt": time.monotonic() - t,
               "pool_s": t_pool, "renders": taken,
               "crop": list(batch["gt"].shape[-2:]), **terms}
        if taken:
            rec["render_s"] = pool.render_s[-1]
        if trainer.step_count % args.eval_every == 0 and val_sets:
            rec["val"] = validate(trainer, val_sets)
            v = rec["val"]
            print(f"step {trainer.step_count}: " + " | ".join(
                f"{k} EPE {m['epe']:.3f} Bad-2 {m['bad2']:.2f}" for k, m in v.items())
                + f" | total {terms['total']:.4f} sup {terms.get('sup', float('nan')):.3f} "
                  f"dt {rec['dt']:.2f}", flush=True)
        log.write(json.dumps(rec) + "\n")
        log.flush()
        if trainer.step_count % args.checkpoint_every == 0:
            save_checkpoint(out / "last.pt", trainer, extra)
        if trainer.step_count % args.keep_every == 0:
            save_checkpoint(out / f"step_{trainer.step_count}.pt", trainer, extra)


if __name__ == "__main__":
    raise SystemExit(main())

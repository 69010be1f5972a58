"""``rigd train``: offline self-supervised training on recorded scenes.

Single process by default; under ``torchrun --nproc_per_node N -m rig.app.cli train ...``
(WORLD_SIZE > 1) every rank trains on its DistributedSampler share through
DistributedDataParallel and rank 0 prints and writes checkpoints.

The implementation: :mod:`rig.app.commands.train` holds the parser, so that
``rigd train --help`` imports no torch.
"""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader, DistributedSampler

from online.checkpoint import (
    DEFAULT_WEIGHTS,
    load_checkpoint,
    load_weights,
    resolve_checkpoint,
    save_checkpoint,
)
from online.data import SceneDataset, collate
from online.multiscopic import LossConfig
from online.proxy import ProxyConfig
from online.trainer import TrainConfig, Trainer, init_distributed
from rig.app.commands.args import apply_threads
from rig.app.scenes import good_scenes
from rig.errors import ConfigError, DataError
from rig.paths import check_output_dir

log = logging.getLogger("rigd.app.commands.train")
MAX_CONSECUTIVE_SKIPS = 50



def _loader(ds: SceneDataset, batch: int, workers: int, seed: int, rank: int, world: int):
    sampler = DistributedSampler(ds, world, rank, shuffle=True, seed=seed) if world > 1 else None
    g = torch.Generator().manual_seed(seed + rank)
    return DataLoader(ds, batch_size=batch, shuffle=sampler is None, sampler=sampler,
                      num_workers=workers, collate_fn=collate, drop_last=len(ds) >= batch * world,
                      generator=g, persistent_workers=workers > 0), sampler


def _progress(step: int, total: int, terms: dict, rate: float, eta_s: float) -> str:
    t = " ".join(f"{k} {terms[k]:.4f}" for k in ("total", "photo", "unc", "mutual", "smooth"))
    m, s = divmod(int(eta_s), 60)
    return f"step {step}/{total}  {t}  {rate:.2f} samples/s  eta {m}m{s:02d}s"


def _check_crop(ds: SceneDataset, crop: tuple[int, int]) -> None:
    """Every scene at least as large as the crop, checked here (from meta.json, else the first
    item) rather than as a traceback from a DataLoader worker."""
    import json

    ch, cw = crop
    small = []
    for p in ds.paths:
        try:
            h, w = json.loads((p / "meta.json").read_text())["size"]
        except (OSError, ValueError, KeyError, TypeError):
            continue  # the paper's layout, or a bad scene the reader reports itself
        if h < ch or w < cw:
            small.append((p, h, w))
    if small:
        p, h, w = small[0]
        fit_h, fit_w = (min(s[k] for s in small) for k in (1, 2))
        fit_h, fit_w = (x // 32 * 32 if x >= 32 else x for x in (fit_h, fit_w))
        raise ConfigError(f"--crop {ch} {cw}: larger than {len(small)} of {len(ds)} scene(s) (e.g. "
                          f"{p.name}: {h}×{w}); pass --crop H W no larger than the smallest scene, "
                          f"e.g. --crop {min(fit_h, ch)} {min(fit_w, cw)}")
    ds[0]  # the first scene in this process: a one-line DataError for any layout


def _loss_config(args) -> LossConfig:
    if args.proxy_weight is not None and args.proxy_weight < 0:
        raise ConfigError(f"--proxy-weight: expected ≥ 0, got {args.proxy_weight}")
    if args.proxy_weight is None:
        return LossConfig(mode=args.mode)
    return LossConfig(mode=args.mode, w_proxy=args.proxy_weight)


def run(args) -> int:
    apply_threads(args)
    if args.steps < 1 or args.batch < 1 or args.checkpoint_every < 1 or args.log_every < 1:
        raise ConfigError("train: expected --steps, --batch, --checkpoint-every, --log-every ≥ 1, "
                          f"got {args.steps}, {args.batch}, {args.checkpoint_every}, {args.log_every}")
    rank, world = init_distributed()
    torch.manual_seed(args.seed + rank)
    device = args.device
    if device is None and torch.cuda.is_available():
        device = f"cuda:{torch.cuda.current_device()}"
    cfg = TrainConfig(preset=args.preset, max_disp=args.max_disp, lr=args.lr, batch=args.batch,
                      crop=tuple(args.crop), loss=_loss_config(args),
                      amp=not args.no_amp, cpu_bf16=False if args.no_amp else args.cpu_bf16)
    out = check_output_dir(args.out, "--out")  # before minutes of training, not after
    last = out / "last.pt"
    scenes, _ = good_scenes(args.data)  # bad ones skipped, counted, before any worker starts
    proxy = (ProxyConfig(max_disp=cfg.net_preset().max_disp) if cfg.loss.w_proxy > 0 else None)
    ds = SceneDataset(scenes, crop=cfg.crop, proxy=proxy)
    _check_crop(ds, cfg.crop)
    trainer = Trainer(cfg, device=device)
    if args.resume is not None:
        path = Path(args.resume) if args.resume else last
        load_checkpoint(path, trainer)
        if trainer.step_count >= args.steps:
            raise ConfigError(f"--resume {path}: the checkpoint is at step {trainer.step_count}, at "
                              f"or past --steps {args.steps} (the total, not more steps); pass "
                              f"--steps > {trainer.step_count}, or --init {path} to start a new "
                              "run from its weights")
        if rank == 0:
            print(f"resumed {path} at step {trainer.step_count}", flush=True)
    elif args.init is not None:
        path = resolve_checkpoint(args.init or None,
                                  default=DEFAULT_WEIGHTS.with_name(f"{cfg.preset}.pt"))
        load_weights(path, trainer)
        if rank == 0:
            print(f"initialised from the weights of {path} (optimizer and step fresh)", flush=True)
    loader, sampler = _loader(ds, cfg.batch, args.workers, args.seed, rank, world)
    if rank == 0:
        print(f"training {cfg.preset} (max disp {trainer.net.preset.max_disp}) on {len(ds)} scenes, "
              f"views {ds.views}, crop {cfg.crop}, batch {cfg.batch}×{world}, loss {args.mode}, "
              f"device {trainer.device}", flush=True)
    tty = sys.stdout.isatty()
    epoch, t0, samples, start_step = 0, time.monotonic(), 0, trainer.step_count
    terms: dict = {}
    consecutive_skips = 0
    while trainer.step_count < args.steps:
        if sampler is not None:
            sampler.set_epoch(epoch)
        for batch in loader:
            terms = trainer.step(batch)
            consecutive_skips = consecutive_skips + 1 if terms["skipped"] else 0
            if consecutive_skips >= MAX_CONSECUTIVE_SKIPS:
                raise DataError(f"train: expected finite losses, got {consecutive_skips} non-finite "
                                f"steps in a row; check the scenes in {args.data} (NaN pixels?) "
                                f"or lower --lr")
            samples += batch["images"]["center"].shape[0] * world
            step = trainer.step_count
            if rank == 0 and (step % args.log_every == 0 or step == args.steps):
                dt = time.monotonic() - t0
                rate = samples / dt if dt > 0 else 0.0
                per_step = dt / max(1, step - start_step)
                line = _progress(step, args.steps, terms, rate, per_step * (args.steps - step))
                if trainer.skipped_steps:
                    line += f"  skipped {trainer.skipped_steps}"
                print(("\r" + line) if tty else line, end="" if tty else "\n", flush=True)
            if rank == 0 and step % args.checkpoint_every == 0 and not terms.get("skipped"):
                save_checkpoint(last, trainer, extra={"epoch": epoch})
            if trainer.step_count >= args.steps:
                break
        epoch += 1
    if rank == 0:
        save_checkpoint(last, trainer, extra={"epoch": epoch})
        if tty:
            print()
        print(f"saved {last} at step {trainer.step_count} ({trainer.skipped_steps} skipped steps)",
              flush=True)
    return 0

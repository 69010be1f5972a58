"""Regenerate every table, JSON file and figure of docs/RESULTS.md from the shipped code.

    python -m benchmarks.make_results --train-data DIR [--data-root ../shared/data] [--work DIR]
    python -m benchmarks.make_results --quick --work /tmp/q --out /tmp/q/docs   # smoke run

Sections (``--only`` picks some; the default is all):

- ``depth``: the depth a user gets (benchmarks/depth_results.py): the default weights, the same
  after adaptation on each set (with and without the proxy term) and StereoSGBM, per region
  type, on fresh sim seeds (ideal and hard), the shared Middlebury triplets and KITTI frames;
- ``training``: the default weights' training run (loss terms, mutual-gate fractions,
  validation EPE), from benchmarks/train_default.py's log (``--train-jsonl``);
- ``ablation``: the five loss variants of the paper's ablation (2 images / 3 without cross /
  cross / + mutual / + uncertainty-aware) trained with ``rigd train`` from the SAME seed (same
  init), on the same training scenes, with the same small budget (:class:`Budget`), then scored
  on the held-out sim test set: EPE, D1-all, D1 on occluded pixels;
- ``sim``: the held-out sim test set (fixed seed :data:`TEST_SEED`, never used for training):
  EPE, Bad-0.5/1/2 of the default weights, of the ablation's "2 images" variant (photometric +
  smoothness on one stereo pair: the paper's "Godard et al." row), of the ablation's full
  variant (same budget as that row), of StereoSGBM and of a constant guess (the median true
  disparity of the set) as a floor;
- ``middlebury``: the real multi-view triplets under the data root: default weights before and
  after online fine-tuning on each scene's own three views (self-supervised, no ground truth),
  beside StereoSGBM;
- ``live``: a live sim run: the default weights fine-tuned one step per captured scene, the
  error on each new scene (before training on it) against the frozen default weights on the
  same scenes;
- ``curve``: the default weights' training curve, from docs/results/train_small.json (made from
  the ``rigd train`` log with ``--train-log``);
- ``faults``: the fault run's table from benchmarks/results/fault_run.json (written by
  ``python -m benchmarks.fault_run``; this does not rerun it);
- ``liveview``: the live view's grab → Rerun latency (p50 / p95 / max and where it goes) and
  .rrd MB per minute beside issue 12's targets, from benchmarks/results/bench_live_loop.json
  (benchmarks/liveview_results.py; written by ``python -m benchmarks.bench_live_loop``, not
  rerun here).

Outputs: ``OUT/results/*.json``, ``OUT/figures/*.png`` and the tables between the
``<!-- table:NAME -->`` … ``<!-- /table:NAME -->`` markers of ``OUT/RESULTS.md`` (the prose around
them is left alone). Trained ablation checkpoints are cached in ``WORK`` (a rerun reuses them).
"""

from __future__ import annotations

import argparse
import collections
import json
import random
import re
import statistics
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from benchmarks import plotting
from benchmarks.liveview_results import section_liveview  # noqa: F401 (a section, by name)
from capture.multiview import Multiview
from capture.recorder import SceneWriter, find_scenes, read_scene
from capture.sim import SimConfig, SimRig
from online.checkpoint import DEFAULT_WEIGHTS, load_checkpoint, load_network
from online.data import collate, crop_item, multiview_to_item
from online.metrics import disparity_metrics, mean_metrics
from online.multiscopic import LossConfig
from online.network import match
from online.sgbm import sgbm_disparity
from online.trainer import TrainConfig, Trainer
from rig.errors import DataError
from rig.malloc import keep_freed_memory

ROOT = Path(__file__).resolve().parent.parent
TEST_SEED = 9001  # the held-out sim test set; training scenes use other seeds (sim-train.yaml: 1)
LIVE_SEED = 9301
SECTIONS = ("depth", "training", "ablation", "sim", "middlebury", "live", "curve", "bench",
            "faults", "liveview")
ABLATION = [
    ("2 images", "2-images"),
    ("3 images, no cross", "3-no-cross"),
    ("cross", "cross"),
    ("+ mutual", "cross+mutual"),
    ("+ uncertainty-aware (full)", "full"),
]


@dataclass(frozen=True)
class Scale:
    """One sim test set's image size and network disparity range (the rig at a scale)."""

    width: int
    height: int
    focal_px: float
    max_disp: int  # the networks' and SGBM's search range at this scale
    scenes: int

    @property
    def name(self) -> str:
        return f"{self.width}x{self.height}"


@dataclass(frozen=True)
class Budget:
    """Everything that sets how much work a run does (sizes px, steps, learning rates)."""

    # the sim rig at full size (640×480, focal 560 px: disparities ≈ 3–45 px) and at quarter
    # scale (160×120, focal 140 px: ≈ 0.7–11 px), where the ablation trains and is scored
    full: Scale = Scale(640, 480, 560.0, 64, 8)
    small: Scale = Scale(160, 120, 140.0, 16, 20)
    ablation_steps: int = 200
    ablation_batch: int = 4
    ablation_crop: tuple[int, int] = (96, 160)  # (H, W)
    # the paper's ablation compares its loss variants: the proxy term (beyond the paper, on by
    # default in `rigd train`) is off in every row; §0 has its own rows
    ablation_proxy_weight: float = 0.0
    lr: float = 1e-3
    crop: tuple[int, int] = (128, 256)  # (H, W) of online fine-tuning (Middlebury, live)
    mb_steps: int = 30
    mb_batch: int = 1
    mb_lr: float = 1e-4  # the daemon's default (rig.config.FinetuneConfig.lr)
    mb_scenes: int = 0  # 0 = all
    live_steps: int = 60
    live_batch: int = 1
    live_eval_every: int = 5
    live_relayout: int = 30
    max_disp: int = 64  # SGBM's range on Middlebury
    train_scenes: int = 0  # quick mode: recorded here when --train-data is not given


FULL = Budget()
QUICK = Budget(full=Scale(160, 96, 140.0, 16, 2), small=Scale(160, 96, 140.0, 16, 2),
               ablation_steps=1, ablation_batch=1, ablation_crop=(64, 128), crop=(64, 128),
               mb_steps=1, mb_scenes=1, live_steps=2, live_eval_every=1, live_relayout=1,
               max_disp=32, train_scenes=2)


# ---------------------------------------------------------------------------- data

def record_sim_scenes(out: Path, seed: int, n: int, width: int, height: int,
                      focal_px: float) -> list[Path]:
    """``n`` sim scenes (a fresh random layout each) from ``seed`` in ``out``; reused if there."""
    have = find_scenes(out) if out.is_dir() else []
    if len(have) >= n:
        return have[:n]
    rig = SimRig(SimConfig(width=width, height=height, focal_px=focal_px, seed=seed,
                           relayout_every=1))
    writer = SceneWriter(out)
    for _ in range(n):
        writer.write(rig.capture())
    return find_scenes(out)[:n]


def _rgb_u8(t: torch.Tensor) -> np.ndarray:
    return (t.permute(1, 2, 0).numpy() * 255.0 + 0.5).clip(0, 255).astype(np.uint8)


# ---------------------------------------------------------------------------- predictors

def net_predictor(path: Path, max_disp: int | None = None, min_width: int | None = None):
    """Center–right disparity of a checkpoint (its own max disparity unless ``max_disp``;
    ``min_width``: narrower images upsampled first, online/network.py ``match_many``)."""
    net = load_network(path, "cpu", max_disp=max_disp)

    def predict(mv: Multiview) -> np.ndarray:
        item = multiview_to_item(mv, ["center", "right"])
        # bf16 autocast as the trainer and daemon run it on CPU (6× faster here; the learner's
        # benchmark measured 0.01 px mean difference to fp32)
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
            d, _ = match(net, item["images"]["center"][None], item["images"]["right"][None],
                         "right", min_width=min_width)
        return d[0, 0].float().numpy()

    predict.net = net
    return predict


def sgbm_predictor(max_disp: int):
    def predict(mv: Multiview) -> np.ndarray:
        return sgbm_disparity(mv.images["center"], mv.images["right"], max_disp)
    return predict


def constant_predictor(value: float):
    def predict(mv: Multiview) -> np.ndarray:
        return np.full(mv.size, value, np.float32)
    return predict


def gt_right(mv: Multiview) -> np.ndarray:
    """Ground truth for the center–right pair, px of that pair's own baseline."""
    return np.nan_to_num(mv.gt_disparity.astype(np.float32), nan=0.0) * float(mv.scale("right"))


def score(predict, scenes: list[Multiview]) -> dict:
    rows = []
    for mv in scenes:
        t0 = time.perf_counter()
        pred = predict(mv)
        dt = time.perf_counter() - t0
        m = disparity_metrics(pred, gt_right(mv), occluded=mv.occlusion.get("right"))
        m["time_s"] = dt
        m["scene"] = str(mv.extra.get("scene") or Path(str(mv.extra.get("path", ""))).name)
        rows.append(m)
    mean = mean_metrics([{k: v for k, v in r.items() if k != "scene"} for r in rows])
    return {"mean": mean, "scenes": rows}


# ---------------------------------------------------------------------------- training

def train_variant(mode: str, train_data: Path, out: Path, b: Budget, threads: int) -> Path:
    """``rigd train`` for one loss mode (seed 0: every variant starts from the same init)."""
    from rig.app.cli import main as rigd

    ckpt = out / "last.pt"
    done = out / "DONE.json"
    want = {"mode": mode, "steps": b.ablation_steps, "batch": b.ablation_batch,
            "crop": list(b.ablation_crop), "lr": b.lr, "max_disp": b.small.max_disp,
            "data": str(train_data), "proxy_weight": b.ablation_proxy_weight}
    if ckpt.is_file() and done.is_file() and json.loads(done.read_text()) == want:
        return ckpt
    argv = ["train", "--data", str(train_data), "--preset", "small", "--mode", mode,
            "--steps", str(b.ablation_steps), "--batch", str(b.ablation_batch),
            "--crop", str(b.ablation_crop[0]), str(b.ablation_crop[1]), "--lr", str(b.lr),
            "--max-disp", str(b.small.max_disp), "--seed", "0",
            "--proxy-weight", str(b.ablation_proxy_weight),
            "--out", str(out), "--log-every", "10", "--checkpoint-every", "1000000",
            "--workers", "0", "--threads", str(threads)]
    print(f"[ablation] rigd {' '.join(argv)}", flush=True)
    if rigd(argv) != 0:
        raise DataError(f"ablation: `rigd train --mode {mode}` failed; see its output above")
    done.write_text(json.dumps(want))
    return ckpt


def finetune_on(trainer: Trainer, scenes: list[Multiview], steps: int, batch: int,
                crop: tuple[int, int], rng: random.Random) -> list[float]:
    """``steps`` self-supervised steps on random aligned crops of ``scenes`` (no ground truth:
    the items are built without it). Returns the total loss per step."""
    items = [multiview_to_item(replace(mv, gt_disparity=None, occlusion={})) for mv in scenes]
    losses = []
    for _ in range(steps):
        picked = []
        for _ in range(batch):
            it = items[rng.randrange(len(items))]
            h, w = it["images"]["center"].shape[1:]
            ch, cw = min(crop[0], h), min(crop[1], w)
            picked.append(crop_item(it, rng.randrange(h - ch + 1), rng.randrange(w - cw + 1), ch, cw))
        losses.append(trainer.step(collate(picked))["total"])
    return losses


def trainer_from(weights: Path, b: Budget, lr: float, batch: int) -> Trainer:
    t = Trainer(TrainConfig(preset="small", lr=lr, batch=batch, crop=b.crop, freeze_bn=True,
                            loss=LossConfig(mode="full")), device="cpu")
    load_checkpoint(weights, t)
    # a checkpoint's Adam state carries its own learning rate: use the one asked for
    for g in t.optimizer.param_groups:
        g["lr"] = lr
    return t


# ---------------------------------------------------------------------------- sections

def section_ablation(ctx) -> dict:
    b = ctx.budget
    rows = {}
    for label, mode in ABLATION:
        ckpt = train_variant(mode, ctx.train_data, ctx.work / "ablation" / mode, b, ctx.threads)
        res = score(net_predictor(ckpt), ctx.test_scenes(b.small))
        rows[mode] = {"label": label, "checkpoint": str(ckpt), **res}
        m = res["mean"]
        print(f"[ablation] {label:<28} EPE {m['epe']:.3f}  D1 {m['d1']:.2f}  "
              f"D1-occ {m.get('d1_occ', float('nan')):.2f}", flush=True)
    sg = score(sgbm_predictor(b.small.max_disp), ctx.test_scenes(b.small))
    out = {"budget": {k: getattr(b, k) for k in ("ablation_steps", "ablation_batch",
                                                 "ablation_crop", "lr")},
           "scale": asdict(b.small), "sgbm": sg,
           "train_data": str(ctx.train_data), "train_scenes": len(find_scenes(ctx.train_data)),
           "test_seed": TEST_SEED, "variants": rows}
    ctx.write_json("ablation", out)
    lines = ["| loss | EPE px | D1-all % | D1 occluded % | Bad-2 % |", "|---|---:|---:|---:|---:|"]
    for r in rows.values():
        m = r["mean"]
        lines.append(f"| {r['label']} | {m['epe']:.2f} | {m['d1']:.2f} | "
                     f"{m.get('d1_occ', float('nan')):.2f} | {m['bad2']:.2f} |")
    m = sg["mean"]
    lines.append(f"| *StereoSGBM (reference)* | {m['epe']:.2f} | {m['d1']:.2f} | "
                 f"{m.get('d1_occ', float('nan')):.2f} | {m['bad2']:.2f} |")
    ctx.table("ablation", lines)
    plotting.bar_chart(ctx.fig("ablation.png"), [r["label"].replace("uncertainty-aware", "unc.")
                                                 for r in rows.values()],
                       {"D1-all %": [r["mean"]["d1"] for r in rows.values()],
                        "D1 occluded %": [r["mean"].get("d1_occ", float("nan"))
                                          for r in rows.values()]},
                       f"Ablation on the sim test set ({b.ablation_steps} steps x batch "
                       f"{b.ablation_batch} each)", "%")
    return out


def section_sim(ctx) -> dict:
    """The held-out test set at both scales (the ablation's variants were trained at the small
    one; the default weights' curriculum ends at the full one)."""
    b = ctx.budget
    out = {"test_seed": TEST_SEED, "weights": str(ctx.weights) if ctx.weights else None,
           "scales": {}}
    lines = ["| test set | method | EPE px | Bad-0.5 % | Bad-1 % | Bad-2 % | D1-all % | s / pair |",
             "|---|---|---:|---:|---:|---:|---:|---:|"]
    scales = [b.full] if b.full == b.small else [b.full, b.small]
    for sc in scales:
        scenes = ctx.test_scenes(sc)
        gts = np.concatenate([gt_right(mv)[gt_right(mv) > 0] for mv in scenes])
        methods = {}
        if ctx.weights is not None:
            methods["ours (default weights)"] = net_predictor(ctx.weights)
            if sc.width * 2 <= b.full.width:
                # the default weights at the scale they were trained at (--min-width)
                methods[f"ours (default weights, upsampled to {b.full.width} px wide)"] = \
                    net_predictor(ctx.weights, min_width=b.full.width)
        # The ablation's variants are scored where they were trained (their max disparity fits
        # that scale only: the uncertainty head's weights are shaped by max_disp / 4).
        for label, mode in (("ours, ablation budget (full loss)", "full"),
                            ("stereo-only self-supervised (2 images; Godard row), ablation budget",
                             "2-images")):
            ck = ctx.work / "ablation" / mode / "last.pt"
            if ck.is_file() and sc == b.small:
                methods[label] = net_predictor(ck)
        methods["StereoSGBM"] = sgbm_predictor(sc.max_disp)
        methods["constant (median true disparity)"] = constant_predictor(float(np.median(gts)))
        results = {}
        for name, fn in methods.items():
            results[name] = score(fn, scenes)
            m = results[name]["mean"]
            print(f"[sim {sc.name}] {name:<52} EPE {m['epe']:.3f}  Bad-2 {m['bad2']:.2f}",
                  flush=True)
            lines.append(f"| {sc.name} ({len(scenes)} scenes) | {name} | {m['epe']:.2f} | "
                         f"{m['bad0.5']:.2f} | {m['bad1']:.2f} | {m['bad2']:.2f} | {m['d1']:.2f} | "
                         f"{m['time_s']:.2f} |")
        out["scales"][sc.name] = {"scale": asdict(sc), "methods": results}
        # qualitative figure: the first test scene
        mv = scenes[0]
        vmax = float(gt_right(mv).max()) or 1.0
        row = [("center view", mv.images["center"][..., ::-1].copy()),
               ("ground truth", plotting.colorize(gt_right(mv), vmax))]
        for name, fn in methods.items():
            if not name.startswith("constant"):
                row.append((name.split(" (")[0].split(",")[0]
                            + (" (2 images)" if "Godard" in name else ""),
                            plotting.colorize(fn(mv), vmax)))
        plotting.image_grid(ctx.fig(f"sim_example_{sc.name}.png"), [row[:3], row[3:]],
                            tile_w=240)
    ctx.write_json("sim_test", out)
    ctx.table("sim", lines)
    return out


def section_middlebury(ctx) -> dict:
    from capture.datasets import load_middlebury, middlebury_scenes

    b = ctx.budget
    if ctx.weights is None:
        print("[middlebury] skipped: no default weights", flush=True)
        return {}
    dirs = middlebury_scenes(ctx.data_root) if ctx.data_root else []
    if not dirs:
        print(f"[middlebury] skipped: no Middlebury scenes under {ctx.data_root}", flush=True)
        return {}
    if b.mb_scenes:
        dirs = dirs[: b.mb_scenes]
    rng = random.Random(0)
    sgbm = sgbm_predictor(b.max_disp)
    before = net_predictor(ctx.weights)
    rows = []
    example = None
    for d in dirs:
        mv = load_middlebury(d, step=1)
        name = f"{mv.extra['dataset'].replace('middlebury', 'mb')}/{mv.extra['scene']}"
        mv = replace(mv, extra={**mv.extra, "scene": name})
        r_sgbm = score(sgbm, [mv])["mean"]
        r_before = score(before, [mv])["mean"]
        trainer = trainer_from(ctx.weights, b, b.mb_lr, b.mb_batch)
        t0 = time.perf_counter()
        losses = finetune_on(trainer, [mv], b.mb_steps, b.mb_batch, b.crop, rng)
        ft_s = time.perf_counter() - t0
        after = _trainer_predictor(trainer)
        r_after = score(after, [mv])["mean"]
        rows.append({"scene": name, "size": list(mv.size), "sgbm": r_sgbm, "before": r_before,
                     "after": r_after, "loss_first": losses[0], "loss_last": losses[-1],
                     "finetune_s": ft_s})
        print(f"[middlebury] {name:<16} SGBM {r_sgbm['epe']:.2f}  before {r_before['epe']:.2f}  "
              f"after {r_after['epe']:.2f} px EPE  ({b.mb_steps} steps, {ft_s:.0f} s)", flush=True)
        if example is None:
            g = gt_right(mv)
            vmax = float(g.max()) or 1.0
            example = [[("center view", mv.images["center"][..., ::-1].copy()),
                        ("ground truth", plotting.colorize(g, vmax)),
                        ("StereoSGBM", plotting.colorize(sgbm(mv), vmax))],
                       [("default weights", plotting.colorize(before(mv), vmax)),
                        (f"after {b.mb_steps} steps on the scene", plotting.colorize(after(mv), vmax))]]
    mean = {k: {m: float(np.mean([r[k][m] for r in rows])) for m in ("epe", "bad1", "bad2", "d1")}
            for k in ("sgbm", "before", "after")}
    out = {"steps": b.mb_steps, "batch": b.mb_batch, "lr": b.mb_lr, "crop": list(b.crop),
           "step_between_views": 1, "weights": str(ctx.weights), "scenes": rows, "mean": mean}
    ctx.write_json("middlebury", out)
    lines = ["| scene | SGBM EPE | SGBM Bad-2 % | before EPE | before Bad-2 % | after EPE | "
             "after Bad-2 % |", "|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows + [{"scene": "**mean**", **mean}]:
        lines.append(f"| {r['scene']} | {r['sgbm']['epe']:.2f} | {r['sgbm']['bad2']:.1f} | "
                     f"{r['before']['epe']:.2f} | {r['before']['bad2']:.1f} | "
                     f"{r['after']['epe']:.2f} | {r['after']['bad2']:.1f} |")
    ctx.table("middlebury", lines)
    plotting.bar_chart(ctx.fig("middlebury.png"), [r["scene"].split("/")[1] for r in rows],
                       {"StereoSGBM": [r["sgbm"]["bad2"] for r in rows],
                        "default weights": [r["before"]["bad2"] for r in rows],
                        f"after {b.mb_steps} steps": [r["after"]["bad2"] for r in rows]},
                       "Middlebury triplets: Bad-2 (%)", "Bad-2 %", size=(900, 420))
    if example:
        plotting.image_grid(ctx.fig("middlebury_example.png"), example, tile_w=240)
    return out


def _trainer_predictor(trainer: Trainer):
    def predict(mv: Multiview) -> np.ndarray:
        item = multiview_to_item(mv, ["center", "right"])
        out = trainer.predict({"center": item["images"]["center"][None],
                               "right": item["images"]["right"][None]})
        return out["right"][0][0, 0].float().cpu().numpy()
    return predict


def section_live(ctx) -> dict:
    b = ctx.budget
    if ctx.weights is None:
        print("[live] skipped: no default weights", flush=True)
        return {}
    rig = SimRig(SimConfig(width=b.full.width, height=b.full.height, focal_px=b.full.focal_px,
                           seed=LIVE_SEED,
                           relayout_every=b.live_relayout))
    frozen = net_predictor(ctx.weights)
    trainer = trainer_from(ctx.weights, b, b.mb_lr, b.live_batch)
    adapted = _trainer_predictor(trainer)
    recent: collections.deque[Multiview] = collections.deque(maxlen=8)
    rng = random.Random(0)
    log = {"step": [], "epe_adapted": [], "epe_frozen": [], "bad2_adapted": [], "bad2_frozen": [],
           "loss": []}
    t0 = time.perf_counter()
    for step in range(b.live_steps + 1):
        mv = rig.capture()
        if step % b.live_eval_every == 0 or step == b.live_steps:
            # the new scene is scored BEFORE the net trains on it (online-adaptation protocol)
            a, f = score(adapted, [mv])["mean"], score(frozen, [mv])["mean"]
            for k, v in (("step", step), ("epe_adapted", a["epe"]), ("epe_frozen", f["epe"]),
                         ("bad2_adapted", a["bad2"]), ("bad2_frozen", f["bad2"])):
                log[k].append(v)
            print(f"[live] step {step:4d}  EPE adapted {a['epe']:.3f}  frozen {f['epe']:.3f}",
                  flush=True)
        if step == b.live_steps:
            break
        recent.append(mv)
        log["loss"].append(finetune_on(trainer, list(recent), 1, b.live_batch, b.crop, rng)[0])
    out = {"seed": LIVE_SEED, "steps": b.live_steps, "batch": b.live_batch, "lr": b.mb_lr,
           "relayout_every": b.live_relayout, "eval_every": b.live_eval_every,
           "wall_s": time.perf_counter() - t0, **log}
    ctx.write_json("live", out)
    plotting.line_chart(ctx.fig("live_epe.png"),
                        {"fine-tuned online": (log["step"], log["epe_adapted"]),
                         "frozen default weights": (log["step"], log["epe_frozen"])},
                        "Live sim run: EPE on each new scene (before training on it)",
                        "fine-tuning step", "EPE px")
    n = len(log["epe_adapted"])
    half = n // 2
    lines = ["| | first half EPE px | second half EPE px | first half Bad-2 % | "
             "second half Bad-2 % |", "|---|---:|---:|---:|---:|"]
    for name, key in (("fine-tuned online", "adapted"), ("frozen default weights", "frozen")):
        e, bb = log[f"epe_{key}"], log[f"bad2_{key}"]
        lines.append(f"| {name} | {_mean(e[:half])} | {_mean(e[half:])} | {_mean(bb[:half])} | "
                     f"{_mean(bb[half:])} |")
    ctx.table("live", lines)
    return out


def _mean(xs) -> str:
    return f"{statistics.fmean(xs):.2f}" if xs else "–"


LOG_LINE = re.compile(r"step (\d+)/\d+\s+total ([\d.eE+-]+) photo ([\d.eE+-]+) unc ([\d.eE+-]+) "
                      r"mutual ([\d.eE+-]+) smooth ([\d.eE+-]+)\s+([\d.]+) samples/s")


def parse_train_log(text: str) -> dict:
    """``rigd train`` progress lines → {"step": [...], "total": [...], ...}."""
    out: dict[str, list[float]] = {k: [] for k in ("step", "total", "photo", "unc", "mutual",
                                                    "smooth", "samples_per_s")}
    for m in LOG_LINE.finditer(text):
        for k, v in zip(out, m.groups(), strict=True):
            out[k].append(float(v))
    return out


def section_curve(ctx) -> dict:
    """Training curve of the default weights: docs/results/train_small.json, refreshed from the
    ``rigd train`` logs given as ``--train-log LABEL=PATH`` (one per curriculum stage)."""
    path = ctx.out / "results" / "train_small.json"
    if ctx.train_log:
        stages = []
        for spec in ctx.train_log:
            label, _, log_path = spec.partition("=")
            stages.append({"label": label, **parse_train_log(Path(log_path).read_text())})
        ctx.write_json("train_small", {"stages": stages})
    if not path.is_file():
        print(f"[curve] skipped: no {path}", flush=True)
        return {}
    data = json.loads(path.read_text())
    stages = [st for st in data.get("stages", []) if st["step"]]
    if not stages:
        return data
    series = {}
    for st in stages:
        series[f"{st['label']}: total"] = (st["step"], st["total"])
    for st in stages:
        series[f"{st['label']}: photometric"] = (st["step"], st["photo"])
    plotting.line_chart(ctx.fig("train_curve_small.png"), series,
                        "Default weights (small): self-supervised training loss",
                        "optimizer step", "loss", size=(820, 440))
    lines = ["| stage | steps | first / last total loss | first / last photometric | samples/s |",
             "|---|---:|---:|---:|---:|"]
    for st in stages:
        lines.append(f"| {st['label']} | {int(st['step'][0])}–{int(st['step'][-1])} | "
                     f"{st['total'][0]:.3f} / {st['total'][-1]:.3f} | "
                     f"{st['photo'][0]:.3f} / {st['photo'][-1]:.3f} | "
                     f"{st['samples_per_s'][-1]:.2f} |")
    ctx.table("curve", lines)
    return data


def section_depth(ctx) -> dict:
    """The depth a user gets, beside StereoSGBM, per region, before/after adaptation:
    benchmarks/depth_results.py on fresh sim seeds (ideal and hard), the shared Middlebury
    triplets and KITTI frames."""
    from benchmarks import depth_results as dr

    if ctx.weights is None:
        print("[depth] skipped: no default weights", flush=True)
        return {}
    res = dr.run(quick=ctx.budget is QUICK, weights=ctx.weights, threads=ctx.threads)
    ctx.write_json("depth", res)
    ctx.table("depth_summary", dr.table_summary(res["results"]).splitlines())
    ctx.table("depth_proxy", dr.table_proxy(res["results"]).splitlines())
    for r in res["results"]:
        if r["set"].startswith("Middlebury"):
            ctx.table("depth_middlebury", dr.table_scenes(r).splitlines())
    return res


def section_training(ctx) -> dict:
    """The default weights' training run (benchmarks/train_default.py): loss terms, the mutual
    gate's branch fractions and the validation EPE against steps, from its log.jsonl
    (``--train-jsonl``; docs/results/train_default.json keeps a thinned copy)."""
    path = ctx.out / "results" / "train_default.json"
    if ctx.train_jsonl:
        recs: dict[int, dict] = {}
        for line in Path(ctx.train_jsonl).read_text().splitlines():
            r = json.loads(line)
            recs[r["step"]] = r  # a resumed run logs some steps twice: the later one wins
        steps = sorted(recs)
        keep = [s for s in steps if s % 10 == 0 or "val_sim" in recs[s]]
        ctx.write_json("train_default", {"records": [recs[s] for s in keep]})
    if not path.is_file():
        print(f"[training] skipped: no {path}", flush=True)
        return {}
    recs = json.loads(path.read_text())["records"]

    def smooth(key: str, n: int = 10) -> tuple[list[float], list[float]]:
        xs = [r["step"] for r in recs if key in r]
        ys = [r[key] for r in recs if key in r]
        out = [float(np.mean(ys[max(0, i - n):i + 1])) for i in range(len(ys))]
        return xs, out

    plotting.line_chart(ctx.fig("train_default_loss.png"),
                        {"photometric (SSIM)": smooth("photo"), "proxy (px)": smooth("proxy"),
                         "mutual (px)": smooth("mutual")},
                        "Default weights: loss terms (running mean of 10 logged steps)",
                        "optimizer step", "loss", size=(820, 440))
    vals = [r for r in recs if "val_sim" in r]
    if vals:
        plotting.line_chart(ctx.fig("train_default_val.png"),
                            {"sim (seed 777) EPE": ([r["step"] for r in vals],
                                                    [r["val_sim"]["epe"] for r in vals]),
                             "Middlebury EPE": ([r["step"] for r in vals],
                                                [r["val_real"]["epe"] for r in vals])},
                            "Default weights: validation EPE (px; ground truth never used in training)",
                            "optimizer step", "EPE px", size=(820, 440))
    lines = ["| steps | photometric | proxy px | mutual gate: both confident / one / none | "
             "val sim EPE | val Middlebury EPE |", "|---|---:|---:|---:|---:|---:|"]
    bounds = np.linspace(0, recs[-1]["step"], 6).astype(int)
    for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
        seg = [r for r in recs if lo < r["step"] <= hi]
        if not seg:
            continue
        v = [r for r in seg if "val_sim" in r]
        g = [np.mean([r.get(f"gate_{k}", np.nan) for r in seg]) for k in ("both", "one", "none")]
        lines.append(f"| {lo + 1}–{hi} | {np.mean([r['photo'] for r in seg]):.4f} | "
                     f"{np.mean([r.get('proxy', np.nan) for r in seg]):.3f} | "
                     f"{g[0] * 100:.0f} % / {g[1] * 100:.0f} % / {g[2] * 100:.0f} % | "
                     f"{v[-1]['val_sim']['epe']:.3f} | {v[-1]['val_real']['epe']:.3f} |"
                     if v else
                     f"| {lo + 1}–{hi} | {np.mean([r['photo'] for r in seg]):.4f} | "
                     f"{np.mean([r.get('proxy', np.nan) for r in seg]):.3f} | "
                     f"{g[0] * 100:.0f} % / {g[1] * 100:.0f} % / {g[2] * 100:.0f} % | – | – |")
    ctx.table("training", lines)
    return {"records": len(recs)}


def section_bench(ctx) -> dict:
    """Summary table of the speed benchmarks from their JSON (benchmarks/results/, written by
    each ``python -m benchmarks.bench_*``; this does not rerun them)."""
    res = ROOT / "benchmarks" / "results"

    def load(name):
        p = res / f"{name}.json"
        return json.loads(p.read_text()) if p.is_file() else None

    lines = ["| benchmark | measure | value | baseline (same run) | ratio |", "|---|---|---:|---:|---:|"]
    pipe = load("bench_pipeline")
    if pipe:
        live, bare = pipe["pipeline"], pipe["bare"]
        lines.append(f"| bench_pipeline | 3×1080p MJPG → rectify {pipe['working_size'][0]}×"
                     f"{pipe['working_size'][1]} → buffer, sets/s | {live['sets_per_s']:.1f} | "
                     f"bare read + remap {bare['sets_per_s']:.1f} | "
                     f"{live['sets_per_s'] / bare['sets_per_s']:.2f} |")
        total = live["cpu_ms_per_set"]["process total"]
        lines.append(f"| bench_pipeline | CPU ms per set (whole process) | {total:.0f} | "
                     f"bare {bare['cpu_ms_per_set']:.0f} | {total / bare['cpu_ms_per_set']:.2f} |")
        for k, v in live["cpu_ms_per_set"].items():
            if k != "process total":
                lines.append(f"| bench_pipeline | CPU ms per set: {k} | {v:.1f} | | |")
    net = load("bench_network")
    if net:
        sgbm = {r["size"]: r["forward_s"] for r in net["rows"] if r["preset"] == "sgbm"}
        for r in net["rows"]:
            if r["preset"] != "sgbm" and r["variant"] == "bf16+cl3d":
                def num(x, spec: str) -> str:  # a skipped measurement is "" in the JSON
                    return format(x, spec) if isinstance(x, int | float) else "–"

                lines.append(f"| bench_network | {r['preset']} {r['size']} forward / train step s "
                             f"(bf16) | {num(r['forward_s'], '.2f')} / {num(r['step_s'], '.2f')} "
                             f"| SGBM {sgbm.get(r['size'], float('nan')):.2f} | "
                             f"{num(r['fwd/sgbm'], '.1f')} / {num(r['step/sgbm'], '.1f')} |")
    ll = load("bench_live_loop")
    if ll:
        rows = {r["run"].split(" ")[0]: r for r in ll["rows"]}
        iso, lv = rows.get("isolated"), rows.get("live")
        if iso and lv:
            lines.append(f"| bench_live_loop | fine-tuning steps/s (batch {lv['batch']}, crop "
                         f"{lv['crop']}) | {lv['steps/s']:.3f} | isolated {iso['steps/s']:.3f} | "
                         f"{lv['ratio vs isolated']:.2f} |")
            lines.append(f"| bench_live_loop | inference s / grab→Rerun log s / capture fps | "
                         f"{iso['inference s']:.2f} / {lv['grab→log median s']:.2f} / "
                         f"{float(lv['capture fps']):.1f} | | |")
    rect = load("bench_rectify")
    if rect:
        lines.append(f"| bench_rectify | rectify stage / bare remap (3×1080p) | "
                     f"{rect['rows'][1]['median ms']:.1f} ms | {rect['rows'][0]['median ms']:.1f} ms "
                     f"| {rect['stage_over_bare']:.2f} |")
    ctx.table("bench", lines)
    return {}


def section_faults(ctx) -> dict:
    """The fault run's rows (benchmarks/results/fault_run.json, written by
    ``python -m benchmarks.fault_run``; this does not rerun it)."""
    p = ROOT / "benchmarks" / "results" / "fault_run.json"
    if not p.is_file():
        return {}
    doc = json.loads(p.read_text())
    lines = ["| phase | runs | measured | expected | held |", "|---|---:|---|---|---|"]
    for r in doc["rows"]:
        lines.append(f"| {r['phase']} | {r['runs']} | {r['measured']} | {r['expected']} | "
                     f"{'yes' if r['ok'] else '**no**'} |")
    ctx.table("faults", lines)
    return {"rows": len(doc["rows"])}


# ---------------------------------------------------------------------------- plumbing

class Context:
    def __init__(self, args, budget: Budget):
        self.budget = budget
        self.work = Path(args.work)
        self.out = Path(args.out)
        self.threads = args.threads
        self.train_log = args.train_log
        self.train_jsonl = args.train_jsonl
        self.data_root = Path(args.data_root) if args.data_root else None
        w = Path(args.weights) if args.weights else DEFAULT_WEIGHTS
        self.weights = w if w.is_file() else None
        self.work.mkdir(parents=True, exist_ok=True)
        self._tables: dict[str, list[str]] = {}
        self._test: dict[str, list[Multiview]] = {}
        self.train_data = Path(args.train_data) if args.train_data else None
        self.need_train = "ablation" in args.sections
        if self.train_data is None and self.need_train:
            if not budget.train_scenes:
                raise DataError("make_results: expected --train-data DIR (sim training scenes, "
                                "e.g. from `rigd capture --rig benchmarks/rigs/sim-train.yaml`)")
            self.train_data = self.work / "train"
            sc = budget.small
            record_sim_scenes(self.train_data, 1, budget.train_scenes, sc.width, sc.height,
                              sc.focal_px)

    def test_scenes(self, sc: Scale) -> list[Multiview]:
        """The held-out sim scenes at scale ``sc`` (recorded into WORK on first use)."""
        if sc.name not in self._test:
            paths = record_sim_scenes(self.work / f"test-{TEST_SEED}-{sc.name}", TEST_SEED,
                                      sc.scenes, sc.width, sc.height, sc.focal_px)
            self._test[sc.name] = [read_scene(p) for p in paths]
        return self._test[sc.name]

    def write_json(self, name: str, data: dict) -> Path:
        p = self.out / "results" / f"{name}.json"
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(data, indent=1, default=_json_default, allow_nan=True))
        return p

    def fig(self, name: str) -> Path:
        return self.out / "figures" / name

    def table(self, name: str, lines: list[str]) -> None:
        self._tables[name] = lines

    def fill_results_md(self) -> None:
        """Replace each ``<!-- table:NAME -->`` … ``<!-- /table:NAME -->`` block's body."""
        md = self.out / "RESULTS.md"
        if not md.is_file() or not self._tables:
            return
        text = md.read_text()
        for name, lines in self._tables.items():
            pat = re.compile(rf"(<!-- table:{name} -->\n).*?(<!-- /table:{name} -->)", re.S)
            text = pat.sub(lambda m, lines=lines: m.group(1) + "\n".join(lines) + "\n" + m.group(2),
                           text)
        md.write_text(text)


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _default_data_root() -> str | None:
    import os

    env = os.environ.get("RIGD_DATA")
    if env:
        return env
    p = ROOT.parent / "shared" / "data"
    return str(p) if p.is_dir() else None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes and budgets (smoke test)")
    ap.add_argument("--only", default=",".join(SECTIONS), help=f"comma list of {SECTIONS}")
    ap.add_argument("--train-data", default=None, help="sim training scenes (ablation)")
    ap.add_argument("--data-root", default=_default_data_root(),
                    help="shared data root with middlebury2001/2003 (default ../shared/data)")
    ap.add_argument("--weights", default=None, help="default weights (online/weights/small.pt)")
    ap.add_argument("--work", default="/tmp/rigd-results", help="cache: test scenes, checkpoints")
    ap.add_argument("--out", default=str(ROOT / "docs"), help="folder with RESULTS.md")
    ap.add_argument("--train-log", action="append", default=None, metavar="LABEL=PATH",
                    help="rigd train log of a default-weights stage (repeatable, in order)")
    ap.add_argument("--train-jsonl", default=None, metavar="PATH",
                    help="log.jsonl of benchmarks.train_default (the training section)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    keep_freed_memory()  # the steps' freed memory stays for the next (rig/malloc.py)
    args.sections = [s.strip() for s in args.only.split(",") if s.strip()]
    bad = [s for s in args.sections if s not in SECTIONS]
    if bad:
        ap.error(f"--only: expected names from {SECTIONS}, got {bad}")
    torch.set_num_threads(max(1, args.threads))
    torch.manual_seed(args.seed)
    budget = QUICK if args.quick else FULL
    ctx = Context(args, budget)
    summary = {"budget": asdict(budget), "sections": {}}
    t0 = time.perf_counter()
    for name in SECTIONS:  # fixed order: sim uses the ablation's checkpoints
        if name in args.sections:
            ts = time.perf_counter()
            globals()[f"section_{name}"](ctx)
            summary["sections"][name] = round(time.perf_counter() - ts, 1)
    ctx.fill_results_md()
    print(f"done in {time.perf_counter() - t0:.0f} s: {summary['sections']}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

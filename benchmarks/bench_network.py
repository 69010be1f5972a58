"""Stereo network speed on this machine: forward and training step of both presets, beside
OpenCV StereoSGBM on the same images (the baseline every ratio is against, same run).

- forward: one center–right pair, eval mode, no grad (what inference costs);
- step: one three-view sample (center–right and center–left pairs, B = 1) through the full
  multiscopic loss with the full-resolution level and the proxy term (the proxy itself is
  computed once per scene, not per step), backward and Adam. Three kinds for the small
  preset (``STEP_KINDS``): a training step (BatchNorm on the batch's statistics), the
  daemon's fine-tuning step (BatchNorm on its running statistics: what one ``rigd finetune``
  step costs) and a fine-tuning step of the refinement stages alone; the coarse part alone
  (no refinement) is a row of its own;
- forward, guided: the multiscopic proxy of the views (two SGBM runs) and the forward with it
  as the hint (online/guide.py) — what ``rigd infer`` and ``rigd eval`` cost with the default
  weights;
- variants: fp32 (NCDHW), fp32 + channels_last_3d, bf16 autocast + channels_last_3d (the
  default on CPU; the disparity regression stays fp32);
- accuracy of bf16: the small preset is trained briefly on sim scenes in fp32, then the same
  weights predict in fp32 and in bf16; both EPEs against ground truth are reported.

Sizes 256×512 and 384×1248 (KITTI-like). The paper preset is slow on CPU (DESIGN: 7.1 s
forward, 30 s forward+backward per pair in the authors' code): it runs at 256×512 only, once,
unless ``--paper-large``; ``--quick`` keeps one repeat, the small preset's bf16 variant and the
paper preset's forward.

Per CPU class (oneDNN picks its kernels by ISA; ``ONEDNN_MAX_CPU_ISA`` makes this machine run
another class's): the table's notes and JSON give the CPU model, the ISA oneDNN dispatches, and
the precision path the numerics guard (online/numerics.py) chose for training here; ``--quick``
keeps bf16 and fp32 rows of the training and fine-tuning steps, whose ratio is the figure per
class in docs/RESULTS.md §1.

    python -m benchmarks.bench_network [--quick] [--repeat N] [--threads 2] [--paper-large]
    ONEDNN_MAX_CPU_ISA=AVX512_CORE_BF16 python -m benchmarks.bench_network --quick \
        --size 256x512 --out bench_network_avx512_core_bf16
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace

import numpy as np
import torch

from benchmarks.common import report
from online import native, numerics
from online.guide import scene_guides
from online.metrics import disparity_metrics
from online.multiscopic import LossConfig
from online.network import MultiscopicNet, NetPreset, count_parameters, get_preset, match
from online.proxy import multiscopic_proxy
from online.sgbm import sgbm_disparity
from online.trainer import TrainConfig, Trainer
from rig.malloc import keep_freed_memory

SIZES = ((256, 512), (384, 1248))
VARIANTS = {  # name → (channels_last_3d, bf16 autocast)
    "fp32": (False, False),
    "fp32+cl3d": (True, False),
    "bf16+cl3d": (True, True),
}


def time_it(fn, repeat: int, warmup: int = 1) -> dict[str, float]:
    """Min wall and min process-CPU seconds of ``repeat`` calls after ``warmup`` calls. On a
    shared CPU the CPU time (threads × busy time) is the steadier of the two."""
    for _ in range(warmup):
        fn()
    walls, cpus = [], []
    for _ in range(repeat):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    return {"min_s": min(walls), "cpu_s": min(cpus), "n": repeat}


def _scene(h: int, w: int):
    from capture.sim import SimConfig, SimRig

    return SimRig(SimConfig(width=w, height=h, focal_px=0.875 * w, seed=3, supersample=1)).render()


def _tensors(mv) -> dict[str, torch.Tensor]:
    return {v: torch.from_numpy(im).permute(2, 0, 1).float().div(255).contiguous()[None]
            for v, im in mv.images.items()}


# the small preset's coarse part alone (1/4-resolution regression, bilinear ×4, deconvs): the
# network before the refinement stages, to show what they cost
SMALL_COARSE = replace(get_preset("small"), name="small", refine=(), hourglass_up="deconv")


def _trainer(preset: str | NetPreset, cl: bool, bf16: bool, **train) -> Trainer:
    torch.manual_seed(0)
    net = MultiscopicNet(preset, channels_last=cl)
    name = preset if isinstance(preset, str) else preset.name
    # the step of late training and of fine-tuning: full resolution in the loss pyramid and
    # the proxy term on (the most a step costs)
    loss = LossConfig(full_res_from_step=0, w_proxy=0.2)
    return Trainer(TrainConfig(preset=name, cpu_bf16=bf16, loss=loss, **train), net=net,
                   device="cpu")


# what the training steps of each row update: training from scratch (BatchNorm on the batch's
# statistics), the daemon's fine-tuning step (`rigd finetune`: BatchNorm on its running
# statistics, rig/app/config.py), and a fine-tuning step of the refinement stages alone
STEP_KINDS = {"train": {}, "fine-tune": {"freeze_bn": True},
              "fine-tune, refinement only": {"freeze_bn": True, "trainable": "refine"}}


def bench_net(preset: str | NetPreset, variant: str, mv, repeat: int, step: bool,
              warmup: int = 1, step_kind: str = "train") -> dict:
    cl, bf16 = VARIANTS[variant]
    tr = _trainer(preset, cl, bf16, **STEP_KINDS[step_kind])
    images = _tensors(mv)
    proxy, keep = multiscopic_proxy(mv.images, {"left": 1.0, "right": 1.0})
    batch = {"images": images, "scales": {"left": torch.ones(1), "right": torch.ones(1)},
             "proxy": torch.from_numpy(proxy)[None, None],
             "proxy_keep": torch.from_numpy(keep)[None, None]}

    def fwd():
        tr.predict({"center": images["center"], "right": images["right"]})

    def fwd_guided():  # what `rigd infer` pays: the proxy (two SGBM runs), then the net
        g = scene_guides(mv.images, {"left": 1.0, "right": 1.0})
        tr.predict({"center": images["center"], "right": images["right"]},
                   {"right": g["right"]})

    out = {"forward": time_it(fwd, repeat, warmup=warmup)}
    if tr.guided:
        out["forward_guided"] = time_it(fwd_guided, repeat, warmup=warmup)
    if step:
        out["step"] = time_it(lambda: tr.step(batch), repeat, warmup=warmup)
    out["params"] = count_parameters(tr.net)
    return out


def precision_ab(mv, kind: str, rounds: int) -> dict[str, float]:
    """The small preset's ``kind`` step (STEP_KINDS) in bf16 and in fp32 (both channels_last),
    alternating in one process for ``rounds`` rounds after a warm-up of each: min wall seconds of
    each, and their ratio. Alternating keeps a load that drifts over the run out of the ratio."""
    trainers = {v: _trainer("small", *VARIANTS[v], **STEP_KINDS[kind])
                for v in ("bf16+cl3d", "fp32+cl3d")}
    images = _tensors(mv)
    proxy, keep = multiscopic_proxy(mv.images, {"left": 1.0, "right": 1.0})
    batch = {"images": images, "scales": {"left": torch.ones(1), "right": torch.ones(1)},
             "proxy": torch.from_numpy(proxy)[None, None],
             "proxy_keep": torch.from_numpy(keep)[None, None]}
    times: dict[str, list[float]] = {v: [] for v in trainers}
    for i in range(rounds + 1):
        for v, tr in trainers.items():
            t0 = time.perf_counter()
            tr.step(batch)
            if i:
                times[v].append(time.perf_counter() - t0)
    b, f = min(times["bf16+cl3d"]), min(times["fp32+cl3d"])
    return {"bf16_s": b, "fp32_s": f, "ratio": b / f, "rounds": rounds}


def bf16_accuracy(steps: int) -> dict:
    """Train small briefly (fp32) on sim scenes, then EPE of the same weights in fp32 vs bf16."""
    from capture.sim import SimConfig, SimRig
    from online.data import SceneDataset, collate

    torch.manual_seed(0)
    scenes = [SimRig(SimConfig(width=256, height=128, focal_px=224.0, seed=s,
                               supersample=1)).render() for s in range(4)]
    batch = collate([SceneDataset(scenes=scenes)[i] for i in range(4)])
    gt = batch.pop("disparity")
    batch.pop("occlusion", None)
    tr = Trainer(TrainConfig(max_disp=32, lr=1e-3, cpu_bf16=False), device="cpu")
    for _ in range(steps):
        tr.step(batch)
    res = {}
    for name, bf in (("fp32", False), ("bf16", True)):
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf):
            tr.net.eval()
            d, _ = match(tr.net, batch["images"]["center"], batch["images"]["right"], "right")
        res[name] = float(np.mean([disparity_metrics(d[i, 0].float(), gt[i, 0])["epe"]
                                   for i in range(4)]))
        res[f"pred_{name}"] = d.float()
    res["mean_abs_diff_px"] = float((res.pop("pred_fp32") - res.pop("pred_bf16")).abs().mean())
    res["train_steps"] = steps
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--threads", type=int, default=2,
                    help="torch threads (use 1 while other jobs share the CPU: 2 spin-waiting "
                         "OpenMP threads on a busy 2-core machine run many times slower)")
    ap.add_argument("--paper-large", action="store_true", help="also the paper preset at 384×1248")
    ap.add_argument("--size", action="append", default=None,
                    help="HxW to run (repeatable; default 256x512 and 384x1248)")
    ap.add_argument("--out", default="bench_network",
                    help="result name: benchmarks/results/<out>.json (one per CPU class)")
    ap.add_argument("--ab-only", action="store_true",
                    help="only SGBM and the bf16/fp32 A/B of the train and fine-tune steps (for a "
                         "CPU class whose emulated bf16 takes minutes a step)")
    ap.add_argument("--repeat", type=int, help="timed calls per row (min taken; default 1 with "
                    "--quick, else 3): one call's time varies by ±30 %% on this shared CPU")
    args = ap.parse_args()
    kept = keep_freed_memory()  # the steps' freed memory stays for the next (rig/malloc.py)
    torch.set_num_threads(args.threads)
    repeat = args.repeat or (1 if args.quick else 3)
    rows, notes = [], []
    load0 = os.getloadavg()[0]
    sizes = [tuple(int(x) for x in s.split("x")) for s in args.size] if args.size else SIZES
    plan = numerics.cpu_bf16_plan("small")
    cpu = {"cpu_model": numerics.cpu_model(), "onednn_isa": numerics.onednn_isa(),
           "onednn_max_cpu_isa": os.environ.get("ONEDNN_MAX_CPU_ISA", ""),
           "aten_cpu_capability": os.environ.get("ATEN_CPU_CAPABILITY", ""),
           "guard_precision": "bf16" if plan.bf16 else "fp32",
           "guard_nchw_dilated": plan.nchw_dilated, "guard_reason": plan.reason,
           "torch": torch.__version__}
    notes.append(f"CPU {cpu['cpu_model']}, oneDNN ISA {cpu['onednn_isa']}"
                 + (f" (capped by ONEDNN_MAX_CPU_ISA={cpu['onednn_max_cpu_isa']})"
                    if cpu["onednn_max_cpu_isa"] not in ("", "DEFAULT") else "")
                 + f"; the guard trains in {cpu['guard_precision']}"
                 + (" with the dilated convs on NCHW" if plan.nchw_dilated else "")
                 + f": {plan.reason}")
    for h, w in sizes:
        mv = _scene(h, w)
        c, r = mv.images["center"], mv.images["right"]
        sg = time_it(lambda c=c, r=r: sgbm_disparity(c, r, 64), repeat, warmup=1)
        base = sg["min_s"]
        rows.append(["sgbm", f"{h}x{w}", "opencv", base, sg["cpu_s"], "", "", 1.0, "", ""])
        small_variants = ["fp32+cl3d", "bf16+cl3d"] if args.quick else list(VARIANTS)
        runs = [("small", v, "small", "train") for v in small_variants]
        runs += [(f"small, {k} step", v, "small", k) for k in list(STEP_KINDS)[1:2]
                 for v in ("fp32+cl3d", "bf16+cl3d")]
        runs += [(f"small, {k} step", "bf16+cl3d", "small", k) for k in list(STEP_KINDS)[2:]]
        runs.append(("small (coarse part only)", "bf16+cl3d", SMALL_COARSE, "train"))
        if args.ab_only:
            runs = []
        for label, variant, preset, kind in runs:
            res = bench_net(preset, variant, mv, repeat, step=True, step_kind=kind)
            rows.append([label, f"{h}x{w}", variant, res["forward"]["min_s"],
                         res["forward"]["cpu_s"], res["step"]["min_s"], res["step"]["cpu_s"],
                         res["forward"]["min_s"] / base, res["step"]["min_s"] / base,
                         res["params"]])
            if "forward_guided" in res and kind == "train":
                fg = res["forward_guided"]
                rows.append([f"{label}, guided (+ the proxy per frame)", f"{h}x{w}", variant,
                             fg["min_s"], fg["cpu_s"], "", "", fg["min_s"] / base, "",
                             res["params"]])
        for kind in list(STEP_KINDS)[:2]:
            ab = precision_ab(mv, kind, repeat if args.ab_only else max(3, repeat))
            cpu[f"{kind}_ab_{h}x{w}"] = ab
            notes.append(f"{h}x{w} {kind} step, bf16 and fp32 alternating ({ab['rounds']} "
                         f"rounds, min): bf16 {ab['bf16_s']:.3f} s, fp32 {ab['fp32_s']:.3f} s, "
                         f"ratio {ab['ratio']:.2f}")
        if ((h, w) == SIZES[0] or args.paper_large) and not args.size and not args.ab_only:
            paper_variants = ["bf16+cl3d"] if args.quick else ["fp32", "bf16+cl3d"]
            for variant in paper_variants:
                res = bench_net("paper", variant, mv, 1, step=not args.quick, warmup=0)
                st = res.get("step", {}).get("min_s", "")
                st_cpu = res.get("step", {}).get("cpu_s", "")
                rows.append(["paper", f"{h}x{w}", variant, res["forward"]["min_s"],
                             res["forward"]["cpu_s"], st, st_cpu, res["forward"]["min_s"] / base,
                             st / base if st != "" else "", res["params"]])
            if args.quick:
                notes.append("paper preset: training step skipped (--quick)")
        else:
            notes.append(f"paper preset at {h}x{w} skipped (slow on CPU; --paper-large runs it)")
    acc = {"fp32": float("nan"), "bf16": float("nan"), "mean_abs_diff_px": float("nan"),
           "train_steps": 0} if args.ab_only else bf16_accuracy(10 if args.quick else 40)
    notes.append(f"bf16 accuracy (small, {acc['train_steps']} fp32 steps on 128x256 sim): EPE fp32 "
                 f"{acc['fp32']:.3f} px, bf16 {acc['bf16']:.3f} px, mean |diff| "
                 f"{acc['mean_abs_diff_px']:.3f} px")
    built = native.kernel("rigd_photometric") is not None
    paths = "built" if built else "not built, PyTorch path"
    notes.append(f"native CPU kernels (online/native): {paths}; malloc thresholds "
                 f"{'raised (rig/malloc.py)' if kept else 'glibc defaults'}")
    notes.append(f"load average at start {load0:.2f}, end {os.getloadavg()[0]:.2f} "
                 f"(the CPU is shared: times are min over repeats)")
    report(args.out,
           ["preset", "size", "variant", "forward_s", "fwd_cpu_s", "step_s", "step_cpu_s",
            "fwd/sgbm", "step/sgbm", "params"],
           rows, extra={"notes": notes, "bf16_accuracy": acc, "threads": args.threads,
                        "repeat": repeat, "native_kernels": built, "malloc_kept": kept,
                        "cpu": cpu,
                        "time": time.strftime("%H:%M:%S")})
    for n in notes:
        print(n)


if __name__ == "__main__":
    main()

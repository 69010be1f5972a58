"""``rigd eval``: disparity metrics of a checkpoint, of StereoSGBM or of the no-network
multiscopic baseline (``--method proxy``, online/baseline.py) on scenes with ground truth.

The center–reference pair (center–right when there is a right view) is matched at full
resolution, as the paper evaluates; metrics per scene, then the per-scene mean. Table on
stdout, JSON to ``--json``.

The implementation: :mod:`rig.app.commands.eval` holds the parser, so that
``rigd eval --help`` imports no torch.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np
import torch

from online.baseline import proxy_baseline
from online.checkpoint import load_network, resolve_checkpoint
from online.consistency import REVERSED, checked_match, net_matcher
from online.data import SceneDataset
from online.guide import scene_guides
from online.metrics import METRIC_NAMES, disparity_metrics, mean_metrics
from online.network import match_many
from online.sgbm import sgbm_disparity
from online.trainer import resolve_device
from rig.app.commands.args import apply_threads
from rig.app.scenes import good_scenes
from rig.errors import DataError
from rig.paths import check_output_file
from rig.views import reference_view

log = logging.getLogger("rigd.app.commands.eval")



def _to_rgb_u8(t: torch.Tensor) -> np.ndarray:
    return (t.permute(1, 2, 0).numpy() * 255.0 + 0.5).clip(0, 255).astype(np.uint8)


def format_table(rows: list[tuple[str, dict]], mean: dict) -> str:
    occ = any("epe_occ" in m for _, m in rows)
    cols = list(METRIC_NAMES) + ([f"{k}_occ" for k in METRIC_NAMES] if occ else [])
    width = max([len("mean")] + [len(n) for n, _ in rows])
    head = f"{'scene':<{width}}  " + "  ".join(f"{c:>9}" for c in cols) + f"  {'s':>6}"
    lines = [head, "-" * len(head)]
    for name, m in rows + [("mean", mean)]:
        vals = "  ".join(f"{m.get(c, float('nan')):9.3f}" for c in cols)
        lines.append(f"{name:<{width}}  {vals}  {m.get('time_s', float('nan')):6.2f}")
    return "\n".join(lines)


def run(args) -> int:
    apply_threads(args)
    method = args.method if args.method in ("sgbm", "proxy") else "net"
    if args.json:
        check_output_file(args.json, "--json")  # before the evaluation, not after it
    scenes, bad = good_scenes(args.data)  # bad ones skipped with a counted warning
    ds = SceneDataset(scenes)
    net, ckpt, device = None, None, resolve_device(args.device)
    if method == "net":
        ckpt = resolve_checkpoint(args.checkpoint)
        net = load_network(ckpt, device, max_disp=args.max_disp)
    max_disp = args.max_disp or (net.preset.max_disp if net is not None else 64)
    rows: list[tuple[str, dict]] = []
    for i in range(len(ds)):
        name = Path(ds.scene_name(i)).name
        try:
            item = ds[i]
        except DataError as e:  # one bad scene costs that scene, not the evaluation
            bad += 1
            log.warning("skipping bad scene %d: %s", bad, e)
            continue
        if "disparity" not in item or not (item["disparity"] > 0).any():
            print(f"skipping {name}: no ground truth")
            continue
        side = reference_view(item["images"])
        c, s = item["images"]["center"], item["images"][side]
        t0 = time.perf_counter()
        if method == "sgbm" and c.shape[-1] <= max_disp:
            raise DataError(f"scene {name}: {c.shape[-1]} px wide, StereoSGBM needs images wider "
                            f"than its max disparity {max_disp}; pass a smaller --max-disp")
        if method == "sgbm":
            pred = sgbm_disparity(_to_rgb_u8(c), _to_rgb_u8(s), max_disp)
        elif method == "proxy":  # reference px → the pair's own px, as the ground truth below
            views = {v: _to_rgb_u8(x) for v, x in item["images"].items()
                     if v in ("left", "center", "right")}
            ref, _ = proxy_baseline(views, {v: float(item["scales"].get(v, 1.0)) for v in views
                                            if v != "center"}, max_disp)
            pred = ref * float(item["scales"].get(side, 1.0))
        else:
            guides = None
            if args.guide and net.guided:  # the scene's own proxy as the hint (guide.py)
                views = {v: _to_rgb_u8(x) for v, x in item["images"].items()
                         if v in ("left", "center", "right")}
                guides = {v: g.to(device) for v, g in scene_guides(
                    views, {v: float(item["scales"].get(v, 1.0)) for v in views
                            if v != "center"}).items() if v == side}
            pair = (c[None].to(device), {side: s[None].to(device)})
            with torch.no_grad():
                # unguided: what `rigd infer --no-guide` writes (rows of a rig only: the check
                # mirrors along the row)
                if guides is None and args.lr_check > 0 and side in REVERSED:
                    d, _, _ = checked_match(net_matcher(net, args.min_width), *pair, args.lr_check)
                else:
                    d, _ = match_many(net, *pair, guides, min_width=args.min_width)[side]
            pred = d[0, 0].float().cpu().numpy()
        dt = time.perf_counter() - t0
        gt = item["disparity"][0].numpy() * item["scales"].get(side, 1.0)  # own-pair px
        occ = item.get("occlusion", {}).get(side)
        m = disparity_metrics(pred, gt, occluded=None if occ is None else occ[0].numpy())
        m["time_s"] = dt
        rows.append((name, m))
    if not rows:
        raise DataError(f"--data {args.data}: expected scenes with ground truth (disparity.png), "
                        f"found none{f' readable ({bad} bad)' if bad else ''}; evaluate on sim or "
                        "data-set scenes")
    mean = mean_metrics([m for _, m in rows])
    mean["time_s"] = float(np.mean([m["time_s"] for _, m in rows]))
    guided = method == "net" and args.guide and net.guided
    checked = method == "net" and not guided and args.lr_check > 0
    print(f"method {method}" + (" guided by the multiscopic SGBM proxy" if guided else "")
          + (f" with its own left–right check ({args.lr_check:g} px)" if checked else "")
          + (" (multiscopic SGBM proxy + background fill, no network)"
             if method == "proxy" else "")
          + (f"  checkpoint {ckpt}" if ckpt else "") + f"  max disp {max_disp}")
    print(format_table(rows, mean))
    if bad:
        print(f"{len(rows)} scene(s) evaluated, {bad} bad scene(s) skipped (see the warnings)")
    if args.json:
        out = {"method": method, "checkpoint": str(ckpt) if ckpt else None, "max_disp": max_disp,
               "guided": guided, "lr_check_px": args.lr_check if checked else 0.0,
               "scenes": [{"scene": n, **m} for n, m in rows], "mean": mean, "bad_scenes": bad}
        try:
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).write_text(json.dumps(out, indent=2, allow_nan=True))
        except OSError as e:
            raise DataError(f"--json {args.json!r}: cannot write it ({e.strerror or e}); the table "
                            "above holds the results") from None
        print(f"wrote {args.json}")
    return 0

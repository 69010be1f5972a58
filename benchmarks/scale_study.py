"""At which image scale does a set of weights match best? A sim-only study (exact ground truth,
no real image read) behind ``online.network.match_auto``'s constants (docs/RESULTS.md §0e).

Sim scenes (640×480: the ideal sim, its wide-range and its hard parts, validation seeds no
training run draws) are area-downscaled ×1/2 and ×1/4, which shrinks their disparities, and
matched center→right after a ×1 / ×2 / ×4 upsample (``online.network``'s ``_upscaled``).
Printed per (part, downscale, upsample): unguided EPE / Bad-2 at the input's scale, the 99.5th
percentile of the estimate (what ``match_auto`` reads) and ``match_auto``'s own choice. With
``--half-fusion`` also the ×1 estimate fused per pixel by σ with a ×1/2 one.

    python -m benchmarks.scale_study --scenes 5 --out benchmarks/results/scale_study.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from benchmarks import train_default
from online.checkpoint import DEFAULT_WEIGHTS, load_network
from online.metrics import disparity_metrics
from online.network import _upscaled, match_auto, match_many

PARTS = {"ideal": ({}, False, 777), "wide": (train_default.WIDE_SIM, False, 778),
         "hard": ({}, True, 779)}


def _t(img: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).float().div(255)[None]


def _match(net, c: np.ndarray, r: np.ndarray, f: int) -> tuple[torch.Tensor, torch.Tensor]:
    with torch.no_grad():
        out = (match_many(net, _t(c), {"right": _t(r)}) if f == 1
               else _upscaled(net, _t(c), {"right": _t(r)}, None, f))
    return out["right"]


def study(net, n: int, half_fusion: bool) -> list[dict]:
    rows = []
    for part, (kw, hard, seed) in PARTS.items():
        scenes = train_default._render_sim(n=n, width=640, height=480, focal=560.0, seed=seed,
                                           hard=hard, **kw)
        for down in (1, 2, 4):
            views = []
            for s in scenes:
                w, h = 640 // down, 480 // down
                c, r = (cv2.resize(s.images[v], (w, h), interpolation=cv2.INTER_AREA)
                        for v in ("center", "right"))
                gt = cv2.resize(s.extra["gt"], (w, h), interpolation=cv2.INTER_NEAREST) / down
                views.append((c, r, gt))
            with torch.no_grad():
                chosen = [match_auto(net, _t(c), {"right": _t(r)})[1] for c, r, _ in views]
            for f in (1, 2, 4):
                if f > 2 * down:
                    continue
                m, q = [], []
                for c, r, gt in views:
                    d = _match(net, c, r, f)[0][0, 0].numpy()
                    m.append(disparity_metrics(d, gt))
                    q.append(float(np.percentile(d, 99.5)))
                rows.append({"part": part, "down": down, "up": f,
                             "epe": float(np.mean([x["epe"] for x in m])),
                             "bad2": float(np.mean([x["bad2"] for x in m])),
                             "p995_px": float(np.mean(q)),
                             "match_auto_up": float(np.mean(chosen))})
                print(json.dumps(rows[-1]), flush=True)
            if half_fusion and down == 1:
                m = []
                for c, r, gt in views:
                    d1, s1 = _match(net, c, r, 1)
                    ch, rh = (cv2.resize(x, (320, 240), interpolation=cv2.INTER_AREA) for x in (c, r))
                    d2, s2 = _match(net, ch, rh, 1)
                    d2 = F.interpolate(d2, size=gt.shape, mode="bilinear", align_corners=False) * 2
                    s2 = F.interpolate(s2, size=gt.shape, mode="bilinear", align_corners=False)
                    fused = torch.where(s2 + np.log(2) < s1, d2, d1)
                    m.append(disparity_metrics(fused[0, 0].numpy(), gt))
                rows.append({"part": part, "down": 1, "up": "x1 with x1/2 by sigma",
                             "epe": float(np.mean([x["epe"] for x in m])),
                             "bad2": float(np.mean([x["bad2"] for x in m]))})
                print(json.dumps(rows[-1]), flush=True)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", default=str(DEFAULT_WEIGHTS))
    ap.add_argument("--scenes", type=int, default=5, help="scenes per sim part")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--half-fusion", action="store_true")
    ap.add_argument("--out", default=None, help="JSON file for the rows")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    net = load_network(Path(args.weights), "cpu")
    rows = study(net, args.scenes, args.half_fusion)
    print(f"{'part':6} {'down':>4} {'up':>22} {'EPE px':>7} {'Bad-2 %':>8} {'p99.5 px':>9} {'auto':>5}")
    for r in rows:
        print(f"{r['part']:6} {r['down']:>4} {str(r['up']):>22} {r['epe']:7.3f} {r['bad2']:8.2f} "
              f"{r.get('p995_px', float('nan')):9.1f} {r.get('match_auto_up', float('nan')):5.1f}")
    if args.out:
        Path(args.out).write_text(json.dumps({"weights": args.weights, "rows": rows}, indent=1))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

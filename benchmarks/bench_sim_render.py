"""Sim rig render time: ideal three-view scene (colour + exact GT + occlusion) and raw scene.

Baselines measured in the same run: one bare cv2.remap of each of the three output frames
(float maps; the cost of merely resampling the frames once) and one full-frame
cv2.warpPerspective of a texture (the primitive each surface costs). Ratios are against the
three-frame remap. OpenCV runs on one thread by default (the target is "well under 1 s on one
core"); ``--threads 0`` leaves OpenCV's default.

    python -m benchmarks.bench_sim_render [--quick] [--size 640x480] [--threads 1]
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from benchmarks.common import report, time_it
from capture.sim import SimConfig, SimRig, render_view
from capture.sim.render import plane_to_pixel
from capture.sim.truth import center_depth, occlusion_mask


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="few repeats")
    ap.add_argument("--size", default="640x480", help="ideal WxH")
    ap.add_argument("--threads", type=int, default=1, help="cv2.setNumThreads (0 = default)")
    a = ap.parse_args(argv)
    if a.threads > 0:
        cv2.setNumThreads(a.threads)
    w, h = (int(x) for x in a.size.split("x"))
    reps = 3 if a.quick else 15
    cfg = SimConfig(width=w, height=h, seed=1)
    rig = SimRig(cfg)
    planes = rig.layout.planes_at(0.0)
    mv = rig.render()
    frames = [mv.images[v] for v in mv.views]

    us, vs = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    mapx, mapy = us + 0.37, vs + 0.21
    remap3 = time_it(lambda: [cv2.remap(f, mapx, mapy, cv2.INTER_LINEAR) for f in frames], reps * 3)
    # the background plane through the center camera at output size: one real texture warp
    back = planes[0]
    ht, wt = back.texture.shape[:2]
    sx, sy = back.size_m[0] / wt, back.size_m[1] / ht
    c = rig.ideal_cameras["center"]
    Hm = plane_to_pixel(c.K, c.R, c.t, back) @ np.array([[sx, 0, sx / 2], [0, sy, sy / 2], [0, 0, 1]])
    warp1 = time_it(lambda: cv2.warpPerspective(back.texture, Hm, (w, h), flags=cv2.INTER_LINEAR),
                    reps * 3)

    ideal = time_it(lambda: rig.render(output="ideal"), reps)
    colour = time_it(lambda: [render_view(c, planes, cfg.supersample, backdrop=True)
                              for c in rig.ideal_cameras.values()], reps)
    center = rig.ideal_cameras["center"]

    def truth():
        invd, ids = center_depth(center, planes)
        for v, cam in rig.ideal_cameras.items():
            if v != "center":
                occlusion_mask(center, cam, planes, invd, ids, backdrop=True)

    gt = time_it(truth, reps)
    raw_first = time_it(lambda: SimRig(cfg).render(output="raw"), 1, warmup=0)
    raw = time_it(lambda: rig.render(output="raw"), reps)
    scene = time_it(rig.new_scene, max(2, reps // 3), warmup=0)
    # live: per-capture times across layout switches (next layout built ahead, one texture
    # per capture), so the worst frame is what a live consumer sees
    live_rig = SimRig(SimConfig(width=w, height=h, seed=2, relayout_every=10))
    live = []
    for _ in range(12 if a.quick else 30):
        t0 = time.perf_counter()
        live_rig.capture()
        live.append(time.perf_counter() - t0)
    live.sort()
    base = remap3["median_s"]
    rows = [
        ["baseline: cv2.remap of the 3 frames", base, 1.0],
        ["baseline: 1 warpPerspective (background, 1×)", warp1["median_s"], warp1["median_s"] / base],
        [f"ideal render, {len(frames)} views + GT + occlusion", ideal["median_s"], ideal["median_s"] / base],
        [f"  of which colour (supersampled ×{cfg.supersample})", colour["median_s"],
         colour["median_s"] / base],
        ["  of which GT disparity + occlusion", gt["median_s"], gt["median_s"] / base],
        [f"raw render {cfg.raw_width}x{cfg.raw_height}, distortion maps cached", raw["median_s"],
         raw["median_s"] / base],
        ["raw render incl. rig + map build (first)", raw_first["median_s"], raw_first["median_s"] / base],
        ["new_scene (layout + textures)", scene["median_s"], scene["median_s"] / base],
        ["live capture(), relayout every 10: median", live[len(live) // 2],
         live[len(live) // 2] / base],
        ["live capture(), relayout every 10: worst", live[-1], live[-1] / base],
    ]
    report("bench_sim_render", ["stage", "median_s", "ratio_to_remap3"], rows,
           extra={"size": a.size, "views": list(cfg.views), "repeats": reps,
                  "opencv_threads_set": a.threads, "n_surfaces": cfg.n_surfaces})


if __name__ == "__main__":
    main()

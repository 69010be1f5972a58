"""Ground truth of the ideal sim rig, checked by warping side views into the center view."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from capture.sim import SimConfig, SimRig

# (du, dv) per unit disparity: I_c(u, v) ≈ I_view(u + du·D, v + dv·D)  (DESIGN.md convention,
# top camera above the center one, image y down)
DIRECTION = {"right": (-1, 0), "left": (1, 0), "top": (0, 1), "bottom": (0, -1)}

SMALL = dict(width=320, height=240, focal_px=280.0)


@pytest.fixture(scope="module")
def cross_mv():
    rig = SimRig(SimConfig(seed=11, views=("left", "center", "right", "top", "bottom"), **SMALL))
    return rig.render()


@pytest.fixture(scope="module")
def default_mv():
    return SimRig(SimConfig(seed=5)).render()


def warp_into_center(mv, view: str, disparity: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32: ``view`` sampled bilinearly at the center pixel's correspondence."""
    H, W = disparity.shape
    us, vs = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    du, dv = DIRECTION[view]
    s = mv.scale(view)
    mx = us + du * s * disparity
    my = vs + dv * s * disparity
    img = mv.images[view].astype(np.float32)
    return cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def depth_edges(disparity: np.ndarray, radius: int = 2) -> np.ndarray:
    """Pixels within ``radius`` of a disparity jump > 0.5 px (anti-aliased mixtures live there)."""
    d = disparity
    jump = np.zeros(d.shape, bool)
    jump[:, 1:] |= np.abs(np.diff(d, axis=1)) > 0.5
    jump[:, :-1] |= np.abs(np.diff(d, axis=1)) > 0.5
    jump[1:, :] |= np.abs(np.diff(d, axis=0)) > 0.5
    jump[:-1, :] |= np.abs(np.diff(d, axis=0)) > 0.5
    k = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    return cv2.dilate(jump.astype(np.uint8), k).astype(bool)


def warp_error(mv, view: str, offset: float = 0.0) -> float:
    """Mean abs error (grey levels) of the warped view on visible, non-edge center pixels."""
    gt = mv.gt_disparity
    valid = ~mv.occlusion[view] & ~depth_edges(gt) & (gt > 0)
    warped = warp_into_center(mv, view, gt + offset)
    err = np.abs(warped - mv.images["center"].astype(np.float32)).mean(axis=-1)
    return float(err[valid].mean())


@pytest.mark.parametrize("view", ["left", "right"])
def test_gt_disparity_reproduces_center_default_rig(default_mv, view):
    exact = warp_error(default_mv, view)
    assert exact < 4.0, f"{view}: warp with GT leaves {exact:.2f} grey levels"
    for off in (1.0, -1.0):
        wrong = warp_error(default_mv, view, off)
        assert wrong > 2.5 * exact, f"{view}: off by {off} px only {wrong:.2f} vs {exact:.2f}"


@pytest.mark.parametrize("view", ["left", "right", "top", "bottom"])
def test_gt_disparity_cross_rig_both_directions(cross_mv, view):
    exact = warp_error(cross_mv, view)
    assert exact < 4.0
    assert warp_error(cross_mv, view, 1.0) > 2.5 * exact
    assert warp_error(cross_mv, view, -1.0) > 2.5 * exact


def test_wrong_direction_fails(cross_mv):
    # Shifting the top view horizontally (as if it were a left view) must not match: the
    # vertical axis is really vertical.
    gt = cross_mv.gt_disparity
    H, W = gt.shape
    us, vs = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    wrong = cv2.remap(cross_mv.images["top"].astype(np.float32), us + gt, vs, cv2.INTER_LINEAR)
    valid = ~cross_mv.occlusion["top"] & ~depth_edges(gt)
    err = np.abs(wrong - cross_mv.images["center"]).mean(axis=-1)[valid].mean()
    assert err > 2.5 * warp_error(cross_mv, "top")


def test_gt_disparity_range_and_meta(default_mv):
    cfg = SimConfig()
    gt = default_mv.gt_disparity
    assert gt.dtype == np.float32 and gt.shape == (cfg.height, cfg.width)
    lo, hi = cfg.focal_px * cfg.baseline_m / cfg.max_depth_m, cfg.focal_px * cfg.baseline_m / cfg.min_depth_m
    assert gt.min() >= lo - 1e-3 and gt.max() <= hi + 1e-3
    # surfaces at several depths: a wide spread of disparities, slanted planes give gradients
    assert gt.max() - gt.min() > 10.0
    assert len(np.unique(np.round(gt, 1))) > 100
    assert default_mv.positions_m == {"left": -cfg.baseline_m, "center": 0.0, "right": cfg.baseline_m}
    assert default_mv.rectified and default_mv.focal_px == cfg.focal_px
    assert default_mv.camera_ids["left"] == "sim-left" and default_mv.rig_kind == "sim"
    assert len(set(default_mv.timestamps_ns.values())) == 1
    assert default_mv.extra["seed"] == 5 and default_mv.extra["scene_time_s"] == 0.0


@pytest.mark.parametrize("view", ["left", "right", "top", "bottom"])
def test_occlusion_masks_are_real_and_near_depth_edges(cross_mv, view):
    occ = cross_mv.occlusion[view]
    gt = cross_mv.gt_disparity
    H, W = gt.shape
    du, dv = DIRECTION[view]
    us, vs = np.meshgrid(np.arange(W), np.arange(H))
    u2, v2 = us + du * gt, vs + dv * gt
    # a point is in the side view when it falls on some pixel's footprint
    inside = (u2 >= -0.5) & (u2 <= W - 0.5) & (v2 >= -0.5) & (v2 <= H - 0.5)
    hidden = occ & inside  # occluded by a nearer surface (not merely out of the view)
    assert hidden.sum() > 100, f"{view}: expected occlusions where surfaces overlap"
    # every hidden pixel lies within the disparity range of a depth edge along the baseline
    reach = int(np.ceil(gt.max())) + 2
    jump = depth_edges(gt, radius=0).astype(np.uint8)
    kernel = np.ones((1, 2 * reach + 1) if du else (2 * reach + 1, 1), np.uint8)
    near_edge = cv2.dilate(jump, kernel).astype(bool)
    assert near_edge[hidden].all()
    # and they are really not visible: the GT warp there does not reproduce the center
    warped = warp_into_center(cross_mv, view, gt)
    err = np.abs(warped - cross_mv.images["center"]).mean(axis=-1)
    core = hidden & ~depth_edges(gt)
    visible = ~occ & ~depth_edges(gt)
    assert err[core].mean() > 3.0 * err[visible].mean()
    # points projecting outside the side image are occluded too
    assert occ[~inside].all()


def ray_cast_depth(cam, planes, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Depth Z of the nearest plane each center ray (pixel centres u, v) meets, by hand: n·X = n·o,
    inside the rectangle, nearest wins; inf where none (independent of the renderer's maths)."""
    rays = np.stack([u, v, np.ones_like(u)], axis=1) @ np.linalg.inv(cam.K).T  # z = 1
    best = np.full(len(u), np.inf)
    for p in planes:
        n, o = p.R[:, 2], p.origin
        z = (n @ o) / (rays @ n)  # depth along each ray where it meets the plane
        X = rays * z[:, None]
        local = (X - o) @ p.R
        w, h = p.size_m
        inside = (z > 0) & (local[:, 0] >= 0) & (local[:, 0] <= w) & (local[:, 1] >= 0) & (local[:, 1] <= h)
        best = np.where(inside & (z < best), z, best)
    return best


def test_depth_pass_matches_independent_ray_casting():
    """Exactness of f·b/Z: intersect center rays with every plane by hand and compare with the
    rig's ground truth."""
    rig = SimRig(SimConfig(seed=17, **SMALL))
    t = 0.7
    mv = rig.render(t=t)
    planes = rig.layout.planes_at(t)
    cam = rig.ideal_cameras["center"]
    rng = np.random.default_rng(0)
    H, W = mv.gt_disparity.shape
    u = rng.integers(0, W, 400).astype(np.float64)
    v = rng.integers(0, H, 400).astype(np.float64)
    best = ray_cast_depth(cam, planes, u, v)
    expected = SMALL["focal_px"] * rig.cfg.baseline_m / best
    got = mv.gt_disparity[v.astype(int), u.astype(int)]
    assert np.isfinite(best).all()
    assert np.abs(got - expected).max() < 1e-3


def test_raw_center_view_matches_ideal_through_true_parameters():
    """Sample the raw center image where the TRUE raw camera sees each ideal center pixel's 3-D
    point: it reproduces the ideal image (so raw images are the same scene, distorted by exactly
    the published parameters); with the nominal, error-free camera it does not."""
    from capture.sim import SimCamera

    rig = SimRig(SimConfig(seed=23, **SMALL, raw_width=400, raw_height=240))
    ideal, raw = rig.render(), rig.render(output="raw")
    gt = ideal.gt_disparity
    cam_i, cam_r = rig.ideal_cameras["center"], rig.raw_cameras["center"]
    H, W = gt.shape
    us, vs = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    z = cam_i.K[0, 0] * rig.cfg.baseline_m / gt.astype(np.float64)
    rays = np.stack([us, vs, np.ones_like(us)], axis=-1) @ np.linalg.inv(cam_i.K).T
    X = (rays * z[..., None]).reshape(-1, 3)
    valid = ~depth_edges(gt, radius=3)

    def err(cam) -> float:
        uv = cam.project(X).reshape(H, W, 2).astype(np.float32)
        sampled = cv2.remap(raw.images["center"].astype(np.float32), uv[..., 0], uv[..., 1],
                            cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        e = np.abs(sampled - ideal.images["center"].astype(np.float32)).mean(axis=-1)
        inside = (uv[..., 0] > 1) & (uv[..., 0] < cam.width - 2) & (uv[..., 1] > 1) & (uv[..., 1] < cam.height - 2)
        return float(e[valid & inside].mean())

    nominal = SimCamera("nominal", cam_r.K, np.zeros(5), np.eye(3), np.zeros(3), cam_r.width, cam_r.height)
    exact = err(cam_r)
    # residual = three bilinear resamplings of a texture with detail at the pixel scale
    assert exact < 7.0
    assert err(nominal) > 3.0 * exact

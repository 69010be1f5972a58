"""Sim rig behaviour: determinism, live drift, raw cameras, rendering, textures, config errors."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from capture.sim import SimCamera, SimConfig, SimRig, TexturedPlane, render_view
from capture.sim.textures import natural_texture
from rig.errors import ConfigError

SMALL = dict(width=256, height=192, focal_px=224.0, raw_width=320, raw_height=192)


def small(**kw) -> SimConfig:
    return SimConfig(**{**SMALL, **kw})


def test_same_seed_same_images_different_seed_different():
    a, b, c = SimRig(small(seed=3)), SimRig(small(seed=3)), SimRig(small(seed=4))
    ma, mb, mc = a.render(), b.render(), c.render()
    for v in ma.views:
        assert np.array_equal(ma.images[v], mb.images[v])
        assert np.abs(ma.images[v].astype(int) - mc.images[v]).mean() > 10
    assert np.array_equal(ma.gt_disparity, mb.gt_disparity)
    assert not np.array_equal(ma.gt_disparity, mc.gt_disparity)
    ra, rb = a.render(output="raw"), b.render(output="raw")
    for v in ra.views:
        assert np.array_equal(ra.images[v], rb.images[v])
        assert np.array_equal(a.raw_cameras[v].K, b.raw_cameras[v].K)
        assert not np.array_equal(a.raw_cameras[v].dist, c.raw_cameras[v].dist)


def test_live_capture_drifts_but_stays_similar():
    rig = SimRig(small(seed=1, fps=10.0, drift_m_per_s=0.05, relayout_every=3))
    m0, m1, m2 = rig.capture(), rig.capture(), rig.capture()
    assert m1.extra["scene_time_s"] == pytest.approx(0.1)
    assert m2.timestamps_ns["center"] >= m0.timestamps_ns["center"]
    diff = np.abs(m1.images["center"].astype(int) - m0.images["center"]).mean()
    assert diff > 0.5, "consecutive live captures must differ (surfaces drift)"
    dd = np.abs(m1.gt_disparity - m0.gt_disparity)
    assert np.median(dd) < 0.2 and dd.max() > 0.0
    # a fresh layout (every relayout_every captures) is far more different than one time step
    m3 = rig.capture()
    assert m3.extra["scene_index"] == m0.extra["scene_index"] + 1
    assert m3.extra["scene_time_s"] == 0.0
    far = np.abs(m3.images["center"].astype(int) - m2.images["center"]).mean()
    assert far > 5 * diff
    # render() does not advance time and reproduces a past instant exactly
    again = rig.render()
    assert again.extra["scene_time_s"] == rig.scene_time_s
    assert np.array_equal(rig.render(t=0.0).images["center"], m3.images["center"])


def test_new_scene_is_deterministic_sequence():
    a, b = SimRig(small(seed=2)), SimRig(small(seed=2))
    a.new_scene()
    b.new_scene()
    assert np.array_equal(a.render().images["center"], b.render().images["center"])


def test_raw_output_and_cameras():
    cfg = small(seed=6, output="raw")
    rig = SimRig(cfg)
    mv = rig.capture()
    assert not mv.rectified and mv.gt_disparity is None and mv.extra["raw"] is True
    assert mv.images["left"].shape == (cfg.raw_height, cfg.raw_width, 3)
    f0 = cfg.focal_px * min(cfg.raw_width / cfg.width, cfg.raw_height / cfg.height)
    for v, cam in rig.raw_cameras.items():
        ideal = rig.ideal_cameras[v]
        assert abs(cam.K[0, 0] / f0 - 1) <= 0.03
        angle = np.rad2deg(np.linalg.norm(cv2.Rodrigues(cam.R)[0]))
        assert 0.5 <= angle <= 1.0
        offset_mm = 1000 * (cam.center_m - ideal.center_m)
        assert np.linalg.norm(offset_mm) <= 1.6
        across = offset_mm[1:] if v in ("left", "right") else offset_mm
        assert np.linalg.norm(across) <= 0.16  # centres held on the rig line
        assert np.any(cam.dist != 0) and abs(cam.dist[0]) <= 0.1
    # the raw views are filled with scene texture everywhere (no uncovered border)
    for v in mv.views:
        grey = mv.images[v].astype(np.float64).mean(axis=-1)
        h, w = grey.shape
        std = grey[: h // 8 * 8, : w // 8 * 8].reshape(h // 8, 8, w // 8, 8).std(axis=(1, 3))
        assert (std > 2.0).mean() > 0.97
    # the ideal rig's geometry
    b = cfg.baseline_m
    assert np.allclose(rig.ideal_cameras["right"].center_m, [b, 0, 0])
    assert np.allclose(rig.ideal_cameras["left"].R, np.eye(3))


def test_camera_project_and_undistort_are_inverse():
    rng = np.random.default_rng(0)
    cam = SimRig(small(seed=8)).raw_cameras["left"]
    X = np.stack([rng.uniform(-0.5, 0.5, 200), rng.uniform(-0.3, 0.3, 200),
                  rng.uniform(1.0, 3.0, 200)], axis=1)
    uv = cam.project(X)
    Xc = cam.to_camera(X)
    pinhole = (Xc @ cam.K.T)[:, :2] / Xc[:, 2:3]
    assert np.abs(uv - pinhole).max() > 0.5  # distortion is really there
    assert np.abs(cam.undistort_pixels(uv) - pinhole).max() < 1e-3


def test_distortion_map_interpolation_is_exact_enough():
    from capture.sim.render import _undistort_grid

    cam = SimRig(small(seed=8, n_surfaces=0)).raw_cameras["right"]
    us, vs = np.meshgrid(np.arange(cam.width, dtype=np.float64), np.arange(cam.height, dtype=np.float64))
    exact = cam.undistort_pixels(np.stack([us.ravel(), vs.ravel()], axis=1))
    fast = _undistort_grid(cam).reshape(-1, 2)
    assert np.abs(fast - exact).max() < 1e-2
    assert np.abs(exact - np.stack([us.ravel(), vs.ravel()], axis=1)).max() > 1.0


def test_rig_revalidates_config():
    cfg = small()
    cfg.width = 0
    with pytest.raises(ConfigError, match="sim.width"):
        SimRig(cfg)
    with pytest.raises(ConfigError, match="SimConfig"):
        SimRig({"width": 640})


def _edge_plane(edge_u: float, cam: SimCamera) -> TexturedPlane:
    """A white plane at 1 m whose left edge projects to pixel column ``edge_u``."""
    z = 1.0
    f, cx = cam.K[0, 0], cam.K[0, 2]
    x0 = (edge_u - cx) * z / f
    tex = np.full((8, 8, 3), 250, np.uint8)
    return TexturedPlane(tex, np.eye(3), np.array([x0, -2.0, z]), (4.0, 4.0))


def test_antialiased_edges():
    cam = SimCamera("c", np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]]), np.zeros(5),
                    np.eye(3), np.zeros(3), 64, 48)
    plane = _edge_plane(20.2, cam)  # pixel 20 spans 19.5…20.5: 30 % covered
    hard = render_view(cam, [plane], supersample=1, background=(0, 0, 0))
    soft = render_view(cam, [plane], supersample=4, background=(0, 0, 0))
    assert set(np.unique(hard[:, 18:23])) <= {0, 250}
    # 4×4 samples at 19.625 … 20.375: one column of four on the plane → 25 % coverage
    assert 40 < soft[24, 20, 0] < 90
    assert soft[24, 19, 0] == 0 and soft[24, 21, 0] == 250


def test_depth_test_composes_nearest_surface():
    cam = SimCamera("c", np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]]), np.zeros(5),
                    np.eye(3), np.zeros(3), 64, 48)
    far = TexturedPlane(np.full((4, 4, 3), 50, np.uint8), np.eye(3), np.array([-5, -5, 5.0]),
                        (10.0, 10.0))
    near = TexturedPlane(np.full((4, 4, 3), 200, np.uint8), np.eye(3),
                         np.array([0.0, -0.5, 1.0]), (1.0, 1.0))
    for order in ([far, near], [near, far]):
        img = render_view(cam, order, supersample=2)
        assert img[24, 50, 0] == 200 and img[24, 10, 0] == 50


def test_textures_have_natural_statistics():
    rng = np.random.default_rng(0)
    im = natural_texture(rng, 256, 256).astype(np.float64)
    grey = im.mean(axis=-1)
    # 1/f amplitude spectrum: radially averaged power falls as f^-2 (natural images: ~ -2)
    F = np.abs(np.fft.fftshift(np.fft.fft2(grey - grey.mean()))) ** 2
    yy, xx = np.indices(F.shape)
    r = np.hypot(yy - 128, xx - 128).astype(int)
    prof = np.bincount(r.ravel(), F.ravel()) / np.bincount(r.ravel())
    k = np.arange(4, 100)
    slope = np.polyfit(np.log(k), np.log(prof[k]), 1)[0]
    assert -3.0 < slope < -1.5
    # texture everywhere: no flat 8×8 patch, and colour, not grey
    patch_std = grey.reshape(32, 8, 32, 8).std(axis=(1, 3))
    assert (patch_std > 2.0).mean() > 0.98
    assert np.abs(im[..., 0] - im[..., 2]).mean() > 5


def test_scene_covers_every_pixel_with_texture():
    mv = SimRig(small(seed=9)).render()
    assert (mv.gt_disparity > 0).all()
    grey = mv.images["center"].astype(np.float64).mean(axis=-1)
    h, w = grey.shape
    patch_std = grey[: h // 8 * 8, : w // 8 * 8].reshape(h // 8, 8, w // 8, 8).std(axis=(1, 3))
    assert (patch_std > 2.0).mean() > 0.97


@pytest.mark.parametrize("kw, field", [
    (dict(width=0), "sim.width"),
    (dict(height=-5), "sim.height"),
    (dict(views=("left", "centre", "right")), "sim.views"),
    (dict(views=("left", "right")), "sim.views"),
    (dict(views=("left", "center", "left")), "sim.views"),
    (dict(min_depth_m=8.0, max_depth_m=8.0), "sim.min_depth_m"),
    (dict(min_depth_m=9.0), "sim.min_depth_m"),
    (dict(baseline_m=0.0), "sim.baseline_m"),
    (dict(fps=float("nan")), "sim.fps"),
    (dict(output="rectified"), "sim.output"),
    (dict(n_surfaces=1.5), "sim.n_surfaces"),
    (dict(seed=-1), "sim.seed"),
    (dict(focal_px="560"), "sim.focal_px"),
    (dict(realism=1.5), "sim.realism"),
    (dict(realism=-0.1), "sim.realism"),
    (dict(p_repeated=-0.1), "sim.p_repeated"),
    (dict(p_gradient=1.2), "sim.p_gradient"),
    (dict(p_low_texture=0.6, p_repeated=0.6), "sim.p_"),
    (dict(thin_structures=1.5), "sim.thin_structures"),
    (dict(vignetting=2.0), "sim.vignetting"),
    (dict(read_noise=float("inf")), "sim.read_noise"),
    (dict(exposure_jitter="10%"), "sim.exposure_jitter"),
])
def test_bad_config_raises_one_line_config_error(kw, field):
    with pytest.raises(ConfigError) as e:
        SimConfig(**kw)
    msg = str(e.value)
    assert msg.startswith(field) and "\n" not in msg and "expected" in msg


def test_bad_render_output_raises():
    with pytest.raises(ConfigError, match="output"):
        SimRig(small(n_surfaces=0)).render(output="sideways")


@pytest.mark.parametrize("kw", [
    dict(width=17, height=16, focal_px=14.0),
    dict(min_depth_m=7.0, max_depth_m=8.0, **SMALL),
    dict(min_depth_m=0.05, max_depth_m=100.0, **SMALL),
    dict(n_surfaces=16, drift_m_per_s=5.0, **SMALL),
    # the hard sim: surface kinds and thin strips (which drift too)
    dict(realism=1.0, n_surfaces=16, drift_m_per_s=5.0, **SMALL),
    dict(realism=1.0, min_depth_m=7.0, max_depth_m=8.0, **SMALL),
    dict(n_surfaces=0, thin_structures=12, drift_m_per_s=2.0, **SMALL),
])
def test_depth_range_holds_for_odd_configs_and_all_times(kw):
    cfg = SimConfig(seed=1, **kw)
    rig = SimRig(cfg)
    fb = cfg.focal_px * cfg.baseline_m
    for t in (0.0, 2.9, 6.3):
        d = rig.render(t=t).gt_disparity
        assert (d > 0).all(), "every pixel sees a surface"
        assert d.min() >= fb / cfg.max_depth_m - 1e-4 and d.max() <= fb / cfg.min_depth_m + 1e-4


def test_edge_on_plane_is_invisible_not_an_error():
    cam = SimCamera("c", np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]]), np.zeros(5),
                    np.eye(3), np.zeros(3), 64, 48)
    # the plane y = 0 (normal along y) contains the camera centre: seen edge-on
    R = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
    edge_on = TexturedPlane(np.full((4, 4, 3), 200, np.uint8), R, np.array([-1.0, 0.0, 1.0]),
                            (2.0, 2.0))
    img = render_view(cam, [edge_on], supersample=2, background=(7, 7, 7))
    assert (img == 7).all()


def test_live_relayout_is_built_ahead_and_equals_new_scene():
    live = SimRig(small(seed=4, n_surfaces=2, relayout_every=5))
    frames = [live.capture() for _ in range(5)]
    # the next layout's textures were built during the last captures, not all at the switch
    assert live._pending is not None
    switched = live.capture()
    assert switched.extra["scene_index"] == 1 and frames[-1].extra["scene_index"] == 0
    direct = SimRig(small(seed=4, n_surfaces=2, relayout_every=5))
    direct.new_scene()
    assert np.array_equal(switched.images["center"], direct.render(t=0.0).images["center"])
    assert np.array_equal(switched.gt_disparity, direct.render(t=0.0).gt_disparity)

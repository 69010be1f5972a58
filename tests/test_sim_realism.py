"""The hard sim (SimConfig.realism and its knobs): surface kinds and thin structures with exact
ground truth, per-camera photometry that changes the images but never the ground truth."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest

from capture.sim import SimConfig, SimRig
from capture.sim.config import REALISM_FULL, SURFACE_KINDS
from capture.sim.photometry import PHOTOMETRIC_KNOBS, vignetting_map
from capture.sim.scene import random_layout
from capture.sim.textures import natural_texture, surface_texture
from capture.sim.truth import center_depth
from tests.test_sim_truth import depth_edges, ray_cast_depth, warp_into_center

SMALL = dict(width=320, height=240, focal_px=280.0)
SURFACE_KNOBS = ("p_low_texture", "p_textureless", "p_gradient", "p_repeated", "thin_structures")
ALL_OFF = {k: 0 for k in REALISM_FULL}
REPO = Path(__file__).resolve().parents[1]


def cfg(**kw) -> SimConfig:
    return SimConfig(**{**SMALL, **kw})


def photometry_only(**kw) -> SimConfig:
    """realism 1 with the surface mix off: the ideal layouts, every photometric effect on."""
    return cfg(realism=1.0, **{k: 0 for k in SURFACE_KNOBS}, **kw)


def warp_errors(mv, view: str, region: np.ndarray) -> tuple[float, float, float]:
    """Mean abs error (grey levels) over ``region`` of the side view warped by GT, GT+1, GT−1."""
    centre = mv.images["center"].astype(np.float32)
    out = []
    for off in (0.0, 1.0, -1.0):
        err = np.abs(warp_into_center(mv, view, mv.gt_disparity + off) - centre).mean(axis=-1)
        out.append(float(err[region].mean()))
    return tuple(out)


def visible(mv, view: str) -> np.ndarray:
    occ = cv2.dilate(mv.occlusion[view].astype(np.uint8), np.ones((3, 3), np.uint8))
    return ~occ.astype(bool)


# -- defaults and knobs -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def ideal():
    rig = SimRig(cfg(seed=3))
    return rig, rig.render(t=0.4)


def test_defaults_are_the_ideal_sim_and_every_knob_at_zero_is_too(ideal):
    rig, mv = ideal
    assert SimConfig().realism == 0.0
    assert all(SimConfig().knob(k) == 0 for k in REALISM_FULL)
    assert all(p.is_identity for p in rig.photometry.values())
    assert {s.kind for s in rig.layout.surfaces} == {"natural"}
    off = SimRig(cfg(seed=3, realism=1.0, **ALL_OFF)).render(t=0.4)
    for v in mv.views:
        assert np.array_equal(off.images[v], mv.images[v])
        assert np.array_equal(off.occlusion.get(v), mv.occlusion.get(v))
    assert np.array_equal(off.gt_disparity, mv.gt_disparity)


@pytest.mark.parametrize("knob", PHOTOMETRIC_KNOBS)
def test_each_photometric_knob_changes_images_never_ground_truth(ideal, knob):
    _, mv = ideal
    on = SimRig(cfg(seed=3, **{knob: REALISM_FULL[knob]})).render(t=0.4)
    assert np.array_equal(on.gt_disparity, mv.gt_disparity)
    for v in mv.views:
        assert not np.array_equal(on.images[v], mv.images[v]), f"{knob} left {v} unchanged"
        if v != "center":
            assert np.array_equal(on.occlusion[v], mv.occlusion[v])


def test_all_photometry_on_keeps_ground_truth_bit_identical():
    a = SimRig(cfg(seed=7, realism=1.0)).render(t=1.3)
    b = SimRig(cfg(seed=7, realism=1.0, **{k: 0 for k in PHOTOMETRIC_KNOBS})).render(t=1.3)
    assert np.array_equal(a.gt_disparity, b.gt_disparity)
    for v in a.views:
        assert np.abs(a.images[v].astype(int) - b.images[v]).mean() > 1.0
        if v != "center":
            assert np.array_equal(a.occlusion[v], b.occlusion[v])


def test_photometric_effects_do_what_they_say(ideal):
    _, mv = ideal
    c = mv.images["center"].astype(np.float64)
    # exposure/gain and white balance: a fixed per-camera, per-channel factor (cameras differ)
    rig = SimRig(cfg(seed=3, exposure_jitter=0.1, white_balance_jitter=0.06))
    ratios = {}
    for v, img in rig.render(t=0.4).images.items():
        ideal_v = mv.images[v].astype(np.float64)
        ok = (ideal_v > 20) & (ideal_v < 200)
        ratios[v] = [np.median(img[..., k][ok[..., k]] / ideal_v[..., k][ok[..., k]])
                     for k in range(3)]
        assert np.allclose(ratios[v], rig.photometry[v].gains, atol=0.01)
        assert all(0.85 <= g <= 1.15 for g in rig.photometry[v].gains)
    assert np.ptp([r[1] for r in ratios.values()]) > 0.01
    # vignetting: corners darker than the middle, by the cos⁴ law of the camera
    rig = SimRig(cfg(seed=3, vignetting=0.4))
    img = rig.render(t=0.4).images["center"].astype(np.float64)
    vmap = vignetting_map(rig.ideal_cameras["center"], rig.photometry["center"].vignetting)
    assert vmap[0, 0] < 0.9 and vmap[120, 160] > 0.999
    ok = c > 20
    corner, middle = ok & (vmap[..., None] < 0.9), ok & (vmap[..., None] > 0.99)
    assert np.median(img[corner] / c[corner]) == pytest.approx(
        np.median(np.broadcast_to(vmap[..., None], c.shape)[corner]), abs=0.01)
    assert np.median(img[middle] / c[middle]) > 0.98
    # noise: zero-mean, std about sqrt(read² + shot²·I/255)
    rig = SimRig(cfg(seed=3, read_noise=2.0, shot_noise=3.0))
    p = rig.photometry["center"]
    noisy = rig.render(t=0.4).images["center"].astype(np.float64)
    mid = (c > 30) & (c < 220)
    d = (noisy - c)[mid]
    expected = np.sqrt(p.read_noise**2 + p.shot_noise**2 * c[mid] / 255).mean()
    assert abs(d.mean()) < 0.1 and abs(d.std() / expected - 1) < 0.1
    # blur: less high-frequency energy, same mean
    rig = SimRig(cfg(seed=3, blur_sigma_px=1.5))
    assert 0.75 <= rig.photometry["center"].blur_sigma_px <= 1.5
    blurred = rig.render(t=0.4).images["center"]
    lap = [np.abs(cv2.Laplacian(x.astype(np.float32), cv2.CV_32F)).mean() for x in (c, blurred)]
    assert lap[1] < 0.6 * lap[0] and abs(blurred.mean() - c.mean()) < 0.5


def test_hard_sim_is_deterministic_by_seed_and_time():
    a, b = SimRig(cfg(seed=5, realism=1.0)), SimRig(cfg(seed=5, realism=1.0))
    assert a.photometry == b.photometry
    ma, mb = a.render(t=0.2), b.render(t=0.2)
    for v in ma.views:
        assert np.array_equal(ma.images[v], mb.images[v])
    assert np.array_equal(ma.gt_disparity, mb.gt_disparity)
    assert np.array_equal(a.render(t=0.2).images["left"], ma.images["left"])  # render(t) repeats
    # fresh noise at another instant (a static scene still differs by its noise)
    still = SimRig(cfg(seed=5, realism=1.0, drift_m_per_s=0.0))
    n0, n1 = still.render(t=0.0), still.render(t=0.1)
    assert np.array_equal(n0.gt_disparity, n1.gt_disparity)
    assert 0.3 < np.abs(n0.images["center"].astype(int) - n1.images["center"]).mean() < 5
    # another seed: other cameras and other layouts
    c = SimRig(cfg(seed=6, realism=1.0))
    assert c.photometry != a.photometry
    assert [s.kind for s in c.layout.surfaces] != [s.kind for s in a.layout.surfaces] or \
        not np.array_equal(c.render(t=0.2).gt_disparity, ma.gt_disparity)


def test_photometry_is_fixed_per_rig_and_independent_across_knobs():
    a = SimRig(cfg(seed=9, exposure_jitter=0.1))
    b = SimRig(cfg(seed=9, exposure_jitter=0.1, vignetting=0.4, blur_sigma_px=0.5))
    for v in a.cfg.views:
        assert a.photometry[v].gains == b.photometry[v].gains
    a.capture()
    a.capture()
    assert a.photometry == SimRig(cfg(seed=9, exposure_jitter=0.1)).photometry


def test_raw_output_gets_the_same_cameras_photometry():
    kw = dict(seed=4, output="raw", raw_width=400, raw_height=240)
    plain = SimRig(cfg(**kw)).render()
    rig = SimRig(cfg(exposure_jitter=0.1, white_balance_jitter=0.06, **kw))
    hard = rig.render()
    for v in plain.views:
        x, y = plain.images[v].astype(np.float64), hard.images[v].astype(np.float64)
        ok = (x[..., 1] > 20) & (x[..., 1] < 200)
        assert np.median(y[..., 1][ok] / x[..., 1][ok]) == pytest.approx(rig.photometry[v].gains[1],
                                                                         abs=0.01)


# -- surface kinds ----------------------------------------------------------------------------


def kind_scene(kind: str, seed: int, background: str = "natural"):
    """A layout whose every foreground surface has ``kind``; the background is made natural
    (texture to compare against) or flat grey. Returns (mv, ids of the center depth pass)."""
    rig = SimRig(cfg(seed=seed, n_surfaces=4, **{f"p_{kind}": 1.0}))
    assert all(s.kind == kind for s in rig.layout.surfaces[1:])
    bg = rig.layout.surfaces[0]
    if background == "natural":
        bg.texture = natural_texture(np.random.default_rng(seed), *bg.texture.shape[:2])
    else:
        bg.texture = np.full_like(bg.texture, 128)
    mv = rig.render()
    _, ids = center_depth(rig.ideal_cameras["center"], rig.layout.planes_at(0.0))
    return mv, ids


@pytest.mark.parametrize("kind, ratio", [("low_texture", 2.0), ("gradient", 2.0), ("repeated", 4.0)])
@pytest.mark.parametrize("seed", [1, 2])
def test_textured_kinds_render_with_exact_ground_truth(kind, ratio, seed):
    mv, ids = kind_scene(kind, seed)
    on_kind = ids >= 1
    assert on_kind.mean() > 0.1
    for view in ("left", "right"):
        region = on_kind & ~depth_edges(mv.gt_disparity) & visible(mv, view)
        exact, plus, minus = warp_errors(mv, view, region)
        limit = 3.0 if kind == "repeated" else 0.5
        assert exact < limit, f"{kind} {view}: GT warp leaves {exact:.2f} grey levels"
        assert min(plus, minus) > ratio * exact, f"{kind} {view}: {exact:.2f} vs ±1 px {plus:.2f}/{minus:.2f}"


@pytest.mark.parametrize("seed", [1, 2])
def test_textureless_surfaces_match_at_their_silhouettes(seed):
    mv, ids = kind_scene("textureless", seed, background="flat")
    for view in ("left", "right"):
        vis = visible(mv, view)
        # inside: the side view shows the same flat colour where GT says
        inside = (ids >= 1) & ~depth_edges(mv.gt_disparity) & vis
        assert warp_errors(mv, view, inside)[0] < 0.1
        # the only evidence is the outline: there GT beats ±1 px
        exact, plus, minus = warp_errors(mv, view, depth_edges(mv.gt_disparity) & vis)
        assert 0.5 * (plus + minus) > 2.0 * exact, f"{view}: {exact:.2f} vs {plus:.2f}/{minus:.2f}"


def test_textures_of_each_kind():
    rng = np.random.default_rng(0)
    grey = {k: surface_texture(rng, k, 120, 160).astype(np.float64).mean(axis=-1)
            for k in SURFACE_KINDS}
    assert grey["textureless"].std() == 0.0
    assert 0.2 < grey["low_texture"].std() < 4.0
    # a ramp: smooth (small steps) but spanning a wide range
    assert np.abs(np.diff(grey["gradient"], axis=1)).max() <= 3 and np.ptp(grey["gradient"]) > 10
    assert grey["natural"].std() > 15
    # repeated: a strong peak in the autocorrelation at a period of 3–20 texels
    r = grey["repeated"] - grey["repeated"].mean()
    ac = np.fft.irfft2(np.abs(np.fft.rfft2(r)) ** 2, s=r.shape)
    ac /= ac[0, 0]
    ring = np.hypot(*np.meshgrid(np.fft.fftfreq(120) * 120, np.fft.fftfreq(160) * 160, indexing="ij"))
    assert ac[(ring >= 2.5) & (ring <= 21)].max() > 0.5


def test_surface_mix_follows_its_probabilities():
    mix = dict(p_low_texture=0.25, p_textureless=0.25, p_gradient=0.25, p_repeated=0.25)
    c = SimConfig(width=64, height=48, focal_px=56.0, n_surfaces=12, **mix)
    kinds = []
    for seed in range(6):
        layout = random_layout(c, np.random.default_rng(seed))
        assert layout.surfaces[0].kind != "textureless"
        kinds += [s.kind for s in layout.surfaces[1:]]
    counts = {k: kinds.count(k) for k in SURFACE_KINDS}
    assert counts["natural"] == 0 and min(counts[k] for k in SURFACE_KINDS[1:]) >= 8
    again = [s.kind for s in random_layout(c, np.random.default_rng(0)).surfaces]
    assert again == [s.kind for s in random_layout(c, np.random.default_rng(0)).surfaces]


# -- thin structures --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def thin_scene():
    rig = SimRig(cfg(seed=3, n_surfaces=0, thin_structures=8))
    planes = rig.layout.planes_at(0.0)
    _, ids = center_depth(rig.ideal_cameras["center"], planes)
    return rig, rig.render(), planes, ids


def test_thin_structures_are_in_ground_truth_at_their_depth(thin_scene):
    rig, mv, planes, ids = thin_scene
    assert len(planes) - 1 >= 3
    fb = rig.cfg.focal_px * rig.cfg.baseline_m
    for k, s in enumerate(rig.layout.surfaces[1:], start=1):
        width_px = s.size_m[0] * rig.cfg.focal_px / s.centre[2]
        assert 2.0 <= width_px <= 6.0
        on = ids == k
        assert on.sum() > 20, f"strip {k} not visible"
        # fronto-parallel: one disparity, f·b/Z
        assert np.abs(mv.gt_disparity[on] - fb / planes[k].origin[2]).max() < 1e-4
    # every pixel on and around the strips agrees with an independent ray cast
    around = cv2.dilate((ids >= 1).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    v, u = np.nonzero(around)
    z = ray_cast_depth(rig.ideal_cameras["center"], planes, u.astype(float), v.astype(float))
    assert np.abs(mv.gt_disparity[v, u] - fb / z).max() < 1e-3


def test_thin_structures_occlude_and_warp_with_ground_truth(thin_scene):
    rig, mv, planes, ids = thin_scene
    thin = ids >= 1
    near = cv2.dilate(thin.astype(np.uint8), np.ones((1, 61), np.uint8)).astype(bool)
    for view in ("left", "right"):
        # the strips hide the background beside them in the side views
        assert (mv.occlusion[view] & (ids == 0) & near).sum() > 100
        exact, plus, minus = warp_errors(mv, view, thin & ~mv.occlusion[view])
        assert min(plus, minus) > 2.0 * exact, f"{view}: {exact:.2f} vs {plus:.2f}/{minus:.2f}"


# -- configuration ----------------------------------------------------------------------------


def test_realism_scales_every_knob_and_a_set_knob_wins():
    half = SimConfig(realism=0.5)
    assert half.knob("vignetting") == pytest.approx(0.5 * REALISM_FULL["vignetting"])
    assert half.knob("thin_structures") == round(0.5 * REALISM_FULL["thin_structures"])
    assert SimConfig(realism=1.0, read_noise=0.0).knob("read_noise") == 0.0
    assert SimConfig(realism=0.0, blur_sigma_px=1.5).knob("blur_sigma_px") == 1.5
    mix = SimConfig(realism=1.0).surface_mix()
    assert sum(mix.values()) == pytest.approx(1.0) and mix["natural"] > 0.5
    # dataclasses.replace (as the rig-file loader and the sim source use) keeps the knobs
    assert dataclasses.replace(SimConfig(realism=1.0, p_gradient=0.3), width=320).knob("p_gradient") == 0.3


@pytest.mark.parametrize("name, seed, size, focal", [
    ("sim-hard-train", 11, (640, 480), 560.0),
    ("sim-hard-test", 4243, (640, 480), 560.0),
    ("sim-hard-train-320", 12, (320, 240), 280.0),
])
def test_hard_rig_files_turn_everything_on(name, seed, size, focal):
    from rig.app.config import load_rig

    rig = load_rig(REPO / "benchmarks" / "rigs" / f"{name}.yaml")
    assert rig.kind == "sim" and rig.sim.seed == seed and rig.sim.relayout_every == 1
    assert (rig.rectify.width, rig.rectify.height) == size and rig.sim.focal_px == focal
    assert all(rig.sim.knob(k) == REALISM_FULL[k] for k in REALISM_FULL)

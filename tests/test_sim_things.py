"""FlyingThings3D-style sim scenes (capture/sim/things.py) textured with photographs
(capture/sim/photos.py), and their area-downscaled copies with exact ground truth
(capture/sim/multiscale.py)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from capture.sim import SimConfig, SimRig
from capture.sim.multiscale import render_scales
from capture.sim.photos import PHOTOS_ENV, PhotoLibrary
from capture.sim.truth import center_depth
from rig.errors import ConfigError
from tests.test_sim_truth import warp_into_center

SMALL = dict(width=192, height=144, focal_px=168.0, min_depth_m=0.2, max_depth_m=3.0,
             relayout_every=0, supersample=1)


@pytest.fixture
def photos(tmp_path, monkeypatch):
    """Five generated 'photographs' (smooth colour fields with edges) as JPEG and PNG files."""
    monkeypatch.delenv(PHOTOS_ENV, raising=False)
    rng = np.random.default_rng(0)
    folder = tmp_path / "photos"
    (folder / "sub").mkdir(parents=True)
    for i in range(5):
        img = cv2.resize(rng.integers(0, 256, (6, 8, 3), dtype=np.uint8), (160, 120),
                         interpolation=cv2.INTER_CUBIC)
        cv2.circle(img, (80, 60), 30, (255, 255, 255), -1)
        name = folder / ("sub" if i % 2 else "") / f"p{i}.{'png' if i % 2 else 'jpg'}"
        cv2.imwrite(str(name), img)
    (folder / "notes.txt").write_text("not a photo")
    return folder


def things(photo_dir=None, **kw) -> SimConfig:
    return SimConfig(**{**SMALL, "style": "things", "n_surfaces": 12, "photo_dir": photo_dir,
                        **kw})


def test_library_finds_photos_recursively_and_crops_to_size(photos):
    lib = PhotoLibrary.from_dir(photos)
    assert len(lib) == 5 and all(p.suffix in (".jpg", ".png") for p in lib.paths)
    a = lib.texture(np.random.default_rng(3), 50, 70)
    b = lib.texture(np.random.default_rng(3), 50, 70)
    assert a.shape == (50, 70, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b)  # a seed gives the same texture
    big = lib.texture(np.random.default_rng(4), 600, 1100)  # a mosaic of crops
    assert big.shape == (600, 1100, 3) and big.std() > 5


def test_library_errors_name_the_folder(tmp_path):
    with pytest.raises(ConfigError, match="not a folder"):
        PhotoLibrary.from_dir(tmp_path / "missing")
    with pytest.raises(ConfigError, match="found none"):
        PhotoLibrary.from_dir(tmp_path)


def test_style_is_validated():
    with pytest.raises(ConfigError, match="sim.style"):
        SimConfig(style="flying")


def test_things_scene_has_many_objects_and_a_wide_disparity_range(photos):
    rig = SimRig(things(str(photos), seed=1))
    layout = rig.layout
    assert len(layout.surfaces) > 12  # boxes add six faces each
    mv = rig.render(occlusion=False)
    gt = mv.gt_disparity
    f_b = rig.cfg.focal_px * rig.cfg.baseline_m
    assert gt.min() > 0  # the background fills the view
    assert gt.min() >= f_b / rig.cfg.max_depth_m - 1e-4
    assert gt.max() <= f_b / rig.cfg.min_depth_m + 1e-4
    assert np.percentile(gt, 90) - np.percentile(gt, 10) > 2.0  # objects in front
    assert mv.occlusion == {}  # not asked for
    # every object stays in front of the background (the renderer's backdrop shortcut)
    bg_near = layout.surfaces[0].corners0()[:, 2].min()
    assert all(s.corners0()[:, 2].max() < bg_near for s in layout.surfaces[1:])


def test_photo_textures_differ_from_procedural(photos):
    a = SimRig(things(str(photos), seed=2)).render(occlusion=False)
    b = SimRig(things(None, seed=2)).render(occlusion=False)
    assert not np.array_equal(a.images["center"], b.images["center"])


def test_env_var_names_the_photos(photos, monkeypatch):
    direct = SimRig(things(str(photos), seed=5)).render(occlusion=False).images["center"]
    monkeypatch.setenv(PHOTOS_ENV, str(photos))
    via_env = SimRig(things(None, seed=5)).render(occlusion=False).images["center"]
    assert np.array_equal(direct, via_env)


def test_things_ground_truth_warps_the_side_views_onto_the_center(photos):
    """Exact GT: each side view warped by it matches the center view on visible pixels far
    better than with the GT off by 1 px."""
    rig = SimRig(things(str(photos), seed=3, supersample=2))
    mv = rig.render()
    c = mv.images["center"].astype(np.float32)
    for view in ("right", "left"):
        visible = ~mv.occlusion[view]
        visible[:, :8] = visible[:, -8:] = False
        errs = []
        for off in (0.0, 1.0):
            w = warp_into_center(mv, view, mv.gt_disparity + off)
            errs.append(float(np.abs(w - c).mean(-1)[visible].mean()))
        assert errs[0] < 0.5 * errs[1], (view, errs)


def test_downscaled_copies_have_exact_ground_truth():
    rig = SimRig(things(None, seed=4, width=192, height=144))
    full, half, quarter = render_scales(rig, (1, 2, 4))
    assert half.images["center"].shape == (72, 96, 3) and quarter.gt.shape == (36, 48)
    # an ideal camera of half the size, same field of view, ray cast from scratch
    small = SimRig(things(None, seed=4, width=96, height=72, focal_px=84.0))
    invd, _ = center_depth(small.ideal_cameras["center"], rig.layout.planes_at(0.0))
    expect = (84.0 * rig.cfg.baseline_m * invd).astype(np.float32)
    assert np.allclose(half.gt, expect, atol=1e-3)
    # the images are the box filter of the full render
    box = full.images["center"].astype(np.float32).reshape(72, 2, 96, 2, 3).mean((1, 3))
    assert np.abs(half.images["center"].astype(np.float32) - box).max() <= 1.0
    # ranges shrink with the size
    assert quarter.gt.max() == pytest.approx(full.gt.max() / 4, rel=0.05)
    with pytest.raises(ValueError, match="dividing"):
        render_scales(rig, (5,))

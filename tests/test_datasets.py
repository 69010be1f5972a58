"""Real Middlebury triplets: the loader's ground truth really maps center pixels into both side
views (checked by warping), and the derived occlusion masks are where pixels really vanish."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from capture.datasets import load_middlebury, middlebury_scenes, occlusion_from_disparity
from rig.errors import DataError


def warp_error(mv, view: str, offset: float = 0.0) -> float:
    h, w = mv.size
    d = mv.gt_disparity + offset
    sign = -1.0 if view == "right" else 1.0
    xs = (np.arange(w, dtype=np.float32)[None, :] + sign * d * mv.scale(view)).astype(np.float32)
    ys = np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w)).astype(np.float32)
    warped = cv2.remap(mv.images[view].astype(np.float32), xs, ys, cv2.INTER_LINEAR)
    ok = ~mv.occlusion[view] & (mv.gt_disparity > 0) & (xs >= 0) & (xs <= w - 1)
    return float(np.abs(warped - mv.images["center"].astype(np.float32))[ok].mean())


def occ_unknown(d, occ) -> bool:
    return bool(occ[d <= 0].any())


def test_occlusion_from_disparity_known_case():
    # A near strip (disparity 4) in front of a far plane (disparity 1), view to the right:
    # the far pixels just left of the strip are covered by it in the right view.
    d = np.ones((1, 20), np.float32)
    d[0, 19] = 0.0  # unknown: never claimed occluded
    d[0, 10:14] = 4.0
    occ = occlusion_from_disparity(d, 1.0)
    assert occ[0, 0]  # u − 1 < 0: outside the frame
    assert occ[0, 7:10].all() and not occ[0, 10:14].any()  # far pixels 7..9 hidden behind 6..9
    assert not occ[0, 14:].any() and not occ_unknown(d, occ)
    occ_left = occlusion_from_disparity(d, -1.0)  # left view: hidden on the strip's right side
    assert occ_left[0, 14:17].all() and not occ_left[0, 7:10].any()


@pytest.mark.parametrize("step", [1, 2])
def test_middlebury_ground_truth_warps(data_dir, step):
    scenes = middlebury_scenes(data_dir)
    assert len(scenes) >= 6
    for scene in scenes:
        mv = load_middlebury(scene, step=step)
        assert mv.views == ["left", "center", "right"] and mv.scale("left") == 1.0
        for view in ("left", "right"):
            exact, off = warp_error(mv, view), warp_error(mv, view, 1.0)
            assert exact < 14.0, (scene.name, view, exact)
            assert off > 1.15 * exact, (scene.name, view, exact, off)
        occ = mv.occlusion["right"]
        assert 0.001 < occ.mean() < 0.3, (scene.name, occ.mean())


def test_middlebury_bad_input(tmp_path, data_dir):
    with pytest.raises(DataError, match="no ground-truth view has views 5 steps"):
        load_middlebury(data_dir / "middlebury2003" / "teddy", step=5)
    with pytest.raises(DataError, match="unknown data set"):
        load_middlebury(tmp_path)


def _write_pair(folder, shift: int = 4, size=(96, 200)) -> None:
    """A textured pair whose right view is the left shifted by ``shift`` px (disparity)."""
    rng = np.random.default_rng(3)
    left = cv2.GaussianBlur(rng.integers(0, 255, (*size, 3), dtype=np.uint8), (3, 3), 0)
    right = np.roll(left, -shift, axis=1)
    folder.mkdir(parents=True)
    cv2.imwrite(str(folder / "left.png"), left)
    cv2.imwrite(str(folder / "right.jpg"), right, [cv2.IMWRITE_JPEG_QUALITY, 98])


def test_unlabelled_pairs_are_found_and_scaled(tmp_path):
    from capture.datasets import load_pair, pair_at_width, pair_folders
    from online.adapt import ProxiedScene

    _write_pair(tmp_path / "src" / "a" / "0001")
    _write_pair(tmp_path / "src" / "b", shift=6)
    (tmp_path / "src" / "c").mkdir()  # a folder without a pair is not one
    (tmp_path / "src" / "c" / "left.png").write_bytes(b"")
    found = pair_folders(tmp_path / "src")
    assert [f.name for f in found] == ["0001", "b"]
    mv = load_pair(found[1], width=100)  # half size: the disparity halves with the width
    assert mv.images["center"].shape == (48, 100, 3) and mv.gt_disparity is None
    assert mv.extra["scale"] == 0.5 and set(mv.images) == {"center", "right"}
    # from the images in memory (one read for every width): the same pair
    again = pair_at_width(load_pair(found[1]), 100)
    assert again.extra == mv.extra
    assert all(np.array_equal(again.images[v], mv.images[v]) for v in mv.images)
    # the pair's proxy (SGBM's left-right check) finds the shift, scaled with the width
    ps = ProxiedScene.from_multiview(mv, "b")
    inner = ps.keep[8:-8, 20:-8]
    assert inner.mean() > 0.5
    assert abs(float(np.median(ps.proxy[8:-8, 20:-8][inner])) - 3.0) < 0.5


def test_a_folder_with_a_center_view_is_a_collinear_three_view_set(tmp_path):
    from capture.datasets import load_pair, pair_at_width, pair_folders
    from online.adapt import ProxiedScene

    rng = np.random.default_rng(5)
    center = cv2.GaussianBlur(rng.integers(0, 255, (96, 200, 3), dtype=np.uint8), (3, 3), 0)
    folder = tmp_path / "src" / "row"
    folder.mkdir(parents=True)
    # a point at x in center is at x + 5 in the left view and x - 5 in the right one
    for view, shift in (("left", 5), ("center", 0), ("right", -5)):
        cv2.imwrite(str(folder / f"{view}.png"), np.roll(center, shift, axis=1))
    (found,) = pair_folders(tmp_path / "src")
    full = load_pair(found)
    assert np.array_equal(full.images["center"], center[..., ::-1])  # the reference (RGB)
    mv = pair_at_width(full, 100)
    assert set(mv.images) == {"left", "center", "right"} and mv.extra["scale"] == 0.5
    assert mv.positions_m == {"left": -1.0, "center": 0.0, "right": 1.0}
    # the three-view proxy (both side pairs cross-checked) finds the 2.5 px of the half size
    ps = ProxiedScene.from_multiview(mv, "row")
    inner = ps.keep[8:-8, 12:-12]
    assert inner.mean() > 0.5
    assert abs(float(np.median(ps.proxy[8:-8, 12:-12][inner])) - 2.5) < 0.5
    cv2.imwrite(str(folder / "center.png"), center[:, :150])
    with pytest.raises(DataError, match="sizes .* differ"):
        load_pair(found)


def test_unlabelled_pair_bad_input(tmp_path):
    from capture.datasets import load_pair, pair_folders

    with pytest.raises(DataError, match="does not exist"):
        pair_folders(tmp_path / "nope")
    _write_pair(tmp_path / "p")
    cv2.imwrite(str(tmp_path / "p" / "right.jpg"), np.zeros((50, 50, 3), np.uint8))
    with pytest.raises(DataError, match="sizes .* differ"):
        load_pair(tmp_path / "p")
    (tmp_path / "q").mkdir()
    with pytest.raises(DataError, match="expected left"):
        load_pair(tmp_path / "q")


def _write_pfm(path, img: np.ndarray, scale: float) -> None:
    h, w = img.shape
    order = "<f4" if scale < 0 else ">f4"
    path.write_bytes(f"Pf\n{w} {h}\n{scale}\n".encode() + img[::-1].astype(order).tobytes())


@pytest.mark.parametrize("scale", [-1.0, 1.0, -0.003922])
def test_pfm_reads_values_top_row_first_whatever_the_header_scale(tmp_path, scale):
    from capture.datasets import read_pfm

    img = np.arange(12, dtype=np.float32).reshape(3, 4) * 1.5
    img[0, 0] = np.inf
    _write_pfm(tmp_path / "d.pfm", img, scale)
    got = read_pfm(tmp_path / "d.pfm")
    assert got.dtype == np.float32 and got.shape == (3, 4)
    assert np.isinf(got[0, 0]) and np.array_equal(got[1:], img[1:])
    (tmp_path / "bad.pfm").write_bytes(b"PF\n4 3\n-1\n" + bytes(10))
    with pytest.raises(DataError, match="one-channel PFM"):
        read_pfm(tmp_path / "bad.pfm")
    (tmp_path / "short.pfm").write_bytes(b"Pf\n4 3\n-1\n" + bytes(10))
    with pytest.raises(DataError, match="truncated"):
        read_pfm(tmp_path / "short.pfm")


def test_middlebury2014_ground_truth_warps_the_right_view():
    from benchmarks.common import eval_data_dir
    from capture.datasets import load_middlebury2014, middlebury2014_scenes

    root = eval_data_dir()
    scenes = middlebury2014_scenes(root) if root is not None else []
    if not scenes:
        pytest.skip("no Middlebury 2014 scene under $RIGD_EVAL_DATA/middlebury2014")
    for scale in (1.0, 0.5):
        mv = load_middlebury2014(scenes[0], scale)
        mv.occlusion = {"right": np.zeros(mv.size, bool)}
        # the ground truth maps the left view onto the right one; 2 px off it does not
        assert warp_error(mv, "right") < 0.6 * warp_error(mv, "right", offset=2.0)
        assert (mv.gt_disparity > 0).mean() > 0.9


def _two_layer_pair(w: int = 240, h: int = 96, a: int = 100, b: int = 160, d_bg: int = 3,
                    d_fg: int = 10):
    """(left, right) uint8 RGB of a textured background at ``d_bg`` px and a textured
    foreground band at ``d_fg`` px over columns [a, b) of the left view (the reference)."""
    rng = np.random.default_rng(7)
    tex = lambda n: cv2.GaussianBlur(rng.integers(0, 255, (h, n, 3), np.uint8), (3, 3), 0)  # noqa: E731
    bg, fg = tex(w + d_bg), tex(w + d_fg)
    left, right = bg[:, :w].copy(), bg[:, d_bg:d_bg + w].copy()
    left[:, a:b] = fg[:, a:b]  # a point at x in the left view is at x − d in the right one
    right[:, a - d_fg:b - d_fg] = fg[:, a:b]
    return left, right


def test_a_mirrored_pair_is_a_rectified_pair_with_the_right_views_disparities():
    from capture.datasets import _pair_multiview, mirrored_pair
    from online.adapt import ProxiedScene

    left, right = _two_layer_pair()
    mv = _pair_multiview({"center": left, "right": right}, None, {"scale": 1.0})
    m = mirrored_pair(mv)
    assert np.array_equal(m.images["center"], right[:, ::-1])
    assert np.array_equal(m.images["right"], left[:, ::-1]) and m.extra["mirrored"]
    ps = ProxiedScene.from_multiview(m, "m")
    # the right view's foreground [90, 150) lies at [240 − 150, 240 − 90) once flipped
    fg = ps.keep[8:-8, 96:144]
    bg = ps.keep[8:-8, 170:230]
    assert fg.mean() > 0.5 and bg.mean() > 0.5
    assert abs(float(np.median(ps.proxy[8:-8, 96:144][fg])) - 10.0) < 0.5
    assert abs(float(np.median(ps.proxy[8:-8, 170:230][bg])) - 3.0) < 0.5
    # the views swapped without the flip are no pair: the matcher finds nothing there
    swapped = ProxiedScene.from_multiview(
        _pair_multiview({"center": right, "right": left}, None, {"scale": 1.0}), "s")
    assert swapped.keep[8:-8, 170:230].mean() < 0.5 * bg.mean()
    three = _pair_multiview({"left": left, "center": left, "right": right}, None, {})
    with pytest.raises(ValueError, match="two-view pair"):
        mirrored_pair(three)


def test_training_reads_each_pair_mirrored_too_when_asked(tmp_path):
    from benchmarks import train_default

    left, right = _two_layer_pair(w=400, h=192, a=150, b=260)
    folder = tmp_path / "real" / "p"
    folder.mkdir(parents=True)
    cv2.imwrite(str(folder / "left.png"), left)
    cv2.imwrite(str(folder / "right.png"), right)
    plain = train_default.real_pairs([str(tmp_path / "real")], [400], (160, 320))
    both = train_default.real_pairs([str(tmp_path / "real")], [400], (160, 320), mirror=True)
    assert [s.name for s in plain] == ["pair-real-p-w400"]
    assert [s.name for s in both] == ["pair-real-p-w400", "pair-real-p-w400-m"]
    assert np.array_equal(both[1].images["center"], both[0].images["right"][:, ::-1])

"""Collinear rectification as pure geometry: synthetic cameras, projected points, no images."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calibration.collinear import (
    CameraGeometry,
    collinear_rectify,
    rectify_points,
)
from rig.errors import DataError

SIZE = (640, 360)


def _rot(deg_xyz) -> np.ndarray:
    R, _ = cv2.Rodrigues(np.deg2rad(np.asarray(deg_xyz, np.float64)))
    return R


def make_rig(centres_mm: dict[str, tuple[float, float, float]], seed: int = 0,
             distort: bool = True) -> dict[str, CameraGeometry]:
    """Cameras with their own K, distortion and a ~1° rotation error at the given centres."""
    rng = np.random.default_rng(seed)
    cams = {}
    for v, c in centres_mm.items():
        f = 560 * (1 + rng.uniform(-0.03, 0.03))
        K = np.array([[f, 0, 319.5 + rng.uniform(-10, 10)], [0, f * 1.001, 179.5 + rng.uniform(-10, 10)],
                      [0, 0, 1]])
        dist = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.03, 0.03), 1e-4, -2e-4, 0.0]) \
            if distort else np.zeros(5)
        cams[v] = CameraGeometry(K, dist, _rot(rng.uniform(-1, 1, 3)), np.array(c) / 1000.0, SIZE)
    return cams


def _points(n=300, seed=1):
    rng = np.random.default_rng(seed)
    z = rng.uniform(0.4, 5.0, n)
    return np.stack([rng.uniform(-0.2, 0.2, n) * z, rng.uniform(-0.12, 0.12, n) * z, z], 1)


def _project(cam: CameraGeometry, X):
    rvec, _ = cv2.Rodrigues(cam.R)
    uv, _ = cv2.projectPoints(X, rvec, -cam.R @ cam.center_m, cam.K, cam.dist)
    return uv.reshape(-1, 2)


def _rectified(cams, rect, X):
    return {v: rectify_points(c, rect, v, _project(c, X)) for v, c in cams.items()}


TRIPLET = {"left": (-40, 0, 0), "center": (0, 0, 0), "right": (40, 0, 0)}


def test_rows_align_and_equal_baselines_give_equal_disparity():
    cams = make_rig(TRIPLET)
    rect = collinear_rectify(cams, "center", SIZE)
    r = _rectified(cams, rect, _points())
    for v in ("left", "right"):
        np.testing.assert_allclose(r[v][:, 1], r["center"][:, 1], atol=1e-3)
    np.testing.assert_allclose(r["left"][:, 0] - r["center"][:, 0],
                               r["center"][:, 0] - r["right"][:, 0], atol=1e-3)
    assert rect.positions_m == pytest.approx({"left": -0.04, "center": 0.0, "right": 0.04})
    # one shared K: same focal and principal point for every view
    for P in rect.projections.values():
        np.testing.assert_allclose(P[:, :3], rect.K)


def test_unequal_baselines_give_proportional_disparity_along_a_tilted_line():
    # The rig line is tilted (2° in yaw, 1° in pitch) against the cameras: rows still align.
    d = _rot([0, 2, 1]) @ np.array([1.0, 0, 0])
    cams = make_rig({"left": tuple(-30 * d), "center": (0, 0, 0), "right": tuple(55 * d)})
    rect = collinear_rectify(cams, "center", SIZE)
    np.testing.assert_allclose(abs(rect.R_rect[0] @ d), 1.0, atol=1e-9)
    r = _rectified(cams, rect, _points())
    dl = r["left"][:, 0] - r["center"][:, 0]
    dr = r["center"][:, 0] - r["right"][:, 0]
    np.testing.assert_allclose(dl / dr, 30 / 55, rtol=1e-4)
    np.testing.assert_allclose(r["right"][:, 1], r["center"][:, 1], atol=1e-3)
    # and D = f·b/Z in the rectified frame
    X = _points()
    Z = (rect.R_rect @ X.T)[2]
    np.testing.assert_allclose(dr, rect.focal_px * 0.055 / Z, rtol=1e-4)


def test_axis_is_the_least_squares_line_through_all_centres():
    # center 1.5 mm above the left–right line: the fitted axis beats the left→right pair axis
    centres = {"left": (-40, 0.3, 0), "center": (0, -1.5, 0.4), "right": (41, 0.2, -0.2)}
    cams = make_rig(centres)
    rect = collinear_rectify(cams, "center", SIZE)
    P = np.array(list(centres.values())) / 1000.0
    P -= P.mean(0)

    def perp_cost(axis):
        axis = axis / np.linalg.norm(axis)
        return float(np.sum(np.linalg.norm(P - np.outer(P @ axis, axis), axis=1) ** 2))

    best = perp_cost(rect.R_rect[0])
    assert best < perp_cost(P[2] - P[0])  # the pair's axis
    rng = np.random.default_rng(0)
    for _ in range(50):
        assert best <= perp_cost(rect.R_rect[0] + rng.normal(0, 0.01, 3)) + 1e-15


def test_crop_is_valid_in_all_views_and_largest():
    cams = make_rig(TRIPLET, seed=4)
    rect = collinear_rectify(cams, "center", SIZE)
    W, H = SIZE
    white = np.full((H, W, 3), 255, np.uint8)
    for v, c in cams.items():
        m1, m2 = cv2.initUndistortRectifyMap(c.K, c.dist, rect.rotations[v], rect.K, SIZE,
                                             cv2.CV_16SC2)
        out = cv2.remap(white, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        assert out.min() == 255, v  # no pixel samples outside the raw image
    # 3 % more field of view and some view has pixels from outside its sensor
    K = rect.K.copy()
    K[:2, :2] *= 0.97
    K[0, 2] = (K[0, 2] + 0.5 - W / 2) * 0.97 + W / 2 - 0.5
    K[1, 2] = (K[1, 2] + 0.5 - H / 2) * 0.97 + H / 2 - 0.5
    worst = 255
    for v, c in cams.items():
        m1, m2 = cv2.initUndistortRectifyMap(c.K, c.dist, rect.rotations[v], K, SIZE, cv2.CV_16SC2)
        worst = min(worst, cv2.remap(white, m1, m2, cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_CONSTANT).min())
    assert worst == 0


def test_margin_zooms_in_and_aspect_keeps_square_pixels():
    cams = make_rig(TRIPLET)
    r0 = collinear_rectify(cams, "center", SIZE)
    r1 = collinear_rectify(cams, "center", SIZE, margin=0.1)
    assert r1.focal_px > r0.focal_px * 1.1
    assert r0.K[0, 0] == r0.K[1, 1]
    r2 = collinear_rectify(cams, "center", (320, 320))  # square output from a 16:9 sensor
    assert r2.crop[2] == pytest.approx(r2.crop[3])


def test_cross_rig_aligns_columns_for_top_and_bottom():
    cams = make_rig({"left": (-40, 0, 0), "center": (0, 0, 0), "right": (40, 0, 0),
                     "top": (0, -40, 0), "bottom": (0, 30, 0)})
    rect = collinear_rectify(cams, "center", SIZE)
    assert rect.axes == {"left": "x", "center": "x", "right": "x", "top": "y", "bottom": "y"}
    assert rect.positions_m["top"] == pytest.approx(-0.04)
    assert rect.positions_m["bottom"] == pytest.approx(0.03)
    r = _rectified(cams, rect, _points())
    for v in ("top", "bottom"):
        np.testing.assert_allclose(r[v][:, 0], r["center"][:, 0], atol=1e-3)
    np.testing.assert_allclose(r["left"][:, 1], r["center"][:, 1], atol=1e-3)
    dt = r["top"][:, 1] - r["center"][:, 1]
    db = r["center"][:, 1] - r["bottom"][:, 1]
    np.testing.assert_allclose(dt / db, 40 / 30, rtol=1e-4)


def test_plain_stereo_pair_is_referenced_to_left():
    cams = make_rig({"left": (0, 0, 0), "right": (60, 0, 0)})
    rect = collinear_rectify(cams, "left", SIZE)
    assert rect.positions_m == pytest.approx({"left": 0.0, "right": 0.06})
    r = _rectified(cams, rect, _points())
    np.testing.assert_allclose(r["right"][:, 1], r["left"][:, 1], atol=1e-3)


@pytest.mark.parametrize(
    "centres, match",
    [
        ({"left": (-40, 0, 0), "center": (0, 0, 0), "right": (40, 20, 0)}, "not on one line"),
        ({"left": (0, 0, 0), "center": (0, 0, 0), "right": (0, 0, 0)}, "coincide"),
        ({"left": (40, 0, 0), "center": (0, 0, 0), "right": (-40, 0, 0)}, "swapped"),
        ({"left": (-40, 0, 0), "center": (0, 0, 0), "right": (40, 0, 0), "top": (10, -40, 0)},
         "off perpendicular"),
    ],
)
def test_degenerate_rigs_are_refused(centres, match):
    with pytest.raises(DataError, match=match) as e:
        collinear_rectify(make_rig(centres), "center", SIZE)
    assert "\n" not in str(e.value)


def test_views_that_share_no_area_are_refused():
    cams = make_rig(TRIPLET)
    cams["right"].R = _rot([0, 80, 0]) @ cams["right"].R  # looking sideways
    with pytest.raises(DataError, match="no usable image area"):
        collinear_rectify(cams, "center", SIZE)


def test_rig_order_places_numbered_stops_by_position():
    from calibration.extrinsics import choose_reference
    from rig.views import rig_order

    names = ["right2", "center", "left", "right", "left2", "bottom", "top", "cam0"]
    assert rig_order(names) == ["left2", "left", "center", "right", "right2", "top", "bottom",
                                "cam0"]
    assert choose_reference(["cam0", "cam1", "cam2"]) == "cam1"
    assert choose_reference(["left", "right"]) == "left"


@settings(max_examples=15, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    left_mm=st.floats(10, 80),
    right_mm=st.floats(10, 80),
    yaw=st.floats(-3, 3),
    pitch=st.floats(-3, 3),
    margin=st.floats(0, 0.2),
)
def test_any_collinear_rig_aligns_rows_and_scales_disparity(seed, left_mm, right_mm, yaw, pitch,
                                                            margin):
    d = _rot([0, yaw, pitch]) @ np.array([1.0, 0, 0])
    cams = make_rig({"left": tuple(-left_mm * d), "center": (0, 0, 0),
                     "right": tuple(right_mm * d)}, seed=seed)
    rect = collinear_rectify(cams, "center", (320, 240), margin=margin)
    r = _rectified(cams, rect, _points(60, seed))
    for v in ("left", "right"):
        np.testing.assert_allclose(r[v][:, 1], r["center"][:, 1], atol=2e-3)
    dl = r["left"][:, 0] - r["center"][:, 0]
    dr = r["center"][:, 0] - r["right"][:, 0]
    np.testing.assert_allclose(dl * right_mm, dr * left_mm, rtol=1e-3, atol=2e-3)

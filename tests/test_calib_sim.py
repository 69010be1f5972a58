"""End-to-end calibration on the simulated raw rig: rendered board views of cameras with known
intrinsics, distortion and rotation error → calibration → rectification, checked against the
sim's TRUE cameras and ground truth."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calibration.collinear import rectify_points
from calibration.rectify import Rectifier
from calibration.report import misalignment
from rig.errors import DataError
from tests.calib_sim_helpers import (
    RAW_H,
    RAW_W,
    board_views,
    board_world_points,
    calibrated_collinear_rig,
)


@pytest.fixture(scope="module")
def equal():
    return calibrated_collinear_rig()


@pytest.fixture(scope="module")
def heldout(equal):
    """Board views not used by the calibration (new poses)."""
    rig, board, _ = equal
    dets, _, poses = board_views(rig.raw_cameras, board, 4, seed=99)
    return dets, poses


def test_focal_lengths_within_half_a_percent(equal):
    rig, _, result = equal
    for v, true in rig.raw_cameras.items():
        K = result.calibration.cameras[v].K
        assert abs(K[0, 0] / true.K[0, 0] - 1) < 0.005, v
        assert abs(K[1, 1] / true.K[1, 1] - 1) < 0.005, v
        # principal points are off-centre by up to 15 px in the sim: recovered within 1.5 px
        assert np.allclose(K[:2, 2], true.K[:2, 2], atol=1.5), v
        assert result.calibration.cameras[v].rms_px < 0.2


def test_baselines_recovered_from_metric_board(equal):
    _, _, result = equal
    pos = result.calibration.positions_m
    assert pos["left"] == pytest.approx(-0.040, abs=4e-4)
    assert pos["right"] == pytest.approx(0.040, abs=4e-4)
    assert pos["center"] == 0.0


def test_rectified_board_corners_share_rows(equal, heldout):
    """Held-out board poses: a corner's row is the same in all three rectified views.

    Exact corners (the TRUE raw projection of each board corner, so the detector's own noise is
    left out) must agree within 0.1 px; detected corners carry ~0.06 px of detection noise per
    view, so their differences are checked by the median."""
    rig, board, result = equal
    dets, poses = heldout
    dy = []
    for rvec, tvec in poses:
        r = _true_rectified(result, rig, board, rvec, tvec)
        dy += [np.abs(r[v][:, 1] - r["center"][:, 1]) for v in ("left", "right")]
    dy = np.concatenate(dy)
    assert len(dy) == 2 * 4 * 54
    assert dy.max() < 0.1
    detected = np.concatenate(list(misalignment(result.calibration, dets).values()))
    assert len(detected) == 2 * 4 * 54
    assert np.median(detected) < 0.05
    assert np.percentile(detected, 90) < 0.15


def _true_rectified(result, rig, board, rvec, tvec):
    """Rectified pixels of the board corners in every view, via the TRUE raw projection."""
    X = board_world_points(board, rvec, tvec)
    cal = result.calibration
    return {v: rectify_points(cal.cameras[v].geometry(), result.rectification, v,
                              rig.raw_cameras[v].project(X)) for v in cal.views}


def test_equal_baselines_give_equal_disparities(equal, heldout):
    rig, board, result = equal
    _, poses = heldout
    for rvec, tvec in poses:
        r = _true_rectified(result, rig, board, rvec, tvec)
        d_left = r["left"][:, 0] - r["center"][:, 0]  # I_l(u + D), so u_l − u_c = D
        d_right = r["center"][:, 0] - r["right"][:, 0]  # I_r(u − D)
        assert d_right.min() > 10  # a real disparity, not a degenerate case
        np.testing.assert_allclose(d_left, d_right, atol=0.1)


def test_unequal_baselines_give_proportional_disparities():
    rig, board, result = calibrated_collinear_rig({"left": -30.0, "center": 0.0, "right": 50.0})
    cal = result.calibration
    assert cal.positions_m["left"] == pytest.approx(-0.030, abs=4e-4)
    assert cal.positions_m["right"] == pytest.approx(0.050, abs=4e-4)
    _, _, poses = board_views(rig.raw_cameras, board, 2, seed=98)
    for rvec, tvec in poses:
        r = _true_rectified(result, rig, board, rvec, tvec)
        d_left = r["left"][:, 0] - r["center"][:, 0]
        d_right = r["center"][:, 0] - r["right"][:, 0]
        np.testing.assert_allclose(d_left / d_right, 30.0 / 50.0, rtol=0.01)
        # and the calibrated baselines predict it: D_k = f·b_k/Z with one Z per corner
        ratio = abs(cal.positions_m["left"] / cal.positions_m["right"])
        np.testing.assert_allclose(d_left, ratio * d_right, atol=0.15)


def test_rectified_scene_agrees_with_ground_truth(equal):
    """A raw simulated scene, rectified, against the sim's ground truth moved into the
    rectified frame.

    The ideal render gives the center view's disparity D* for the ideal camera (f*, b*), hence
    each pixel's world point X = Z·K*⁻¹[u, v, 1] with Z = f*·b*/D*. X seen by the TRUE raw center
    camera and mapped by the calibrated rectification gives its rectified center pixel
    (u_c, v_c); its rectified depth is Z_r; the calibration then predicts it in side view k at
    (u_c − f_r·b_k/Z_r, v_c) (b_k signed). Checked twice: geometrically (X through the TRUE raw
    side camera lands there) and photometrically (the rectified images agree there, against a
    zero-disparity control), on non-occluded pixels away from depth edges.
    """
    rig, _, result = equal
    cal = result.calibration
    ideal = rig.render(output="ideal")
    rect = Rectifier(cal)(rig.render(output="raw"))

    cam_i = rig.ideal_cameras["center"]
    D = ideal.gt_disparity
    H, W = D.shape
    vs, us = np.mgrid[0:H:4, 0:W:4]
    d = D[vs, us]
    edges = cv2.dilate((cv2.Laplacian(D, cv2.CV_32F) != 0).astype(np.uint8), np.ones((5, 5)))
    ok = (d > 0) & np.isfinite(d) & (edges[vs, us] == 0)
    for v in ("left", "right"):
        ok &= ~ideal.occlusion[v][vs, us]
    u, vv, d = us[ok].astype(np.float64), vs[ok].astype(np.float64), d[ok].astype(np.float64)
    Z = cam_i.K[0, 0] * rig.cfg.baseline_m / d
    X = np.linalg.solve(cam_i.K, np.stack([u, vv, np.ones_like(u)])).T * Z[:, None]

    raw = {v: rig.raw_cameras[v].project(X) for v in cal.views}
    # Only where the calibration's board views reached in every camera: beyond them (the image
    # corners) the distortion polynomial is extrapolated, errors there say nothing about the
    # rectification geometry (they reach ~1 px in the far corners with these views).
    seen = np.ones(len(X), bool)
    for v, p in raw.items():
        hull = cv2.convexHull(np.concatenate([d.corners for d in result.detections[v].values()]))
        seen &= np.array([cv2.pointPolygonTest(hull, (float(x), float(y)), False) > 0
                          for x, y in p])
    rc = rectify_points(cal.cameras["center"].geometry(), result.rectification, "center",
                        raw["center"])
    Zr = (cal.R_rect @ rig.raw_cameras["center"].to_camera(X).T)[2]
    Wr, Hr = cal.rectified_size

    def sample(img, x, y):
        g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32)
        return cv2.remap(g, x.astype(np.float32).reshape(1, -1), y.astype(np.float32).reshape(1, -1),
                         cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1).ravel()

    centre = sample(rect.images["center"], rc[:, 0], rc[:, 1])
    for v in ("left", "right"):
        Dk = cal.focal_px * cal.positions_m[v] / Zr
        uk = rc[:, 0] - Dk
        sel = seen & (rc[:, 0] > 2) & (rc[:, 1] > 2) & (rc[:, 1] < Hr - 3) & (uk > 2) \
            & (uk < Wr - 3) & (rc[:, 0] < Wr - 3)
        assert sel.sum() > 500
        got = rectify_points(cal.cameras[v].geometry(), result.rectification, v, raw[v][sel])
        assert np.percentile(np.abs(got[:, 1] - rc[sel, 1]), 95) < 0.1, v
        assert np.percentile(np.abs(got[:, 0] - uk[sel]), 95) < 0.15, v

        side = sample(rect.images[v], uk[sel], rc[sel, 1])
        err = np.abs(side - centre[sel])
        control = np.abs(sample(rect.images[v], rc[sel, 0], rc[sel, 1]) - centre[sel])
        assert np.median(err) < 3.0, v  # grey levels of 255
        assert np.median(err) < 0.25 * np.median(control), v


def test_rectifier_output_multiview(equal):
    rig, _, result = equal
    cal = result.calibration
    raw = rig.render(output="raw")
    rect = Rectifier(cal)
    mv = rect(raw)
    W, H = cal.rectified_size
    assert mv.rectified and mv.calibration_id == cal.id and mv.focal_px == cal.focal_px
    assert all(im.shape == (H, W, 3) for im in mv.images.values())
    assert mv.positions_m == cal.positions_m and mv.positions_m["left"] < 0 < mv.positions_m["right"]
    assert mv.scale("left") == pytest.approx(abs(cal.positions_m["left"] / cal.positions_m["right"]))
    # one remap per view with the precomputed fixed-point maps
    m1, m2 = rect.maps["right"]
    assert m1.dtype == np.int16 and m1.shape == (H, W, 2) and m2.shape == (H, W)
    bare = cv2.remap(raw.images["right"], m1, m2, cv2.INTER_LINEAR)
    np.testing.assert_array_equal(mv.images["right"], bare)
    # pooled outputs: never overwritten while held, reused once released
    kept = mv.images["center"].copy()
    held_id = id(mv.images["center"])
    again = rect(raw)
    assert again.images["center"] is not mv.images["center"]
    np.testing.assert_array_equal(mv.images["center"], kept)
    crop = again.images["right"][10:20]  # a view of the array keeps it held too
    del mv
    third = rect(raw)
    assert id(third.images["center"]) == held_id  # the released array is remapped into again
    assert third.images["right"] is not again.images["right"]
    assert crop.base is not None
    unpooled = Rectifier(cal, pool_size=0)
    a, b = unpooled(raw), unpooled(raw)
    assert a.images["center"] is not b.images["center"]


def test_rectifier_refuses_wrong_size_and_missing_view(equal):
    rig, _, result = equal
    raw = rig.render(output="raw")
    rect = Rectifier(result.calibration)
    small = {v: cv2.resize(im, (RAW_W // 2, RAW_H // 2)) for v, im in raw.images.items()}
    with pytest.raises(DataError, match=r"320×180.*640×360"):
        rect(type(raw)(images=small, timestamps_ns=raw.timestamps_ns, positions_m=raw.positions_m))
    two = {v: raw.images[v] for v in ("center", "right")}
    with pytest.raises(DataError, match="missing"):
        rect(type(raw)(images=two, timestamps_ns={}, positions_m={}))


def test_charuco_pair_calibrates_from_partly_seen_boards():
    """ChArUco views matched corner by corner (ids), some corners hidden in one view."""
    from calibration.board import parse_board
    from calibration.pipeline import calibrate_rig
    from tests.calib_sim_helpers import collinear_rig

    board = parse_board("charuco:7x5:40:30:DICT_4X4_50")
    rig = collinear_rig({"center": 0.0, "right": 50.0}, views=("center", "right"))
    dets, _, _ = board_views(rig.raw_cameras, board, 10, seed=5, distance_m=(0.4, 0.9))
    # hide a third of the right view's corners in every other frame (a finger, a glare)
    for i, f in enumerate(sorted(dets["right"])):
        if i % 2 == 0:
            d = dets["right"][f]
            keep = d.ids % 3 != 0
            dets["right"][f] = type(d)(d.ids[keep], d.corners[keep])
    res = calibrate_rig(board, dets, {v: (RAW_W, RAW_H) for v in dets}, (480, 270))
    cal = res.calibration
    assert cal.positions_m["right"] == pytest.approx(0.050, abs=5e-4)
    for v, true in rig.raw_cameras.items():
        assert cal.cameras[v].K[0, 0] == pytest.approx(true.K[0, 0], rel=0.005)
    assert np.median(misalignment(cal, res.detections)["right"]) < 0.05

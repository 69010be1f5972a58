"""Moving-eye calibration: one camera on a rail, a static board swept by every stop."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calibration.board import BoardDetector, parse_board
from calibration.collinear import rectify_points
from calibration.pipeline import calibrate_rig
from capture.sim.board import random_board_poses, render_board
from capture.sim.cameras import SimCamera
from rig.errors import DataError
from tests.calib_sim_helpers import RAW_H, RAW_W, board_world_points, collinear_rig

STOPS_MM = {"left": -35.0, "center": 0.0, "right": 45.0}


def _rail_rig():
    """The sim's raw center camera (own K, distortion, rotation error) at three stops along a
    rail that is 1.5° (yaw) and 0.7° (pitch) off the camera's x axis."""
    cam = collinear_rig().raw_cameras["center"]
    R_dev, _ = cv2.Rodrigues(np.deg2rad([0.0, 1.5, 0.7]))
    rail = R_dev @ np.array([1.0, 0.0, 0.0])  # world frame
    stops = {v: SimCamera(v, cam.K, cam.dist, cam.R, -cam.R @ (s / 1000 * rail), RAW_W, RAW_H)
             for v, s in STOPS_MM.items()}
    return stops, cam.R @ rail  # rail direction in the camera frame


def _sweeps(stops, board, n, seed):
    poses = random_board_poses(n, seed, cameras=stops, kind=board.kind, cols=board.cols,
                               rows=board.rows, square_m=board.square_m, distance_m=(0.35, 0.9))
    det = BoardDetector(board)
    dets = {v: {} for v in stops}
    for i, (rvec, tvec) in enumerate(poses):
        for v, cam in stops.items():
            d = det.detect(render_board(cam, board.kind, board.cols, board.rows, board.square_m,
                                        rvec, tvec))
            if d is not None:
                dets[v][f"{i:03d}"] = d
    return dets, poses


@pytest.fixture(scope="module")
def calibrated():
    stops, rail_cam = _rail_rig()
    board = parse_board("checkerboard:9x6:30")
    dets, poses = _sweeps(stops, board, 10, seed=3)
    res = calibrate_rig(board, dets, {v: (RAW_W, RAW_H) for v in stops}, (480, 270),
                        rig_kind="moving-eye")
    return stops, rail_cam, board, res, dets, poses


def test_stop_positions_and_rail_direction(calibrated):
    stops, rail_cam, _, res, _, _ = calibrated
    cal = res.calibration
    assert cal.rig_kind == "moving-eye"
    for v, s in STOPS_MM.items():
        assert cal.positions_m[v] * 1000 == pytest.approx(s, abs=0.3)
    d = np.asarray(cal.extra["rail_direction"])
    angle = np.degrees(np.arccos(np.clip(d @ rail_cam, -1, 1)))
    assert angle < 0.3
    # one camera: every stop shares K and distortion, and the truth is recovered
    K = cal.cameras["center"].K
    assert all(np.array_equal(cal.cameras[v].K, K) for v in stops)
    assert K[0, 0] == pytest.approx(stops["center"].K[0, 0], rel=0.005)


def test_rectified_rows_align_across_stops(calibrated):
    stops, _, board, res, _, _ = calibrated
    cal = res.calibration
    for rvec, tvec in random_board_poses(3, 77, cameras=stops, cols=9, rows=6, square_m=0.03):
        X = board_world_points(board, rvec, tvec)
        r = {v: rectify_points(cal.cameras[v].geometry(), res.rectification, v,
                               stops[v].project(X)) for v in stops}
        for v in ("left", "right"):
            assert np.abs(r[v][:, 1] - r["center"][:, 1]).max() < 0.1
        dl = r["left"][:, 0] - r["center"][:, 0]
        dr = r["center"][:, 0] - r["right"][:, 0]
        np.testing.assert_allclose(dl / dr, 35 / 45, rtol=0.01)


def test_board_moved_during_a_sweep_is_refused(calibrated):
    stops, _, board, _, dets, poses = calibrated
    rvec, tvec = poses[2]
    bumped = render_board(stops["right"], board.kind, board.cols, board.rows, board.square_m,
                          rvec + np.deg2rad([0, 0, 2.0]), tvec)  # knocked mid-sweep
    dets = {v: dict(d) for v, d in dets.items()}
    dets["right"]["002"] = BoardDetector(board).detect(bumped)
    with pytest.raises(DataError, match=r"frame '002'.*must not move") as e:
        calibrate_rig(board, dets, {v: (RAW_W, RAW_H) for v in stops}, (480, 270),
                      rig_kind="moving-eye")
    assert "\n" not in str(e.value)


def test_report_shows_rail_and_row_alignment(calibrated):
    from calibration.report import build_report, format_report

    _, rail_cam, _, res, _, _ = calibrated
    rep = build_report(res.calibration, res.detections)
    assert np.degrees(np.arccos(np.dot(rep.rail_direction, rail_cam))) < 0.3
    assert all(s < 1.0 for s in rep.stop_spread_mm.values())  # one board pose: ~0.3 mm noise
    assert rep.stop_spread_mm["center"] == pytest.approx(0.0, abs=1e-9)
    assert rep.baseline_ratios["left"] == pytest.approx(35 / 45, rel=0.01)
    assert rep.misalignment_median_px["right"] < 0.05
    text = format_report(rep)
    assert "rail direction" in text and "moving-eye" in text

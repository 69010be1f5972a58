"""Calibration boards rendered through the TRUE raw cameras land where the true model says."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from capture.sim import SimConfig, SimRig, board_object_points, random_board_poses, render_board
from capture.sim.board import board_outline_world, charuco_board
from rig.errors import ConfigError, RigdError

BOARD = ("checkerboard", 9, 6, 0.025)


@pytest.fixture(scope="module")
def raw_cameras():
    # a smaller raw sensor than the default keeps the detector fast; same model otherwise
    return SimRig(SimConfig(seed=21, n_surfaces=0, raw_width=640, raw_height=360)).raw_cameras


def _world(obj: np.ndarray, rvec, tvec) -> np.ndarray:
    R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))
    return obj @ R.T + tvec


def test_checkerboard_object_points_order():
    obj = board_object_points("checkerboard", 4, 3, 0.02)
    assert obj.shape == (12, 3) and np.all(obj[:, 2] == 0)
    assert np.allclose(obj[1], [0.02, 0, 0]) and np.allclose(obj[4], [0, 0.02, 0])  # x fastest
    ch = board_object_points("charuco", 5, 4, 0.03)
    assert ch.shape == (12, 3) and np.allclose(ch[0], [0.03, 0.03, 0])


def test_checkerboard_corners_match_true_raw_projection(raw_cameras):
    kind, cols, rows, sq = BOARD
    obj = board_object_points(kind, cols, rows, sq)
    poses = random_board_poses(2, seed=3, cameras=raw_cameras, kind=kind, cols=cols, rows=rows,
                               square_m=sq)
    errors = []
    for rvec, tvec in poses:
        uv_true = None
        for cam in raw_cameras.values():
            img = render_board(cam, kind, cols, rows, sq, rvec, tvec)
            assert img.shape == (cam.height, cam.width, 3) and img.dtype == np.uint8
            grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
            found, corners = cv2.findChessboardCornersSB(grey, (cols, rows),
                                                         flags=cv2.CALIB_CB_ACCURACY)
            assert found, f"board not detected in {cam.name}"
            corners = corners.reshape(-1, 2)
            uv_true = cam.project(_world(obj, rvec, tvec))
            # the detector may start from either end of the board: match by nearest corner
            d = np.linalg.norm(corners[:, None] - uv_true[None], axis=2)
            assert len(set(d.argmin(axis=1))) == len(obj)
            errors.append(d.min(axis=1))
    err = np.concatenate(errors)
    assert np.median(err) < 0.3 and np.percentile(err, 95) < 0.6


def test_distortion_matters_for_board_corners(raw_cameras):
    # projecting without the distortion model misses the rendered corners by far more
    kind, cols, rows, sq = BOARD
    cam = max(raw_cameras.values(), key=lambda c: abs(c.dist[0]))
    (rvec, tvec), = random_board_poses(1, seed=5, cameras=raw_cameras)
    grey = cv2.cvtColor(render_board(cam, kind, cols, rows, sq, rvec, tvec), cv2.COLOR_RGB2GRAY)
    found, corners = cv2.findChessboardCornersSB(grey, (cols, rows), flags=cv2.CALIB_CB_ACCURACY)
    assert found
    X = _world(board_object_points(kind, cols, rows, sq), rvec, tvec)
    Xc = cam.to_camera(X)
    pinhole = (Xc @ cam.K.T)[:, :2] / Xc[:, 2:3]
    corners = corners.reshape(-1, 2)
    d_pin = np.linalg.norm(corners[:, None] - pinhole[None], axis=2).min(axis=1)
    d_true = np.linalg.norm(corners[:, None] - cam.project(X)[None], axis=2).min(axis=1)
    assert np.percentile(d_pin, 90) > 1.0
    assert np.percentile(d_pin, 90) > 4 * np.percentile(d_true, 90)


def test_charuco_renders_detectably_with_true_corner_ids(raw_cameras):
    cols, rows, sq, marker = 7, 5, 0.035, 0.026
    board = charuco_board(cols, rows, sq, marker)
    detector = cv2.aruco.CharucoDetector(board)
    obj = board_object_points("charuco", cols, rows, sq)
    # near enough that the markers' bits span a few pixels on this small sensor
    poses = random_board_poses(2, seed=9, cameras=raw_cameras, kind="charuco", cols=cols,
                               rows=rows, square_m=sq, distance_m=(0.35, 0.7))
    for rvec, tvec in poses:
        for cam in raw_cameras.values():
            img = render_board(cam, "charuco", cols, rows, sq, rvec, tvec, marker_m=marker)
            corners, ids, _, marker_ids = detector.detectBoard(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY))
            assert ids is not None and len(ids) >= 0.8 * len(obj), f"{cam.name}: {ids}"
            uv_true = cam.project(_world(obj, rvec, tvec))[ids.ravel()]
            err = np.linalg.norm(corners.reshape(-1, 2) - uv_true, axis=1)
            assert np.median(err) < 0.3


def test_random_board_poses_visible_varied_and_deterministic(raw_cameras):
    kind, cols, rows, sq = BOARD
    poses = random_board_poses(12, seed=1, cameras=raw_cameras)
    again = random_board_poses(12, seed=1, cameras=raw_cameras)
    other = random_board_poses(12, seed=2, cameras=raw_cameras)
    assert all(np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) for a, b in zip(poses, again, strict=True))
    assert not np.allclose(poses[0][1], other[0][1])
    normals, depths = [], []
    for rvec, tvec in poses:
        outline = board_outline_world(kind, cols, rows, sq, rvec, tvec)
        for cam in raw_cameras.values():
            uv = cam.project(outline)
            assert (uv >= 0).all() and (uv[:, 0] < cam.width).all() and (uv[:, 1] < cam.height).all()
        R, _ = cv2.Rodrigues(rvec)
        normals.append(R[:, 2])
        depths.append(outline[:, 2].mean())
    tilt = np.rad2deg(np.arccos(np.clip(np.array(normals)[:, 2], -1, 1)))
    assert tilt.max() <= 35 * np.sqrt(2) + 1 and tilt.max() > 15  # varied, bounded tilts
    assert np.ptp(depths) > 0.2


@pytest.mark.parametrize("call, exc", [
    (lambda c: render_board(c, "circles", 9, 6, 0.02, np.zeros(3), [0, 0, 1.0]), ConfigError),
    (lambda c: render_board(c, "checkerboard", 1, 6, 0.02, np.zeros(3), [0, 0, 1.0]), ConfigError),
    (lambda c: render_board(c, "checkerboard", 9, 6, -0.02, np.zeros(3), [0, 0, 1.0]), ConfigError),
    (lambda c: render_board(c, "charuco", 5, 4, 0.03, np.zeros(3), [0, 0, 1.0], marker_m=0.05),
     ConfigError),
    (lambda c: render_board(c, "charuco", 5, 4, 0.03, np.zeros(3), [0, 0, 1.0],
                            dictionary="DICT_9X9_1"), ConfigError),
    (lambda c: render_board(c, "checkerboard", 9, 6, 0.02, np.zeros(3), [0, 0, -1.0]), RigdError),
    (lambda c: random_board_poses(2, 0, cameras=c, square_m=0.2, max_tries=20), RigdError),
])
def test_bad_board_input_raises_one_line(raw_cameras, call, exc):
    with pytest.raises(exc) as e:
        call(raw_cameras["center"])
    msg = str(e.value)
    assert "\n" not in msg and "expected" in msg

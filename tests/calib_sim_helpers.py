"""Shared fixtures of the calibration tests: simulated raw rigs and rendered board views.

``collinear_rig`` keeps the sim's TRUE raw cameras (own K, distortion, 0.5–1° rotation error)
but puts their centres exactly on the x axis: three centres that are *not* collinear leave a
depth-dependent row parallax that no rectification can remove (a 1 mm offset at 0.5 m is about a
pixel), so "rows aligned within 0.1 px" is only a fair test of a rig that is collinear.
"""

from __future__ import annotations

import numpy as np

from calibration.board import BoardDetector, BoardSpec
from capture.sim.board import random_board_poses, render_board
from capture.sim.cameras import SimCamera
from capture.sim.config import SimConfig
from capture.sim.rig import SimRig

RAW_W, RAW_H = 640, 360


def collinear_rig(positions_mm: dict[str, float] | None = None, seed: int = 3,
                  views=("left", "center", "right")) -> SimRig:
    """A raw sim rig whose camera centres lie on the world x axis at ``positions_mm``."""
    positions_mm = positions_mm or {"left": -40.0, "center": 0.0, "right": 40.0}
    rig = SimRig(SimConfig(output="raw", raw_width=RAW_W, raw_height=RAW_H, width=RAW_W,
                           height=RAW_H, views=tuple(views), n_surfaces=4, seed=seed,
                           supersample=1))
    for v, c in list(rig.raw_cameras.items()):
        centre = np.array([positions_mm[v] / 1000.0, 0.0, 0.0])
        rig.raw_cameras[v] = SimCamera(v, c.K, c.dist, c.R, -c.R @ centre, c.width, c.height)
    return rig


def board_views(cameras: dict[str, SimCamera], board: BoardSpec, n: int, seed: int,
                distance_m=(0.35, 0.9)):
    """Render ``n`` random board poses through every camera and detect them.

    Returns (detections view → frame → BoardDetection, images view → frame → RGB, poses)."""
    poses = random_board_poses(n, seed, cameras=cameras, kind=board.kind, cols=board.cols,
                               rows=board.rows, square_m=board.square_m, distance_m=distance_m)
    det = BoardDetector(board)
    detections = {v: {} for v in cameras}
    images = {v: {} for v in cameras}
    for i, (rvec, tvec) in enumerate(poses):
        for v, cam in cameras.items():
            im = render_board(cam, board.kind, board.cols, board.rows, board.square_m, rvec, tvec,
                              marker_m=board.marker_m,
                              dictionary=board.dictionary or "DICT_4X4_50")
            images[v][f"{i:03d}"] = im
            d = det.detect(im)
            if d is not None:
                detections[v][f"{i:03d}"] = d
    return detections, images, poses


def board_world_points(board: BoardSpec, rvec, tvec) -> np.ndarray:
    """(N, 3) world positions of the board's corners (board → world pose)."""
    import cv2

    R, _ = cv2.Rodrigues(np.asarray(rvec, np.float64))
    return board.object_points().astype(np.float64) @ R.T + np.asarray(tvec, np.float64)


_CACHE: dict = {}


def collinear_board_views(positions_mm: dict[str, float] | None = None, n_views: int = 12,
                          seed: int = 0):
    """(rig, board, detections, images, poses) of a 9×6 checkerboard (30 mm) in ``n_views``
    random poses seen by a collinear raw sim rig; cached for the session (rendering dominates
    the calibration tests' time)."""
    from calibration.board import parse_board

    key = ("views", tuple(sorted((positions_mm or {}).items())), n_views, seed)
    if key not in _CACHE:
        board = parse_board("checkerboard:9x6:30")
        rig = collinear_rig(positions_mm)
        dets, images, poses = board_views(rig.raw_cameras, board, n_views, seed=seed)
        _CACHE[key] = (rig, board, dets, images, poses)
    return _CACHE[key]


def calibrated_collinear_rig(positions_mm: dict[str, float] | None = None, n_views: int = 12,
                             size=(480, 270)):
    """(rig, board, CalibrationResult) of a collinear raw sim rig calibrated from ``n_views``
    rendered 9×6 checkerboard views; cached for the session."""
    from calibration.pipeline import calibrate_rig

    key = ("calib", tuple(sorted((positions_mm or {}).items())), n_views, tuple(size))
    if key not in _CACHE:
        rig, board, dets, _, _ = collinear_board_views(positions_mm, n_views)
        result = calibrate_rig(board, dets, {v: (RAW_W, RAW_H) for v in dets}, size)
        _CACHE[key] = (rig, board, result)
    return _CACHE[key]

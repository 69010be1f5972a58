"""Calibration boards (checkerboard, ChArUco) rendered through simulated cameras.

Board frames follow OpenCV's calibration code, so that ``board_object_points`` can be handed
straight to cv2.calibrateCamera together with the detector's corners:

- ``checkerboard``: ``cols × rows`` INNER corners ((cols+1) × (rows+1) squares, top-left square
  black, one square of white margin around); origin at the first inner corner, x along a row,
  y down the rows, z into the board (away from a camera that faces it).
- ``charuco``: ``cols × rows`` SQUARES (cv2.aruco.CharucoBoard, its (cols−1)·(rows−1) inner
  corners in the detector's id order); origin at the outer top-left corner of the squares.

A pose (rvec, tvec) maps board → world (world = ideal center camera), ``X_w = R(rvec)·X_b + tvec``.
"""

from __future__ import annotations

from collections.abc import Iterable

import cv2
import numpy as np

from capture.sim.cameras import SimCamera, make_ideal_cameras
from capture.sim.config import SimConfig
from capture.sim.render import render_plane_texture
from rig.errors import ConfigError, RigdError

KINDS = ("checkerboard", "charuco")
MARGIN_SQUARES = 1.0  # white quiet zone around the squares, in squares
BOARD_SUPERSAMPLE = 3  # boards have sharp edges and are cheap (one plane): anti-alias more


def _check(kind: str, cols: int, rows: int, square_m: float) -> None:
    if kind not in KINDS:
        raise ConfigError(f"board kind: expected one of {list(KINDS)}, got {kind!r}")
    for name, v in (("cols", cols), ("rows", rows)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 2:
            raise ConfigError(f"board {name}: expected an integer >= 2, got {v!r}")
    if not (isinstance(square_m, (int, float)) and np.isfinite(square_m) and square_m > 0):
        raise ConfigError(f"board square_m: expected a positive length in m, got {square_m!r}")


def _dictionary(name: str):
    if not name.startswith("DICT_") or not hasattr(cv2.aruco, name):
        raise ConfigError(f"board dictionary: expected a cv2.aruco name like 'DICT_4X4_50', got {name!r}")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


def charuco_board(cols: int, rows: int, square_m: float, marker_m: float | None = None,
                  dictionary: str = "DICT_4X4_50"):
    """The cv2.aruco.CharucoBoard of ``cols × rows`` squares (marker default: 0.75 square)."""
    _check("charuco", cols, rows, square_m)
    marker = 0.75 * square_m if marker_m is None else float(marker_m)
    if not 0 < marker < square_m:
        raise ConfigError(f"board marker_m: expected in (0, square_m={square_m}), got {marker_m!r}")
    return cv2.aruco.CharucoBoard((int(cols), int(rows)), float(square_m), marker,
                                  _dictionary(dictionary))


def board_object_points(kind: str, cols: int, rows: int, square_m: float) -> np.ndarray:
    """(N, 3) float64 inner-corner coordinates in the board frame (m), z = 0, row-major.

    checkerboard: N = cols·rows; charuco: N = (cols−1)·(rows−1), index = ChArUco corner id.
    """
    _check(kind, cols, rows, square_m)
    if kind == "checkerboard":
        ys, xs = np.mgrid[0:rows, 0:cols]
        pts = np.stack([xs.ravel(), ys.ravel(), np.zeros(cols * rows)], axis=1) * square_m
        return pts.astype(np.float64)
    board = charuco_board(cols, rows, square_m)
    return np.asarray(board.getChessboardCorners(), dtype=np.float64).reshape(-1, 3)


def _board_extent(kind: str, cols: int, rows: int, square_m: float):
    """(x0, y0, width, height) of the white board incl. margin, in board-frame metres."""
    nx, ny = (cols + 1, rows + 1) if kind == "checkerboard" else (cols, rows)
    first = -square_m if kind == "checkerboard" else 0.0  # squares' top-left in the board frame
    m = MARGIN_SQUARES * square_m
    return first - m, first - m, nx * square_m + 2 * m, ny * square_m + 2 * m


def board_texture(kind: str, cols: int, rows: int, px_per_square: int,
                  marker_m: float | None = None, square_m: float = 1.0,
                  dictionary: str = "DICT_4X4_50") -> np.ndarray:
    """(H, W, 3) uint8 RGB image of the whole board incl. margin, exactly px_per_square per square.

    Square edges fall on texel boundaries, so bilinear sampling puts them at the right place.
    """
    p = int(px_per_square)
    mp = int(round(MARGIN_SQUARES * p))
    if kind == "checkerboard":
        nx, ny = cols + 1, rows + 1
        cells = (np.add.outer(np.arange(ny), np.arange(nx)) % 2 == 1)  # top-left black
        squares = np.where(np.kron(cells, np.ones((p, p), bool)), 255, 0).astype(np.uint8)
        img = np.full((ny * p + 2 * mp, nx * p + 2 * mp), 255, np.uint8)
        img[mp:mp + ny * p, mp:mp + nx * p] = squares
    else:
        board = charuco_board(cols, rows, square_m, marker_m, dictionary)
        img = board.generateImage((cols * p + 2 * mp, rows * p + 2 * mp), marginSize=mp,
                                  borderBits=1)
    # print-like contrast (paper is not 255, toner is not 0)
    img = (img.astype(np.float32) * (215.0 / 255.0) + 20.0).astype(np.uint8)
    return np.repeat(img[..., None], 3, axis=2)


def _pose_matrix(rvec, tvec) -> tuple[np.ndarray, np.ndarray]:
    R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3))
    return R, np.asarray(tvec, dtype=np.float64).reshape(3)


def board_outline_world(kind: str, cols: int, rows: int, square_m: float, rvec, tvec) -> np.ndarray:
    """(4, 3) world corners of the whole board (margin included)."""
    x0, y0, w, h = _board_extent(kind, cols, rows, square_m)
    R, t = _pose_matrix(rvec, tvec)
    local = np.array([[x0, y0, 0], [x0 + w, y0, 0], [x0 + w, y0 + h, 0], [x0, y0 + h, 0]])
    return local @ R.T + t


def render_board(camera: SimCamera, kind: str, cols: int, rows: int, square_m: float, rvec, tvec,
                 marker_m: float | None = None, dictionary: str = "DICT_4X4_50",
                 background: np.ndarray | None = None) -> np.ndarray:
    """Render a board at pose (rvec, tvec) (board → world) through ``camera``.

    Returns (camera.height, camera.width, 3) uint8 RGB; lens distortion of ``camera`` included.
    background: (H, W, 3) uint8 image behind the board (default: mid grey).
    """
    _check(kind, cols, rows, square_m)
    R, t = _pose_matrix(rvec, tvec)
    outline = board_outline_world(kind, cols, rows, square_m, rvec, tvec)
    z = camera.to_camera(outline)[:, 2]
    if np.any(z <= 1e-3):
        raise RigdError(f"render_board: expected the board in front of camera {camera.name!r} "
                        f"(corner depths > 0), got depths {np.round(z, 3).tolist()} m; "
                        "move the board (tvec) in front of the rig")
    # about one texel per supersampled pixel where the board is nearest
    f = float(max(camera.K[0, 0], camera.K[1, 1]))
    p = int(np.clip(np.ceil(BOARD_SUPERSAMPLE * f * square_m / z.min()), 8, 320))
    tex = board_texture(kind, cols, rows, p, marker_m, square_m, dictionary)
    x0, y0, w, h = _board_extent(kind, cols, rows, square_m)
    # the texture's exact metric size follows from its pixel size (margin rounded to pixels)
    w_tex, h_tex = tex.shape[1] * square_m / p, tex.shape[0] * square_m / p
    mp = round(MARGIN_SQUARES * p) * square_m / p
    first = -square_m if kind == "checkerboard" else 0.0
    origin = t + R @ np.array([first - mp, first - mp, 0.0])
    rv, _ = cv2.Rodrigues(R)
    if background is None:
        background = (110, 110, 110)
    return render_plane_texture(camera, tex, rv, origin, (w_tex, h_tex), background,
                                BOARD_SUPERSAMPLE)


def _as_list(cameras) -> list[SimCamera]:
    if cameras is None:
        return list(make_ideal_cameras(SimConfig()).values())
    if isinstance(cameras, SimCamera):
        return [cameras]
    if isinstance(cameras, dict):
        return list(cameras.values())
    return list(cameras)


def random_board_poses(n: int, seed: int, distance_m=(0.4, 1.2),
                       cameras: SimCamera | dict | Iterable[SimCamera] | None = None,
                       kind: str = "checkerboard", cols: int = 9, rows: int = 6,
                       square_m: float = 0.025, max_tilt_deg: float = 35.0,
                       margin_px: float = 12.0, max_tries: int = 2000) -> list[tuple[np.ndarray, np.ndarray]]:
    """n board poses (rvec (3,), tvec (3,)) board → world, with the whole board (margin
    included) at least ``margin_px`` inside every camera in ``cameras`` (default: the ideal
    cameras of SimConfig()) — pass a rig's ``raw_cameras`` for raw calibration.

    Tilts about x and y are uniform in ±max_tilt_deg (in-plane roll ±20°) and the board centre is
    spread over the common field of view, so that a calibration is well conditioned.
    Deterministic from ``seed``. Raises RigdError if the board cannot fit.
    """
    _check(kind, cols, rows, square_m)
    lo, hi = float(distance_m[0]), float(distance_m[1])
    if not 0 < lo <= hi:
        raise ConfigError(f"random_board_poses distance_m: expected 0 < near <= far, got {distance_m!r}")
    cams = _as_list(cameras)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 7]))
    x0, y0, w, h = _board_extent(kind, cols, rows, square_m)
    centre_local = np.array([x0 + w / 2, y0 + h / 2, 0.0])
    poses: list[tuple[np.ndarray, np.ndarray]] = []
    tries = 0
    while len(poses) < n:
        tries += 1
        if tries > max_tries * max(n, 1):
            raise RigdError(
                f"random_board_poses: expected poses with the board inside every camera, could not fit a {cols}x{rows} {kind} of {square_m} m squares "
                f"in all {len(cams)} cameras at {distance_m} m; use a smaller board or farther range"
            )
        z = rng.uniform(lo, hi)
        tilt = np.deg2rad(max_tilt_deg)
        Rx, _ = cv2.Rodrigues(np.array([rng.uniform(-tilt, tilt), 0.0, 0.0]))
        Ry, _ = cv2.Rodrigues(np.array([0.0, rng.uniform(-tilt, tilt), 0.0]))
        Rz, _ = cv2.Rodrigues(np.array([0.0, 0.0, rng.uniform(-0.35, 0.35)]))
        R = Rx @ Ry @ Rz
        # centre anywhere in a ±0.35·z × ±0.22·z window (most of the view at these distances)
        centre = np.array([rng.uniform(-0.35, 0.35) * z, rng.uniform(-0.22, 0.22) * z, z])
        tvec = centre - R @ centre_local
        rvec, _ = cv2.Rodrigues(R)
        rvec = rvec.reshape(3)
        outline = board_outline_world(kind, cols, rows, square_m, rvec, tvec)
        if _visible(cams, outline, margin_px):
            poses.append((rvec, tvec))
    return poses


def _visible(cams: list[SimCamera], outline: np.ndarray, margin_px: float) -> bool:
    # sample the outline's edges too: with lens distortion straight edges bow outwards
    s = np.linspace(0.0, 1.0, 9)[:, None]
    pts = np.concatenate([outline[i] * (1 - s) + outline[(i + 1) % 4] * s for i in range(4)])
    for cam in cams:
        if np.any(cam.to_camera(pts)[:, 2] <= 0.05):
            return False
        uv = cam.project(pts)
        if (uv.min(axis=0) < margin_px).any() or (uv[:, 0].max() > cam.width - 1 - margin_px) \
                or (uv[:, 1].max() > cam.height - 1 - margin_px):
            return False
    return True

"""Collinear rectification of N ≥ 2 cameras onto one image plane (pure geometry, no I/O).

Given calibrated cameras (K, dist, world→camera R, centre C, image size) it finds

- one common rotation ``R_rect`` (world → rectified) whose x-axis is the direction of the
  least-squares line through *all* camera centres (the first right singular vector of the
  centred centres; a cross rig's y-axis likewise from the top–center–bottom line), its z-axis the
  cameras' mean optical axis made orthogonal to x;
- one shared camera matrix ``K`` for every rectified view, so that a scene point at rectified
  depth Z lands on the same row in every view and its disparity from the reference to view k is
  ``f·b_k / Z`` — proportional to the signed baseline b_k (equal baselines ⇒ equal disparities);
- per view the OpenCV rectification rotation ``R_k = R_rect · R_camᵀ`` (camera k → rectified) and
  projection ``P_k = K·[I | −R_rect (C_k − C_ref)]``;
- the largest axis-aligned rectangle valid in all views, minus a margin, cut to the working
  aspect ratio (square pixels) and scaled to the working size — all folded into ``K``, so that
  ``cv2.initUndistortRectifyMap(K_k, dist_k, R_k, K, size)`` does undistort + rectify + crop +
  resize at once.

Why a fitted line and not a pair: with three or more centres that are not exactly collinear no
rotation aligns every pair; the least-squares axis spreads the unavoidable residual (reported as
``offaxis_m``) over all views instead of dumping it on the views the pair left out.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from rig.errors import DataError

VERTICAL = ("top", "bottom")
#: Largest distance of a centre from the fitted line, as a fraction of the rig's span (4 mm on
#: an 80 mm rig: already ~4 px of row parallax at 1 m for f = 1000 px).
MAX_OFFLINE_FRACTION = 0.05
#: Largest deviation of a cross rig's vertical line from perpendicular to the horizontal one.
MAX_CROSS_ANGLE_DEG = 3.0
#: Expected side of the reference for the standard names: −1 left/top, +1 right/bottom.
_SIDE = {"left": -1, "right": 1, "top": -1, "bottom": 1}
_UNDISTORT_CRIT = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 50, 1e-9)


@dataclass
class CameraGeometry:
    """One calibrated camera. K: (3, 3) px. dist: (5,) k1 k2 p1 p2 k3. R: (3, 3) world→camera.
    center_m: (3,) camera centre in the world (m). image_size: (width, height) px."""

    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    center_m: np.ndarray
    image_size: tuple[int, int]


@dataclass
class CollinearRectification:
    """The result. All views share ``K`` and ``size`` (width, height) px.

    R_rect: (3, 3) world → rectified frame. rotations: view → (3, 3) camera → rectified (the R of
    cv2.initUndistortRectifyMap). projections: view → (3, 4) P. positions_m: view → signed
    baseline from the reference along its axis (m; left/top < 0). axes: view → "x" or "y".
    crop: (x, y, width, height) of the valid rectangle in the unscaled rectified plane (px at
    focal ``focal_unscaled``, principal point at the origin). offaxis_m: view → distance of the
    centre from its rig axis through the reference (m), which rectification cannot remove.
    """

    R_rect: np.ndarray
    K: np.ndarray
    size: tuple[int, int]
    rotations: dict[str, np.ndarray]
    projections: dict[str, np.ndarray]
    positions_m: dict[str, float]
    axes: dict[str, str]
    crop: tuple[float, float, float, float]
    focal_unscaled: float
    reference: str
    offaxis_m: dict[str, float] = field(default_factory=dict)

    @property
    def focal_px(self) -> float:
        return float(self.K[0, 0])


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def rig_axis(centres: dict[str, np.ndarray], what: str) -> np.ndarray:
    """Unit direction of the least-squares line through (≥ 2) camera centres, or DataError when
    they coincide or do not lie on a line. ``what`` names the rig line in messages."""
    names = list(centres)
    P = np.stack([np.asarray(centres[n], np.float64) for n in names])
    mean = P.mean(axis=0)
    _, s, vt = np.linalg.svd(P - mean)
    d = vt[0]
    along = (P - mean) @ d
    span = float(along.max() - along.min())
    if span < 1e-6:
        raise DataError(
            f"{what}: the camera centres of {names} coincide (spread {span * 1000:.4f} mm); "
            f"the views need a baseline; check the extrinsic calibration or the rail stops"
        )
    perp = np.linalg.norm((P - mean) - np.outer(along, d), axis=1)
    worst = int(np.argmax(perp))
    if perp[worst] > MAX_OFFLINE_FRACTION * span:
        raise DataError(
            f"{what}: the camera centres are not on one line: {names[worst]!r} is "
            f"{perp[worst] * 1000:.1f} mm off the line fitted through {names} (span "
            f"{span * 1000:.1f} mm, allowed {MAX_OFFLINE_FRACTION:.0%}); collinear rectification "
            f"needs the cameras on one line — fix the mount or the calibration views"
        )
    return d


def _rectified_rotation(cams: dict[str, CameraGeometry], reference: str):
    horizontal = [v for v in cams if v not in VERTICAL]
    vertical = [v for v in cams if v in VERTICAL]
    cam_x = _unit(sum(c.R[0] for c in cams.values()))  # mean camera axes in the world frame
    cam_y = _unit(sum(c.R[1] for c in cams.values()))
    cam_z = _unit(sum(c.R[2] for c in cams.values()))
    if vertical and reference not in horizontal:
        raise DataError(f"cross rig: the reference view {reference!r} must be on both lines")
    if len(horizontal) >= 2:
        x = rig_axis({v: cams[v].center_m for v in horizontal}, "horizontal rig line")
        x = x if x @ cam_x > 0 else -x  # rectified x must point to the images' right
        if vertical:
            yv = rig_axis({v: cams[v].center_m for v in vertical + [reference]},
                          "vertical rig line")
            angle = np.degrees(np.arcsin(min(1.0, abs(float(yv @ x)))))
            if angle > MAX_CROSS_ANGLE_DEG:
                raise DataError(
                    f"cross rig: the vertical line is {angle:.1f}° off perpendicular to the "
                    f"horizontal one (allowed {MAX_CROSS_ANGLE_DEG}°); one rotation cannot "
                    f"rectify both — realign the top/bottom cameras"
                )
            y = _unit(yv - (yv @ x) * x)
            y = y if y @ cam_y > 0 else -y
            z = np.cross(x, y)
        else:
            z = _unit(cam_z - (cam_z @ x) * x)
            y = np.cross(z, x)
    elif vertical:
        y = rig_axis({v: cams[v].center_m for v in vertical + [reference]}, "vertical rig line")
        y = y if y @ cam_y > 0 else -y
        z = _unit(cam_z - (cam_z @ y) * y)
        x = np.cross(y, z)
    else:
        raise DataError(f"rectification needs at least two views, got {sorted(cams)}")
    return np.stack([x, y, z]), set(vertical)


def _border_points(w: int, h: int, n: int = 48) -> dict[str, np.ndarray]:
    """Pixel-centre points along the four raw image edges: side → (n, 2)."""
    xs = np.linspace(0, w - 1, n)
    ys = np.linspace(0, h - 1, n)
    return {
        "left": np.stack([np.zeros(n), ys], 1), "right": np.stack([np.full(n, w - 1.0), ys], 1),
        "top": np.stack([xs, np.zeros(n)], 1), "bottom": np.stack([xs, np.full(n, h - 1.0)], 1),
    }


def _to_rectified(cam: CameraGeometry, R_k: np.ndarray, K0: np.ndarray, uv: np.ndarray):
    pts = np.asarray(uv, np.float64).reshape(-1, 1, 2)
    out = cv2.undistortPoints(pts, cam.K, cam.dist, None, R_k, K0, _UNDISTORT_CRIT)
    return out.reshape(-1, 2)


def _to_raw(cam: CameraGeometry, R_k: np.ndarray, K0: np.ndarray, uv: np.ndarray):
    """Rectified-plane points (pixels of K0) → raw pixels of the camera (with distortion)."""
    rays = np.linalg.solve(K0, np.vstack([np.asarray(uv, np.float64).T, np.ones(len(uv))]))
    rays_cam = (R_k.T @ rays).T
    proj, _ = cv2.projectPoints(rays_cam, np.zeros(3), np.zeros(3), cam.K, cam.dist)
    return proj.reshape(-1, 2), rays_cam[:, 2]


def _rect_inside(cam, R_k, K0, rect) -> bool:
    x0, y0, x1, y1 = rect
    n = 32
    xs, ys = np.linspace(x0, x1, n), np.linspace(y0, y1, n)
    edge = np.concatenate([np.stack([xs, np.full(n, y0)], 1), np.stack([xs, np.full(n, y1)], 1),
                           np.stack([np.full(n, x0), ys], 1), np.stack([np.full(n, x1), ys], 1)])
    raw, z = _to_raw(cam, R_k, K0, edge)
    w, h = cam.image_size
    return bool(np.all(z > 0) and np.all(raw >= -1e-6) and np.all(raw[:, 0] <= w - 1 + 1e-6)
                and np.all(raw[:, 1] <= h - 1 + 1e-6))


def valid_rectangle(cam: CameraGeometry, R_k: np.ndarray, K0: np.ndarray):
    """(x0, y0, x1, y1): the inner bounds, in the rectified plane (pixels of K0), of this
    camera's raw image border mapped through undistortion and rotation — the innermost left,
    top, right and bottom edge points. For strongly curved borders the rectangle can still poke
    out at its corners; :func:`collinear_rectify` checks the mapped-back edges and shrinks it."""
    sides = {k: _to_rectified(cam, R_k, K0, p) for k, p in _border_points(*cam.image_size).items()}
    rect = [sides["left"][:, 0].max(), sides["top"][:, 1].max(),
            sides["right"][:, 0].min(), sides["bottom"][:, 1].min()]
    return rect


def _shrink(rect, frac):
    x0, y0, x1, y1 = rect
    dx, dy = (x1 - x0) * frac, (y1 - y0) * frac
    return [x0 + dx, y0 + dy, x1 - dx, y1 - dy]


def collinear_rectify(
    cameras: dict[str, CameraGeometry],
    reference: str,
    size: tuple[int, int],
    margin: float = 0.0,
) -> CollinearRectification:
    """Rectify all ``cameras`` onto one plane (see the module docstring).

    reference: the view disparities are measured from (its position is 0).
    size: working (width, height) px of every rectified view.
    margin: fraction of the common valid rectangle cut from each side (0 ≤ margin < 0.5).
    Raises DataError for coincident or non-collinear centres, a skewed cross, views that share
    no valid area, or left/right (top/bottom) views that sit on the wrong side of the reference.
    """
    if reference not in cameras:
        raise DataError(f"reference view {reference!r} is not among the cameras {sorted(cameras)}")
    W, H = int(size[0]), int(size[1])
    R_rect, vertical = _rectified_rotation(cameras, reference)
    f0 = float(np.mean([(c.K[0, 0] + c.K[1, 1]) / 2 for c in cameras.values()]))
    K0 = np.array([[f0, 0, 0], [0, f0, 0], [0, 0, 1.0]])
    rotations = {v: R_rect @ c.R.T for v, c in cameras.items()}

    rects = {v: valid_rectangle(c, rotations[v], K0) for v, c in cameras.items()}
    common = [max(r[0] for r in rects.values()), max(r[1] for r in rects.values()),
              min(r[2] for r in rects.values()), min(r[3] for r in rects.values())]
    for _ in range(60):  # strongly curved borders: shrink until inside every sensor
        if common[2] <= common[0] or common[3] <= common[1]:
            break
        if all(_rect_inside(c, rotations[v], K0, common) for v, c in cameras.items()):
            break
        common = _shrink(common, 0.005)
    if common[2] - common[0] < 16 or common[3] - common[1] < 16:
        raise DataError(
            f"rectification: the views share no usable image area (common rectangle {common}); "
            f"the cameras point in too different directions or the calibration is wrong"
        )
    x0, y0, x1, y1 = _shrink(common, margin)
    # Largest centred rectangle of the working aspect ratio (square pixels, no stretching).
    w_r, h_r = x1 - x0, y1 - y0
    if w_r / h_r > W / H:
        w_c, h_c = h_r * W / H, h_r
    else:
        w_c, h_c = w_r, w_r * H / W
    xa, ya = (x0 + x1 - w_c) / 2, (y0 + y1 - h_c) / 2
    s = W / w_c
    # u_out = s·(u0 − xa) − 0.5: the crop's left edge is the left edge of output pixel 0.
    K = np.array([[f0 * s, 0, -xa * s - 0.5], [0, f0 * s, -ya * s - 0.5], [0, 0, 1.0]])

    C_ref = np.asarray(cameras[reference].center_m, np.float64)
    projections, positions, axes, offaxis = {}, {}, {}, {}
    for v, c in cameras.items():
        b = R_rect @ (np.asarray(c.center_m, np.float64) - C_ref)
        projections[v] = K @ np.hstack([np.eye(3), -b.reshape(3, 1)])
        axis = 1 if v in vertical else 0
        axes[v] = "y" if axis else "x"
        positions[v] = float(b[axis])
        offaxis[v] = float(np.linalg.norm(np.delete(b, axis)))
        side = _SIDE.get(v)
        if side is not None and v != reference and np.sign(positions[v]) != side:
            where = {"left": "right of", "right": "left of", "top": "below", "bottom": "above"}[v]
            raise DataError(
                f"view {v!r} sits {where} the reference {reference!r} ({positions[v] * 1000:+.1f} mm "
                f"along the rig axis); the cameras are swapped — swap their sources in the rig file "
                f"or rename the image folders"
            )
    return CollinearRectification(
        R_rect=R_rect, K=K, size=(W, H), rotations=rotations, projections=projections,
        positions_m=positions, axes=axes, crop=(xa, ya, w_c, h_c), focal_unscaled=f0,
        reference=reference, offaxis_m=offaxis,
    )


def rectify_points(cam: CameraGeometry, rect: CollinearRectification, view: str,
                   uv: np.ndarray) -> np.ndarray:
    """(N, 2) raw pixels of ``view`` → (N, 2) pixels of its rectified working-size image."""
    return _to_rectified(cam, rect.rotations[view], rect.K, uv)

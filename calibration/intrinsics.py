"""Per-camera intrinsics and lens distortion from board views (OpenCV's pinhole + Brown model).

``K`` is the (3, 3) camera matrix in px, ``dist`` the five coefficients (k1, k2, p1, p2, k3);
pixel (0, 0) is the centre of the top-left pixel, image sizes are (width, height).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from rig.errors import DataError

#: Fewer board views than this leave the distortion model under-determined.
MIN_VIEWS = 4
#: Views whose own RMS exceeds this many times the median are dropped once (blur, bad corners).
OUTLIER_FACTOR = 3.0


@dataclass
class Intrinsics:
    """One camera's calibration.

    K: (3, 3) px. dist: (5,) k1 k2 p1 p2 k3. image_size: (width, height) px.
    rms_px: reprojection RMS over all used corners (px).
    frames: names of the board views used; rvecs, tvecs: (3,) board→camera pose per used view.
    per_view_rms: (len(frames),) px. dropped: frames rejected as outliers.
    """

    K: np.ndarray
    dist: np.ndarray
    image_size: tuple[int, int]
    rms_px: float
    frames: list[str] = field(default_factory=list)
    rvecs: list[np.ndarray] = field(default_factory=list)
    tvecs: list[np.ndarray] = field(default_factory=list)
    per_view_rms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    dropped: list[str] = field(default_factory=list)


def _calibrate(obj, img, image_size, flags):
    rms, K, dist, rvecs, tvecs, _, _, per_view = cv2.calibrateCameraExtended(
        obj, img, image_size, None, None, flags=flags,
        criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12),
    )
    return float(rms), K, dist.reshape(-1)[:5], rvecs, tvecs, per_view.reshape(-1)


def calibrate_intrinsics(
    views: dict[str, tuple[np.ndarray, np.ndarray]],
    image_size: tuple[int, int],
    camera: str = "camera",
    min_views: int = MIN_VIEWS,
    fix_k3: bool = False,
) -> Intrinsics:
    """Calibrate one camera.

    views: frame name → (object points (N, 3) m, image points (N, 2) px) of one board view.
    image_size: (width, height) px. camera: name used in error messages.
    fix_k3: hold k3 at 0 (advisable with few or central-only views).
    Raises DataError when fewer than ``min_views`` views are given.
    """
    if len(views) < min_views:
        raise DataError(
            f"camera {camera!r}: found the board in {len(views)} view(s), need at least "
            f"{min_views}; capture more views with the whole board visible, at varied angles "
            f"and across the image"
        )
    names = sorted(views)
    obj = [np.asarray(views[n][0], np.float32).reshape(-1, 1, 3) for n in names]
    img = [np.asarray(views[n][1], np.float32).reshape(-1, 1, 2) for n in names]
    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    rms, K, dist, rvecs, tvecs, per_view = _calibrate(obj, img, image_size, flags)
    # One round of outlier rejection: a blurred or mis-ordered view inflates the whole RMS.
    bad = per_view > max(OUTLIER_FACTOR * float(np.median(per_view)), 0.5)
    dropped: list[str] = []
    if bad.any() and (~bad).sum() >= min_views:
        dropped = [n for n, b in zip(names, bad, strict=True) if b]
        keep = ~bad
        names = [n for n, k in zip(names, keep, strict=True) if k]
        obj = [o for o, k in zip(obj, keep, strict=True) if k]
        img = [i for i, k in zip(img, keep, strict=True) if k]
        rms, K, dist, rvecs, tvecs, per_view = _calibrate(obj, img, image_size, flags)
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DataError(
            f"camera {camera!r}: calibration diverged (K = {K.tolist()}); use views with the "
            f"board tilted in different directions, not all facing the camera"
        )
    return Intrinsics(
        K=K, dist=np.asarray(dist, np.float64), image_size=tuple(int(v) for v in image_size),
        rms_px=rms, frames=names, rvecs=[r.reshape(3) for r in rvecs],
        tvecs=[t.reshape(3) for t in tvecs], per_view_rms=per_view, dropped=dropped,
    )

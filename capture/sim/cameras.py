"""Pinhole + Brown–Conrady cameras of the sim rig (OpenCV's model and conventions).

World frame = ideal center camera: x right, y down, z forward, metres. A camera maps a world point
X to its own frame by ``X_cam = R @ X + t`` and to pixels by OpenCV's projection with ``K`` and
``dist = (k1, k2, p1, p2, k3)``; pixel (0, 0) is the centre of the top-left pixel.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from capture.sim.config import VIEW_OFFSETS, SimConfig


@dataclass
class SimCamera:
    """One simulated camera.

    K: (3, 3) intrinsics (px). dist: (5,) k1 k2 p1 p2 k3. R: (3, 3) world→camera rotation.
    t: (3,) world→camera translation (m), ``X_cam = R X_world + t``. width, height: image size (px).
    """

    name: str
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        self.dist = np.asarray(self.dist, dtype=np.float64).reshape(5)
        self.R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(3)

    @property
    def center_m(self) -> np.ndarray:
        """(3,) camera centre in world coordinates (m): ``-R^T t``."""
        return -self.R.T @ self.t

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0.0))

    def to_camera(self, X_world: np.ndarray) -> np.ndarray:
        """(N, 3) world points → (N, 3) camera-frame points (m)."""
        return np.asarray(X_world, dtype=np.float64).reshape(-1, 3) @ self.R.T + self.t

    def project(self, X_world: np.ndarray) -> np.ndarray:
        """(N, 3) world points (m) → (N, 2) pixel coordinates, lens distortion included."""
        X = np.asarray(X_world, dtype=np.float64).reshape(-1, 3)
        rvec, _ = cv2.Rodrigues(self.R)
        uv, _ = cv2.projectPoints(X, rvec, self.t, self.K, self.dist)
        return uv.reshape(-1, 2)

    def undistort_pixels(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) distorted pixels → (N, 2) pixels of the same camera without distortion.

        Iterates to convergence (OpenCV's default is a fixed 5 iterations, which leaves a
        visible error towards the corners for the distortion levels simulated here).
        """
        pts = np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2)
        if not self.has_distortion:
            return pts.reshape(-1, 2).copy()
        crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 60, 1e-10)
        out = cv2.undistortPoints(pts, self.K, self.dist, R=None, P=self.K, criteria=crit)
        return out.reshape(-1, 2)


def ideal_intrinsics(cfg: SimConfig) -> np.ndarray:
    """(3, 3) shared K of the ideal (rectified) cameras, principal point at the image centre."""
    return np.array(
        [[cfg.focal_px, 0.0, (cfg.width - 1) / 2.0],
         [0.0, cfg.focal_px, (cfg.height - 1) / 2.0],
         [0.0, 0.0, 1.0]]
    )


def nominal_centre(cfg: SimConfig, view: str) -> np.ndarray:
    """(3,) nominal camera centre of ``view`` in world coordinates (m)."""
    ox, oy = VIEW_OFFSETS[view]
    return np.array([ox * cfg.baseline_m, oy * cfg.baseline_m, 0.0])


def make_ideal_cameras(cfg: SimConfig) -> dict[str, SimCamera]:
    """Ideal rectified cameras: shared K, R = I, centres on the rig axes, no distortion."""
    K = ideal_intrinsics(cfg)
    return {
        v: SimCamera(v, K.copy(), np.zeros(5), np.eye(3), -nominal_centre(cfg, v),
                     cfg.width, cfg.height)
        for v in cfg.views
    }


def raw_focal_px(cfg: SimConfig) -> float:
    """Nominal raw focal length: the raw sensor covers at least the ideal field of view."""
    return cfg.focal_px * min(cfg.raw_width / cfg.width, cfg.raw_height / cfg.height)


def _small_rotation(rng: np.random.Generator, lo_deg: float, hi_deg: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.deg2rad(rng.uniform(lo_deg, hi_deg))
    R, _ = cv2.Rodrigues(axis * angle)
    return R


def _across_line_damping(view: str) -> np.ndarray:
    """Per-axis factor on a raw centre offset: 1 along the view's rig line, 0.1 across it."""
    if view in ("left", "right"):
        return np.array([1.0, 0.1, 0.1])
    if view in ("top", "bottom"):
        return np.array([0.1, 1.0, 0.1])
    return np.array([0.1, 0.1, 0.1])  # the center sits on every line of the rig


def make_raw_cameras(cfg: SimConfig, rng: np.random.Generator) -> dict[str, SimCamera]:
    """The TRUE raw cameras: each with its own K (focal ±3 %, principal point off by up to
    ±15 px), distortion (k1 ∈ ±0.1, k2 ∈ ±0.05, small tangential and k3), a 0.5–1° rotation
    error and a ~1 mm centre offset along the rig line (≲ 0.15 mm across it). These are what a calibration must recover."""
    f0 = raw_focal_px(cfg)
    cams = {}
    for v in cfg.views:
        f = f0 * (1.0 + rng.uniform(-0.03, 0.03))
        fy = f * (1.0 + rng.uniform(-0.002, 0.002))
        cx = (cfg.raw_width - 1) / 2.0 + rng.uniform(-15, 15)
        cy = (cfg.raw_height - 1) / 2.0 + rng.uniform(-15, 15)
        K = np.array([[f, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        dist = np.array([
            rng.uniform(-0.1, 0.1), rng.uniform(-0.05, 0.05),
            rng.uniform(-1e-3, 1e-3), rng.uniform(-1e-3, 1e-3), rng.uniform(-0.01, 0.01),
        ])
        R = _small_rotation(rng, 0.5, 1.0)
        offset = rng.normal(size=3)
        offset *= rng.uniform(0.5e-3, 1.5e-3) / np.linalg.norm(offset)
        # A rig plate or rail holds the centres on its line far better than it spaces them:
        # keep the error across the line ten times smaller (≲ 0.15 mm), so that, as on a real
        # rig, collinear rectification can align rows to a fraction of a pixel.
        offset *= _across_line_damping(v)
        centre = nominal_centre(cfg, v) + offset
        cams[v] = SimCamera(v, K, dist, R, -R @ centre, cfg.raw_width, cfg.raw_height)
    return cams

"""Per-camera photometric differences, applied to each camera's image AFTER the ideal render.

Real cameras of one rig differ in exposure, gain and white balance (even when locked to equal
manual values), have lens falloff and a little defocus, and add sensor noise; a photometric loss
must cope with all of it. Here each effect is a function of the ideal radiance image only, so the
geometry — ``gt_disparity`` and the occlusion masks, computed by ray casting — stays exact and is
bit-identical with the effects on or off.

Order (the physical one): defocus (Gaussian, σ per camera) → vignetting (``1 − s·(1 − cos⁴θ)``
about the camera's principal point, θ from its focal length) → exposure × gain and white balance
(one gain per channel) → shot + read noise (``σ² = read² + shot²·I/255`` grey levels) → rounding
to uint8 (so bright pixels clip, as on a sensor).

Per-camera parameters are drawn once per rig (``draw_photometry``) from the unit variates of
``SeedSequence([seed, 3])``, the same number of draws whatever the knobs, so turning one effect
off leaves the others' values unchanged; the noise is drawn at every render from a generator the
caller seeds (the rig: from seed, scene index, output and scene time, so ``render(t)`` repeats).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from capture.sim.cameras import SimCamera
from capture.sim.config import SimConfig

#: The photometric knobs of SimConfig (0 disables each).
PHOTOMETRIC_KNOBS = ("exposure_jitter", "white_balance_jitter", "vignetting", "read_noise",
                     "shot_noise", "blur_sigma_px")


@dataclass(frozen=True)
class CameraPhotometry:
    """One camera's photometric character.

    gains: (3,) RGB gain, exposure × gain × white balance (1 = ideal).
    vignetting: cos⁴ falloff strength s in [0, 1] (0 = none).
    read_noise, shot_noise: noise std (grey levels) of read noise, and of shot noise at 255.
    blur_sigma_px: Gaussian defocus σ (px; 0 = sharp).
    """

    gains: tuple[float, float, float] = (1.0, 1.0, 1.0)
    vignetting: float = 0.0
    read_noise: float = 0.0
    shot_noise: float = 0.0
    blur_sigma_px: float = 0.0

    @property
    def is_identity(self) -> bool:
        return (self.gains == (1.0, 1.0, 1.0) and self.vignetting == 0.0
                and self.read_noise == 0.0 and self.shot_noise == 0.0
                and self.blur_sigma_px == 0.0)


def draw_photometry(cfg: SimConfig, rng: np.random.Generator) -> dict[str, CameraPhotometry]:
    """view → CameraPhotometry from cfg's knobs (see SimConfig); 7 draws per view, always."""
    exposure = cfg.knob("exposure_jitter")
    wb = cfg.knob("white_balance_jitter")
    vig = cfg.knob("vignetting")
    read, shot = cfg.knob("read_noise"), cfg.knob("shot_noise")
    blur = cfg.knob("blur_sigma_px")
    out = {}
    for view in cfg.views:
        u = rng.uniform(-1.0, 1.0, 7)
        e = 1.0 + exposure * u[0]
        gains = tuple(float(e * (1.0 + wb * u[1 + c])) for c in range(3))
        noise = 1.0 + 0.2 * u[5]  # sensors of one model differ a little
        out[view] = CameraPhotometry(
            gains=gains,
            vignetting=float(vig * (0.8 + 0.2 * u[4])),
            read_noise=float(read * noise),
            shot_noise=float(shot * noise),
            blur_sigma_px=float(blur * (0.75 + 0.25 * u[6])),
        )
    return out


def vignetting_map(camera: SimCamera, strength: float) -> np.ndarray:
    """(H, W) float32 gain ``1 − s·(1 − cos⁴θ)``, θ the angle of each pixel's ray to the axis."""
    fx, fy = camera.K[0, 0], camera.K[1, 1]
    cx, cy = camera.K[0, 2], camera.K[1, 2]
    x = (np.arange(camera.width, dtype=np.float32) - cx) / fx
    y = (np.arange(camera.height, dtype=np.float32) - cy) / fy
    tan2 = y[:, None] ** 2 + x[None, :] ** 2
    cos4 = 1.0 / (1.0 + tan2) ** 2
    return (1.0 - strength * (1.0 - cos4)).astype(np.float32)


def gain_map(camera: SimCamera, p: CameraPhotometry) -> np.ndarray:
    """(H, W, 3) float32 (or (1, 1, 3) without vignetting): the per-pixel, per-channel gain."""
    gains = np.asarray(p.gains, dtype=np.float32)
    if p.vignetting == 0.0:
        return gains.reshape(1, 1, 3)
    return vignetting_map(camera, p.vignetting)[..., None] * gains


def apply_photometry(image: np.ndarray, p: CameraPhotometry, gains: np.ndarray,
                     rng: np.random.Generator | None) -> np.ndarray:
    """The camera's (H, W, 3) uint8 image of the ideal radiance ``image`` (see module docstring).

    gains: gain_map(camera, p) (cache it: it is fixed per camera). rng: the noise generator
    (needed when p has noise). Returns ``image`` itself when p is the identity.
    """
    if p.is_identity:
        return image
    img = image.astype(np.float32)
    if p.blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), p.blur_sigma_px, borderType=cv2.BORDER_REFLECT)
    img *= gains
    if p.read_noise > 0 or p.shot_noise > 0:
        if rng is None:
            raise ValueError("apply_photometry: noise needs a generator")  # programming error
        var = p.read_noise**2 + (p.shot_noise**2 / 255.0) * np.maximum(img, 0.0)
        img += np.sqrt(var) * rng.standard_normal(img.shape, dtype=np.float32)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)

"""No grid artefact: on a fronto-parallel textured plane the disparity error of the shipped
weights has no periodic component at the network's strides (4 px features, 8/16 px hourglass).

The error is averaged down the columns (and along the rows): noise that differs from row to row
averages out, a pattern tied to the network's pixel grid does not. Its power spectrum at the
stride frequencies is compared with the neighbouring frequencies."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from capture.sim.textures import natural_texture
from online.checkpoint import DEFAULT_WEIGHTS, load_network
from online.network import match

PERIODS = (4, 8, 16)  # px: the strides of the features (1/4) and the hourglass (1/8, 1/16)
H, W, D = 256, 512, 9.5  # image size, plane disparity (px, sub-pixel on purpose)


def plane_views(d: float, seed: int = 0) -> dict[str, np.ndarray]:
    """left/center/right uint8 views of a textured plane at disparity ``d`` px:
    I_r(u) = I_c(u + d), I_l(u) = I_c(u − d), sampled with a bicubic remap."""
    rng = np.random.default_rng(seed)
    pad = int(np.ceil(d)) + 4
    tex = natural_texture(rng, H, W + 2 * pad).astype(np.float32)
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    out = {}
    for view, shift in (("left", -d), ("center", 0.0), ("right", d)):
        out[view] = np.clip(cv2.remap(tex, xs + pad + shift, ys, cv2.INTER_CUBIC), 0, 255
                            ).astype(np.uint8)
    return out


def periodic_peak(profile: np.ndarray, period: int) -> float:
    """Power of ``profile`` at frequency 1/period over the median power of the 10 bins around
    it (a flat spectrum gives ≈ 1; a periodic pattern ≫ 1)."""
    p = profile - profile.mean()
    spec = np.abs(np.fft.rfft(p)) ** 2
    k = len(p) // period
    around = np.r_[spec[max(1, k - 5):k], spec[k + 1:k + 6]]
    return float(spec[k] / max(np.median(around), 1e-12))


def grid_peaks(weights) -> dict[str, float]:
    """period → the larger of the column- and row-profile peaks of the error on the plane."""
    net = load_network(weights, "cpu")
    v = plane_views(D)
    t = {k: torch.from_numpy(im).permute(2, 0, 1).float().div(255)[None] for k, im in v.items()}
    with torch.no_grad():
        pred, _ = match(net, t["center"], t["right"], "right")
    err = pred[0, 0].numpy() - D
    err = err[16:-16, 32:-32]  # away from the borders (and the left band the right view lacks)
    return {p: max(periodic_peak(err.mean(0), p), periodic_peak(err.mean(1), p))
            for p in PERIODS}


def test_shipped_weights_show_no_periodic_error_at_the_network_strides():
    peaks = grid_peaks(DEFAULT_WEIGHTS)
    assert all(v < 12.0 for v in peaks.values()), peaks

"""Procedural textures with natural-image statistics.

A texture is a coloured *dead-leaves* image (opaque discs and rotated rectangles with a power-law
size distribution, painted over each other, so edges and occlusions occur at every scale) on top
of a coloured 1/f noise field, modulated by fine 1/f luminance noise so that no region is flat.
Natural images have a power spectrum close to 1/f² (amplitude 1/f) and sharp edges at all scales;
both properties matter for photometric matching: every patch has texture and the texture is not
periodic.
"""

from __future__ import annotations

from collections.abc import Generator
from typing import TypeVar

import cv2
import numpy as np

T = TypeVar("T")


def pink_noise(rng: np.random.Generator, h: int, w: int, alpha: float = 1.0) -> np.ndarray:
    """(h, w) float32 noise with amplitude spectrum ∝ 1/|f|^alpha, zero mean, unit std."""
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.rfftfreq(w)[None, :]
    radius = np.sqrt(fx * fx + fy * fy)
    radius[0, 0] = 1.0  # the DC term is zeroed below; avoid 0 ** -alpha
    amplitude = radius ** (-alpha)
    amplitude[0, 0] = 0.0
    spectrum = (rng.standard_normal(amplitude.shape) + 1j * rng.standard_normal(amplitude.shape))
    field = np.fft.irfft2(spectrum * amplitude, s=(h, w))
    field -= field.mean()
    field /= field.std() + 1e-12
    return field.astype(np.float32)


def _leaf_radii(rng: np.random.Generator, n: int, r_min: float, r_max: float) -> np.ndarray:
    """n radii from p(r) ∝ r^-3 on [r_min, r_max] (the scale-invariant dead-leaves law)."""
    a, b = r_min**-2, r_max**-2
    return (a - rng.random(n) * (a - b)) ** -0.5


def run_steps(steps: Generator[None, None, T]) -> T:
    """Run a stepwise generator to the end and return its result."""
    while True:
        try:
            next(steps)
        except StopIteration as done:
            return done.value


def dead_leaves(rng: np.random.Generator, base: np.ndarray, palette_mean: np.ndarray,
                coverage: float = 1.5, r_min: float = 2.0, max_leaves: int = 8000) -> np.ndarray:
    """Paint dead leaves over ``base`` ((h, w, 3) float32 in [0, 1]); returns a new image.

    coverage: expected summed leaf area / image area (painted back to front, so later leaves
        occlude earlier ones). Leaves are discs (70 %) and rotated rectangles (straight edges),
        drawn anti-aliased; colours scatter around ``palette_mean`` (3,).
    """
    return run_steps(dead_leaves_steps(rng, base, palette_mean, coverage, r_min, max_leaves))


def dead_leaves_steps(rng: np.random.Generator, base: np.ndarray, palette_mean: np.ndarray,
                      coverage: float = 1.5, r_min: float = 2.0, max_leaves: int = 8000,
                      chunk: int = 1500) -> Generator[None, None, np.ndarray]:
    """dead_leaves in steps of ``chunk`` leaves (yields between them), returns the image."""
    h, w = base.shape[:2]
    r_max = max(r_min * 2.0, 0.2 * min(h, w))
    a, b = r_min**-2, r_max**-2
    mean_area = np.pi * 2.0 * np.log(r_max / r_min) / (a - b)
    n = int(min(max_leaves, coverage * h * w / mean_area))
    img = np.ascontiguousarray(base, dtype=np.float32)
    radii = _leaf_radii(rng, n, r_min, r_max)
    centres = rng.random((n, 2)) * (w, h)
    # Colours: per-leaf brightness with a wide spread plus a smaller chroma jitter, as in
    # natural scenes where luminance varies much more than hue.
    lum = rng.uniform(0.35, 1.6, n)[:, None]
    colours = np.clip(palette_mean[None, :] * lum + rng.normal(0, 0.08, (n, 3)), 0.02, 0.98)
    kinds = rng.random(n) < 0.7
    angles = rng.uniform(0, np.pi, n)
    aspect = rng.uniform(0.3, 1.0, n)
    shift = 4  # sub-pixel precision bits for the anti-aliased drawing
    scale = 1 << shift
    for i in range(n):
        if i and i % chunk == 0:
            yield
        cx, cy = centres[i]
        r = radii[i]
        colour = tuple(float(c) for c in colours[i])
        if kinds[i]:
            cv2.circle(img, (int(cx * scale), int(cy * scale)), int(r * scale), colour, -1,
                       cv2.LINE_AA, shift)
        else:
            ca, sa = np.cos(angles[i]), np.sin(angles[i])
            hx, hy = r, r * aspect[i]
            corners = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
            rot = corners @ np.array([[ca, sa], [-sa, ca]]) + (cx, cy)
            cv2.fillConvexPoly(img, np.round(rot * scale).astype(np.int32), colour,
                               cv2.LINE_AA, shift)
    return img


def natural_texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """(h, w, 3) uint8 RGB texture with natural-image statistics (see module docstring)."""
    return run_steps(natural_texture_steps(rng, h, w))


def natural_texture_steps(rng: np.random.Generator, h: int,
                          w: int) -> Generator[None, None, np.ndarray]:
    """natural_texture in steps of about equal cost (yields between them), returns the image;
    the same generator state gives the same texture as natural_texture."""
    palette = rng.uniform(0.25, 0.75, 3).astype(np.float32)
    lum = pink_noise(rng, h, w, alpha=1.0)
    # Chroma varies slowly (steep spectrum): draw it at quarter size and upsample, which is
    # cheaper than three full-size FFTs and indistinguishable after the resize's smoothing.
    hq, wq = max(8, h // 4), max(8, w // 4)
    chroma = np.stack([pink_noise(rng, hq, wq, alpha=1.3) for _ in range(3)], axis=-1)
    chroma = cv2.resize(chroma, (w, h), interpolation=cv2.INTER_LINEAR)
    base = np.clip(palette * (1.0 + 0.35 * lum[..., None]) + 0.08 * chroma, 0.0, 1.0)
    yield
    img = yield from dead_leaves_steps(rng, base.astype(np.float32), palette)
    yield
    # Fine luminance grain (steeper spectrum cut at the texel scale is not needed: the renderer
    # samples textures at about one texel per output pixel).
    grain = pink_noise(rng, h, w, alpha=0.8)
    img = img * (1.0 + 0.12 * grain[..., None])
    return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)

"""Procedural textures with natural-image statistics.

A texture is a coloured *dead-leaves* image (opaque discs and rotated rectangles with a power-law
size distribution, painted over each other, so edges and occlusions occur at every scale) on top
of a coloured 1/f noise field, modulated by fine 1/f luminance noise so that no region is flat.
Natural images have a power spectrum close to 1/f² (amplitude 1/f) and sharp edges at all scales;
both properties matter for photometric matching: every patch has texture and the texture is not
periodic.

The other surface kinds are the cases a local matcher (StereoSGBM) gets wrong, for a sim that
teaches them: ``low_texture`` (a flat colour with very low contrast 1/f noise, 1–4 grey levels),
``textureless`` (one flat colour), ``gradient`` (a linear or radial ramp between two colours) and
``repeated`` (stripes, checkers, line grids or dots with a period of 3–20 texels: ambiguous
matches a period apart). ``surface_texture`` dispatches on the kind.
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


def _to_uint8(img: np.ndarray) -> np.ndarray:
    return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)


def _colour(rng: np.random.Generator, lo: float = 0.15, hi: float = 0.85) -> np.ndarray:
    return rng.uniform(lo, hi, 3).astype(np.float32)


def low_texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """(h, w, 3) uint8: a flat colour times (1 + c·1/f noise), c = 0.5 … 1.5 % (1–4 levels)."""
    colour = _colour(rng)
    contrast = rng.uniform(0.005, 0.015)
    noise = pink_noise(rng, h, w, alpha=1.0)
    return _to_uint8(colour * (1.0 + contrast * noise[..., None]))


def textureless(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """(h, w, 3) uint8 of one flat colour."""
    return np.broadcast_to(_to_uint8(_colour(rng)), (h, w, 3)).copy()


def gradient(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """(h, w, 3) uint8 ramp between two colours: linear along a random direction (60 %) or
    radial about a random centre; the ramp spans the whole texture once."""
    c0, c1 = _colour(rng, 0.1, 0.9), _colour(rng, 0.1, 0.9)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    if rng.random() < 0.6:
        angle = rng.uniform(0, 2 * np.pi)
        ramp = np.cos(angle) * xs + np.sin(angle) * ys
    else:
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        ramp = np.hypot(xs - cx, ys - cy)
    ramp -= ramp.min()
    ramp /= max(float(ramp.max()), 1e-6)
    return _to_uint8(c0 + (c1 - c0) * ramp[..., None])


def _soft_square(phase: np.ndarray, period: float) -> np.ndarray:
    """Square wave in [0, 1] of ``sin(phase)`` with edges about 1.3 texels wide (anti-aliased)."""
    return 0.5 + 0.5 * np.clip(np.sin(phase) * (period / 4.0), -1.0, 1.0)


REPEATED_PATTERNS = ("stripes", "checker", "grid", "dots")


def repeated(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """(h, w, 3) uint8 periodic pattern of two colours (see REPEATED_PATTERNS): period 3–20
    texels (log-uniform), at a random angle, half the time near-vertical stripes (the pattern
    that repeats along a horizontal baseline)."""
    pattern = REPEATED_PATTERNS[rng.integers(len(REPEATED_PATTERNS))]
    period = float(np.exp(rng.uniform(np.log(3.0), np.log(20.0))))
    angle = rng.uniform(-0.3, 0.3) if rng.random() < 0.5 else rng.uniform(-np.pi / 2, np.pi / 2)
    c0 = _colour(rng, 0.1, 0.9)
    c1 = np.clip(c0 + rng.choice([-1.0, 1.0], 3) * rng.uniform(0.25, 0.6), 0.05, 0.95)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    ca, sa = np.float32(np.cos(angle)), np.float32(np.sin(angle))
    k = np.float32(2 * np.pi / period)
    pa = k * (ca * xs + sa * ys) + rng.uniform(0, 2 * np.pi)
    pb = k * (-sa * xs + ca * ys) + rng.uniform(0, 2 * np.pi)
    if pattern == "stripes":
        t = _soft_square(pa, period)
    elif pattern == "checker":
        a, b = _soft_square(pa, period), _soft_square(pb, period)
        t = a + b - 2 * a * b  # soft XOR
    elif pattern == "grid":
        # lines a quarter period wide along both axes (|phase mod 2π| < π/4), soft edges
        sharp = period / (4.0 * np.sin(np.pi / 4))
        lines = [np.clip((np.cos(p) - np.cos(np.pi / 4)) * sharp + 0.5, 0.0, 1.0) for p in (pa, pb)]
        t = np.maximum(*lines)
    else:  # dots: where both waves are high
        t = np.clip((np.sin(pa) + np.sin(pb) - 1.0) * (period / 4.0), 0.0, 1.0)
    return _to_uint8(c0 + (c1 - c0) * t[..., None])


def surface_texture_steps(rng: np.random.Generator, kind: str, h: int,
                          w: int) -> Generator[None, None, np.ndarray]:
    """(h, w, 3) uint8 texture of a surface kind (config.SURFACE_KINDS), in steps (the cheap
    kinds take none); "natural" is natural_texture_steps, draw for draw."""
    if kind == "natural":
        return (yield from natural_texture_steps(rng, h, w))
    makers = {"low_texture": low_texture, "textureless": textureless, "gradient": gradient,
              "repeated": repeated}
    if kind not in makers:
        raise ValueError(f"unknown surface kind {kind!r}")  # programming error
    return makers[kind](rng, h, w)


def surface_texture(rng: np.random.Generator, kind: str, h: int, w: int) -> np.ndarray:
    """surface_texture_steps run to the end."""
    return run_steps(surface_texture_steps(rng, kind, h, w))

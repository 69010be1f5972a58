"""Random scene layouts: textured planar surfaces that drift over time, in front of a background.

A layout is drawn from a seeded generator: ``n_surfaces`` rectangles, some fronto-parallel and
some slanted (yaw up to ±50°, pitch up to ±25°), at depths drawn uniformly in *disparity* (so near
surfaces, i.e. large disparities, are as common as far ones), many placed next to an earlier one
so that they partly overlap and occlude each other; plus a large, nearly fronto-parallel
background plane near ``max_depth_m`` that fills every camera's view.

Surface kinds (``SimConfig.surface_mix``): each surface, the background included, draws its
texture kind (natural, low texture, textureless, gradient, repeated pattern); then 0 …
``thin_structures`` thin strips (poles, wires, 2–6 px wide in the image) are added in front of
the background. A strip is a plane like any other surface, so its disparity and the occlusion
it casts come exactly from the ray casting. With the defaults (realism 0) no kind or strip is
drawn, and the generator's stream (hence every layout) is the one of before.

Motion: each surface oscillates along its own direction, ``c(t) = c0 + A·sin(2πt/T + φ)``, with
peak speed ``drift_m_per_s``; the motion is bounded, so a layout can run live for ever without
surfaces leaving the depth range.
"""

from __future__ import annotations

from collections.abc import Generator
from dataclasses import dataclass

import cv2
import numpy as np

from capture.sim.config import SURFACE_KINDS, SimConfig
from capture.sim.render import TexturedPlane
from capture.sim.textures import run_steps, surface_texture_steps

MAX_TEXTURE_SIDE = 1400


@dataclass
class Surface:
    """A textured rectangle with its motion. Lengths in m, angles in rad, time in s.

    R: (3, 3) plane → world rotation (columns: texture x, texture y, normal).
    centre: (3,) world position of the rectangle centre at t = 0 (mean of the oscillation).
    amplitude: (3,) oscillation amplitude vector (m); period_s, phase: of the oscillation.
    """

    texture: np.ndarray
    R: np.ndarray
    centre: np.ndarray
    size_m: tuple[float, float]
    amplitude: np.ndarray
    period_s: float = 10.0
    phase: float = 0.0
    kind: str = "natural"

    def plane_at(self, t: float) -> TexturedPlane:
        c = self.centre + self.amplitude * np.sin(2.0 * np.pi * t / self.period_s + self.phase)
        w, h = self.size_m
        origin = c - 0.5 * w * self.R[:, 0] - 0.5 * h * self.R[:, 1]
        return TexturedPlane(self.texture, self.R, origin, self.size_m)

    def corners0(self) -> np.ndarray:
        """(4, 3) world corners at the oscillation centre."""
        return self.plane_at_offset(np.zeros(3)).corners()

    def plane_at_offset(self, offset: np.ndarray) -> TexturedPlane:
        w, h = self.size_m
        origin = self.centre + offset - 0.5 * w * self.R[:, 0] - 0.5 * h * self.R[:, 1]
        return TexturedPlane(self.texture, self.R, origin, self.size_m)


@dataclass
class SceneLayout:
    """surfaces[0] is the background; ``planes_at(t)`` lists them in that order."""

    surfaces: list[Surface]

    def planes_at(self, t: float) -> list[TexturedPlane]:
        return [s.plane_at(t) for s in self.surfaces]


def _rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Plane → world rotation: roll about the normal, then pitch about x, then yaw about y."""
    Ry, _ = cv2.Rodrigues(np.array([0.0, yaw, 0.0]))
    Rx, _ = cv2.Rodrigues(np.array([pitch, 0.0, 0.0]))
    Rz, _ = cv2.Rodrigues(np.array([0.0, 0.0, roll]))
    return Ry @ Rx @ Rz


def _texture_for(rng: np.random.Generator, size_m, nearest_z: float, focal_px: float,
                 kind: str = "natural"):
    """Texture at about one texel per output pixel where the surface is nearest (in steps:
    a generator that returns the (Ht, Wt, 3) uint8 texture)."""
    texel = nearest_z / focal_px
    wt = int(np.clip(round(size_m[0] / texel), 16, MAX_TEXTURE_SIDE))
    ht = int(np.clip(round(size_m[1] / texel), 16, MAX_TEXTURE_SIDE))
    return surface_texture_steps(rng, kind, ht, wt)


def _draw_kind(cfg: SimConfig, rng: np.random.Generator, background: bool = False) -> str:
    """A surface kind from cfg's mix; no draw at all (the old stream) when the mix is all
    natural. The background is never textureless (it would blank most of the image)."""
    mix = cfg.surface_mix()
    if mix["natural"] >= 1.0:
        return "natural"
    kind = str(SURFACE_KINDS[int(np.searchsorted(np.cumsum([mix[k] for k in SURFACE_KINDS]),
                                                 rng.random(), side="right").clip(0, 4))])
    return "low_texture" if background and kind == "textureless" else kind


def _background(cfg: SimConfig, rng: np.random.Generator) -> Generator[None, None, Surface]:
    # Covers ±45° horizontally and ±33° vertically: wider than the ideal view and than the raw
    # cameras' (wider, distorted, slightly rotated) views. It sits in the far part of the depth
    # range, tilted little enough that its far edge stays within max_depth_m.
    lo, hi = cfg.min_depth_m, cfg.max_depth_m
    z = lo + rng.uniform(0.78, 0.86) * (hi - lo)
    tilt = min(0.08, 0.5 * np.arctan((hi - z) / z))
    w, h = 2.0 * z * np.tan(np.deg2rad(45)), 2.0 * z * np.tan(np.deg2rad(33))
    R = _rotation(rng.uniform(-tilt, tilt), rng.uniform(-tilt, tilt), 0.0)
    centre = np.array([0.0, 0.0, z])
    s = Surface(np.zeros((1, 1, 3), np.uint8), R, centre, (w, h), np.zeros(3))
    s.kind = _draw_kind(cfg, rng, background=True)
    nearest = float(s.corners0()[:, 2].min())
    s.texture = yield from _texture_for(rng, (w, h), nearest, cfg.focal_px, s.kind)
    return s


def random_layout(cfg: SimConfig, rng: np.random.Generator) -> SceneLayout:
    """Draw a layout (see module docstring); deterministic given ``rng``'s state."""
    return run_steps(layout_builder(cfg, rng))


def layout_builder(cfg: SimConfig, rng: np.random.Generator) -> Generator[None, None, SceneLayout]:
    """random_layout in steps of about 0.05–0.1 s (textures are the costly part), returns the
    layout.

    Lets a live source spread the cost of the next layout over several frames; the result is
    identical to random_layout's for the same generator state.
    """
    f, b = cfg.focal_px, cfg.baseline_m
    background = yield from _background(cfg, rng)
    z_back = float(background.corners0()[:, 2].min())
    d_near = f * b / cfg.min_depth_m
    d_far = f * b / (cfg.min_depth_m + 0.8 * (z_back - cfg.min_depth_m))
    K_inv = np.linalg.inv(np.array([[f, 0, (cfg.width - 1) / 2], [0, f, (cfg.height - 1) / 2],
                                    [0, 0, 1.0]]))
    surfaces = [background]
    pixel_centres: list[tuple[float, float, float]] = []  # (u, v, width_px) of placed surfaces
    for _ in range(cfg.n_surfaces):
        disp = rng.uniform(d_far, d_near)
        z = f * b / disp
        width_px = rng.uniform(0.18, 0.45) * cfg.width
        height_px = float(np.clip(width_px * rng.uniform(0.5, 1.5), 0.12 * cfg.height,
                                  0.7 * cfg.height))
        if pixel_centres and rng.random() < 0.6:
            # next to an earlier surface, so that the two overlap in the image (occlusions)
            pu, pv, pw = pixel_centres[rng.integers(len(pixel_centres))]
            u = pu + rng.uniform(-0.6, 0.6) * pw
            v = pv + rng.uniform(-0.5, 0.5) * pw
        else:
            u = rng.uniform(0.1, 0.9) * cfg.width
            v = rng.uniform(0.1, 0.9) * cfg.height
        u = float(np.clip(u, 0.05 * cfg.width, 0.95 * cfg.width))
        v = float(np.clip(v, 0.05 * cfg.height, 0.95 * cfg.height))
        pixel_centres.append((u, v, width_px))
        centre = z * (K_inv @ np.array([u, v, 1.0]))
        size = (width_px * z / f, height_px * z / f)
        if rng.random() < 0.4:
            R = _rotation(0.0, 0.0, rng.uniform(-0.3, 0.3))
        else:
            yaw = rng.choice([-1, 1]) * rng.uniform(np.deg2rad(15), np.deg2rad(50))
            R = _rotation(yaw, rng.uniform(-0.44, 0.44), rng.uniform(-0.3, 0.3))
        direction = rng.normal(size=3) * np.array([1.0, 0.6, 0.4])
        direction /= np.linalg.norm(direction)
        period = rng.uniform(6.0, 16.0)
        amplitude = direction * cfg.drift_m_per_s * period / (2 * np.pi)
        # depth oscillation may use at most a quarter of the room in front of the background
        room = z_back - cfg.min_depth_m
        if abs(amplitude[2]) > 0.25 * room:
            amplitude[2] = np.sign(amplitude[2]) * 0.25 * room
        s = Surface(np.zeros((1, 1, 3), np.uint8), R, centre, size, amplitude, period,
                    rng.uniform(0, 2 * np.pi))
        # Keep every corner inside the depth range over the whole oscillation: scaling the
        # surface about the camera centre keeps its image and moves it in depth.
        zs = s.corners0()[:, 2]
        near_lim = cfg.min_depth_m + 0.02 * room + abs(amplitude[2])
        far_lim = z_back - 0.05 * room - abs(amplitude[2])
        if zs.min() < near_lim:
            k = near_lim / zs.min()
            s.centre = s.centre * k
            s.size_m = (s.size_m[0] * k, s.size_m[1] * k)
            zs = zs * k
        if zs.max() > far_lim:
            # too deep a slant for the room left: make it fronto-parallel at its centre depth
            s.R = _rotation(0.0, 0.0, 0.0)
            s.centre *= float(np.clip(s.centre[2], near_lim, far_lim)) / s.centre[2]
            k = s.centre[2] / z  # keep the image size while moving in depth
            s.size_m = (size[0] * k, size[1] * k)
            zs = s.corners0()[:, 2]
        s.kind = _draw_kind(cfg, rng)
        s.texture = yield from _texture_for(rng, s.size_m, float(zs.min() - abs(amplitude[2])), f,
                                            s.kind)
        surfaces.append(s)
    n_thin = cfg.knob("thin_structures")
    if n_thin:
        for _ in range(int(rng.integers(0, n_thin + 1))):
            s = _thin_structure(cfg, rng, K_inv, d_far, d_near, z_back)
            s.texture = yield from _texture_for(rng, s.size_m, s.centre[2] - abs(s.amplitude[2]),
                                                f, s.kind)
            surfaces.append(s)
    return SceneLayout(surfaces)


def _thin_structure(cfg: SimConfig, rng: np.random.Generator, K_inv: np.ndarray, d_far: float,
                    d_near: float, z_back: float) -> Surface:
    """A fronto-parallel strip 2–6 px wide and 25–80 % of the image height long: mostly
    near-vertical (a pole), else near-horizontal (a wire) or oblique; drifting like a surface,
    held inside the depth range. Texture: a flat colour with faint noise, or natural."""
    f, b = cfg.focal_px, cfg.baseline_m
    z = f * b / rng.uniform(d_far, d_near)
    width_px = rng.uniform(2.0, 6.0)
    length_px = rng.uniform(0.25, 0.8) * cfg.height
    r = rng.random()
    if r < 0.6:
        roll = rng.uniform(-0.15, 0.15)
    elif r < 0.85:
        roll = np.pi / 2 + rng.uniform(-0.15, 0.15)
    else:
        roll = rng.uniform(-np.pi / 2, np.pi / 2)
    u = rng.uniform(0.05, 0.95) * cfg.width
    v = rng.uniform(0.2, 0.8) * cfg.height
    direction = rng.normal(size=3) * np.array([1.0, 0.6, 0.4])
    direction /= np.linalg.norm(direction)
    period = rng.uniform(6.0, 16.0)
    amplitude = direction * cfg.drift_m_per_s * period / (2 * np.pi)
    room = z_back - cfg.min_depth_m
    amplitude[2] = np.clip(amplitude[2], -0.25 * room, 0.25 * room)
    near_lim = cfg.min_depth_m + 0.02 * room + abs(amplitude[2])
    far_lim = z_back - 0.05 * room - abs(amplitude[2])
    # the corners of a fronto-parallel rectangle share its centre's depth
    z = float(np.clip(z, near_lim, max(near_lim, far_lim)))
    centre = z * (K_inv @ np.array([u, v, 1.0]))
    kind = "low_texture" if rng.random() < 0.6 else "natural"
    return Surface(np.zeros((1, 1, 3), np.uint8), _rotation(0.0, 0.0, roll), centre,
                   (width_px * z / f, length_px * z / f), amplitude, period,
                   rng.uniform(0, 2 * np.pi), kind=kind)

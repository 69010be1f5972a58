"""FlyingThings3D-style layouts (``SimConfig.style = "things"``): many random objects in front of
a background, textured with real photographs (capture/sim/photos.py).

After Mayer et al. (CVPR 2016): what makes a synthetic set teach stereo that transfers to real
scenes is not realism of the scene but variety — many objects at random poses and depths,
occluding each other, with real-image textures. Here an object is one of

* a rectangle at a random pose (any roll; yaw up to ±65°, pitch up to ±50°: strong slants),
* a cuboid (six rectangles; the z-buffer keeps the faces that are seen), at any orientation,
* a thin strip (a pole or a wire, scene.py's ``_thin_structure``);

each at a depth drawn uniformly in *disparity* between the background's and ``f·b /
min_depth_m`` (near objects are as common as far ones), centred anywhere in the image or a
little outside it, 6–55 % of the image wide. The background is a large plane at 90–100 % of
``max_depth_m``, slightly tilted, filling the view. Every object is kept whole in front of the
background and behind ``min_depth_m`` by sliding it along its viewing ray (its image does not
change), so the ray caster's ground truth is exact and the backdrop shortcut of the renderer
holds.

Textures: each face draws its kind from ``cfg.surface_mix()`` (the realism knob's hard kinds:
low texture, textureless, gradient, repeated); "natural" faces get a crop of a photograph when a
library is there (``cfg.photo_dir`` or ``$RIGD_PHOTOS``), else the procedural natural texture.
Objects do not drift (amplitude 0): a things scene is a still.
"""

from __future__ import annotations

from collections.abc import Generator

import numpy as np

from capture.sim.config import SimConfig
from capture.sim.photos import PhotoLibrary, photo_library
from capture.sim.scene import (
    MAX_TEXTURE_SIDE,
    SceneLayout,
    Surface,
    _draw_kind,
    _rotation,
    _thin_structure,
)
from capture.sim.textures import surface_texture_steps

#: Shares of object shapes (the rest: thin strips).
P_RECTANGLE, P_CUBOID = 0.6, 0.3


def _texture(rng: np.random.Generator, cfg: SimConfig, photos: PhotoLibrary | None,
             size_m: tuple[float, float], nearest_z: float,
             background: bool = False) -> Generator[None, None, np.ndarray]:
    """A face's texture at about one texel per output pixel where it is nearest."""
    texel = max(nearest_z, 1e-3) / cfg.focal_px
    wt = int(np.clip(round(size_m[0] / texel), 16, MAX_TEXTURE_SIDE))
    ht = int(np.clip(round(size_m[1] / texel), 16, MAX_TEXTURE_SIDE))
    kind = _draw_kind(cfg, rng, background=background)
    if kind == "natural" and photos is not None:
        return photos.texture(rng, ht, wt)
    return (yield from surface_texture_steps(rng, kind, ht, wt))


def _fit_depth(s: Surface, corners_z: np.ndarray, near: float, far: float) -> None:
    """Slide ``s`` along its viewing ray (centre and size scaled by one factor about the
    camera centre: the same image) so that its corners' depths fall in [near, far]; if the
    slant spans more than the room, the nearest corner is put at ``near``."""
    k = 1.0
    if corners_z.max() > far:
        k = far / corners_z.max()
    if corners_z.min() * k < near:
        k = near / corners_z.min()
    s.centre = s.centre * k
    s.size_m = (s.size_m[0] * k, s.size_m[1] * k)


def _cuboid_faces(R: np.ndarray, centre: np.ndarray,
                  half: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, tuple[float, float]]]:
    """The six faces of a box (rotation R (3, 3), centre (3,), half side lengths (3,), m) as
    (face rotation, face centre, (width, height)) with face axes (u, v, outward normal)."""
    faces = []
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        for sign in (1.0, -1.0):
            n = sign * R[:, i]
            u, v = R[:, j], sign * R[:, k]  # keeps (u, v, n) right-handed
            faces.append((np.stack([u, v, n], axis=1), centre + half[i] * n,
                          (2.0 * half[j], 2.0 * half[k])))
    return faces


def things_builder(cfg: SimConfig, rng: np.random.Generator,
                   photos: PhotoLibrary | None = None) -> Generator[None, None, SceneLayout]:
    """A things layout (module docstring) in steps (procedural textures yield); deterministic
    given ``rng``'s state and the photo library. photos: default the config's library."""
    if photos is None:
        photos = photo_library(cfg.photo_dir)
    f, b = cfg.focal_px, cfg.baseline_m
    W, H = cfg.width, cfg.height
    K_inv = np.linalg.inv(np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]]))

    # background: covers ±50° × ±40° (wider than any ideal view here), tilted a little
    z_bg = cfg.max_depth_m * rng.uniform(0.9, 1.0)
    half_w = max(np.tan(np.deg2rad(50)), 0.6 * W / f)
    half_h = max(np.tan(np.deg2rad(40)), 0.6 * H / f)
    size_bg = (2.0 * z_bg * half_w, 2.0 * z_bg * half_h)
    bg = Surface(np.zeros((1, 1, 3), np.uint8), _rotation(rng.uniform(-0.1, 0.1),
                                                          rng.uniform(-0.1, 0.1), 0.0),
                 np.array([0.0, 0.0, z_bg]), size_bg, np.zeros(3))
    z_bg_near = float(bg.corners0()[:, 2].min())
    bg.texture = yield from _texture(rng, cfg, photos, size_bg, z_bg_near, background=True)
    surfaces = [bg]

    near = cfg.min_depth_m
    far = near + 0.97 * (z_bg_near - near)  # objects stay clear of the background
    d_near, d_far = f * b / near, f * b / far
    for _ in range(cfg.n_surfaces):
        z = f * b / rng.uniform(d_far, d_near)
        u, v = rng.uniform(-0.1, 1.1) * W, rng.uniform(-0.1, 1.1) * H
        width_px = W * float(np.exp(rng.uniform(np.log(0.06), np.log(0.55))))
        height_px = width_px * float(np.exp(rng.uniform(np.log(0.4), np.log(2.5))))
        height_px = min(height_px, 1.2 * H)
        centre = z * (K_inv @ np.array([u, v, 1.0]))
        shape = rng.random()
        if shape < P_RECTANGLE:
            R = _rotation(rng.uniform(-1.13, 1.13), rng.uniform(-0.87, 0.87),
                          rng.uniform(-np.pi, np.pi))
            s = Surface(np.zeros((1, 1, 3), np.uint8), R, centre,
                        (width_px * z / f, height_px * z / f), np.zeros(3))
            _fit_depth(s, s.corners0()[:, 2], near, far)
            nearest = float(s.corners0()[:, 2].min())
            s.texture = yield from _texture(rng, cfg, photos, s.size_m, nearest)
            surfaces.append(s)
        elif shape < P_RECTANGLE + P_CUBOID:
            R = _rotation(rng.uniform(-np.pi, np.pi), rng.uniform(-np.pi, np.pi),
                          rng.uniform(-np.pi, np.pi))
            half = 0.5 * z / f * np.array([width_px, height_px,
                                           width_px * rng.uniform(0.3, 1.5)])
            # the box's 8 corners: slide it along its ray to keep all of them in range
            signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
            corners_z = centre[2] + (signs * half) @ R[2]
            k = 1.0
            if corners_z.max() > far:
                k = far / corners_z.max()
            if corners_z.min() * k < near:
                k = near / corners_z.min()
            centre, half = centre * k, half * k
            for Rf, cf, size in _cuboid_faces(R, centre, half):
                face = Surface(np.zeros((1, 1, 3), np.uint8), Rf, cf, size, np.zeros(3))
                nearest = float(face.corners0()[:, 2].min())
                face.texture = yield from _texture(rng, cfg, photos, size, nearest)
                surfaces.append(face)
        else:
            s = _thin_structure(cfg, rng, K_inv, d_far, d_near, z_bg_near)
            s.amplitude = np.zeros(3)
            nearest = float(s.corners0()[:, 2].min())
            s.texture = yield from _texture(rng, cfg, photos, s.size_m, nearest)
            surfaces.append(s)
        yield
    return SceneLayout(surfaces)

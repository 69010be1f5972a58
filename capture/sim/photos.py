"""Real photographs as sim textures (FlyingThings3D-style scenes, capture/sim/things.py).

A :class:`PhotoLibrary` is a folder of ordinary image files (searched recursively); a texture
is a random crop of one of them, at a random scale, flipped or turned by 90°, colour-jittered
(per-channel gain, a gamma) and resized to the texel size the renderer asks for. Photos give
the sim what procedural textures lack: the structures, edges and smooth areas of real scenes.

The photos live outside the repository (``RIGD_PHOTOS`` or ``SimConfig.photo_dir``; the weights
README lists the public sources of the run's photos); without them the things style falls back
to the procedural textures. Files are read on demand (a 481×321 JPEG decodes in ~2 ms), so a
library of thousands of photos costs no memory.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from rig.errors import ConfigError

#: Environment variable naming the default photo folder.
PHOTOS_ENV = "RIGD_PHOTOS"
PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
#: Photos smaller than this (px, either side) are skipped: too little to crop from.
MIN_PHOTO_SIDE = 32
#: Largest magnification of a crop (texture px per photo px).
MAX_MAGNIFICATION = 4.0
#: A texture larger than this (px, either side) is a mosaic of crops (see ``texture``).
TILE_SIDE = 480


@dataclass(frozen=True)
class PhotoLibrary:
    """Image files to crop textures from. paths: sorted, so a seed gives the same textures."""

    paths: tuple[Path, ...]

    @classmethod
    def from_dir(cls, root: str | Path) -> PhotoLibrary:
        """Every image file under ``root`` (recursively). Raises ConfigError if there is none."""
        root = Path(root).expanduser()
        if not root.is_dir():
            raise ConfigError(f"sim.photo_dir: expected a folder of photographs, got {str(root)!r} "
                              f"(not a folder); set it (or ${PHOTOS_ENV}) to one, or leave it "
                              f"unset for procedural textures")
        paths = tuple(sorted(p for p in root.rglob("*") if p.suffix.lower() in PHOTO_SUFFIXES
                             and p.is_file()))
        if not paths:
            raise ConfigError(f"sim.photo_dir: expected image files ({', '.join(PHOTO_SUFFIXES)}) "
                              f"under {str(root)!r}, found none")
        return cls(paths)

    def __len__(self) -> int:
        return len(self.paths)

    def load(self, i: int) -> np.ndarray | None:
        """(H, W, 3) uint8 RGB of photo ``i`` (grey photos as three equal channels), or None
        if it cannot be read or is too small."""
        img = cv2.imread(str(self.paths[i]), cv2.IMREAD_COLOR)
        if img is None or min(img.shape[:2]) < MIN_PHOTO_SIDE:
            return None
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    def crop(self, rng: np.random.Generator, h: int, w: int) -> np.ndarray:
        """(h, w, 3) uint8: a random crop of a random photo (module docstring).

        The crop covers 15–100 % of the photo's shorter side with the texture's aspect (cut to
        fit), so a texture shows anything from a whole photo to a detail of it magnified.
        """
        for _ in range(8):  # a few unreadable files must not stop a render
            photo = self.load(int(rng.integers(len(self))))
            if photo is not None:
                break
        else:
            raise ConfigError(f"sim.photo_dir: could not read any of 8 random photos of "
                              f"{len(self)} (e.g. {str(self.paths[0])!r}); check the folder")
        if rng.random() < 0.5:
            photo = photo[:, ::-1]
        if rng.random() < 0.25:
            photo = np.rot90(photo, int(rng.integers(1, 4)))
        ph, pw = photo.shape[:2]
        aspect = w / h
        # at most MAX_MAGNIFICATION× magnified: more shows the resize's smoothness, not a photo
        lo = min(1.0, max(0.15, max(w / aspect, h) / (MAX_MAGNIFICATION * min(ph, pw))))
        side = rng.uniform(lo, 1.0) * min(ph, pw)
        ch, cw = side, side * aspect
        if cw > pw:  # too wide for the photo: shrink both, keep the aspect
            ch, cw = ch * pw / cw, pw
        if ch > ph:
            ch, cw = ph, cw * ph / ch
        ch, cw = max(2, int(ch)), max(2, int(cw))
        y, x = int(rng.integers(0, ph - ch + 1)), int(rng.integers(0, pw - cw + 1))
        patch = np.ascontiguousarray(photo[y:y + ch, x:x + cw])
        # area filter when shrinking (no aliasing), cubic when magnifying (no blocky texels)
        interp = cv2.INTER_AREA if w * h < cw * ch else cv2.INTER_CUBIC
        tex = cv2.resize(patch, (w, h), interpolation=interp).astype(np.float32) / 255.0
        gains = rng.uniform(0.75, 1.25, 3).astype(np.float32)
        gamma = np.float32(np.exp(rng.uniform(-0.4, 0.4)))
        tex = np.clip(tex, 0.0, 1.0) ** gamma * gains
        return np.clip(tex * 255.0 + 0.5, 0, 255).astype(np.uint8)

    def texture(self, rng: np.random.Generator, h: int, w: int) -> np.ndarray:
        """(h, w, 3) uint8: one crop, or for a texture larger than ``TILE_SIDE`` (a background)
        a grid of crops of different photos, so that it is not one photo magnified 5–10×."""
        ny, nx = -(-h // TILE_SIDE), -(-w // TILE_SIDE)
        if ny * nx == 1:
            return self.crop(rng, h, w)
        ys = np.linspace(0, h, ny + 1).astype(int)
        xs = np.linspace(0, w, nx + 1).astype(int)
        out = np.empty((h, w, 3), np.uint8)
        for i in range(ny):
            for j in range(nx):
                out[ys[i]:ys[i + 1], xs[j]:xs[j + 1]] = self.crop(
                    rng, int(ys[i + 1] - ys[i]), int(xs[j + 1] - xs[j]))
        return out


@lru_cache(maxsize=8)
def _library(root: str) -> PhotoLibrary:
    return PhotoLibrary.from_dir(root)


def photo_library(photo_dir: str | None) -> PhotoLibrary | None:
    """The library of ``photo_dir``, else of ``$RIGD_PHOTOS``, else None (procedural
    textures). Scanned once per folder and process."""
    root = photo_dir if photo_dir else os.environ.get(PHOTOS_ENV) or None
    return _library(str(Path(root).expanduser().resolve())) if root else None

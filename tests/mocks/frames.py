"""Recorded frames for camera tests: image sequences and videos written to a tmp dir.

Each frame carries its index as a row of 8 black/white blocks (bit 7 first) on a mid-grey
background, big enough to survive MJPG compression, so a test can tell which frame it got.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

BITS = 8


def frame_image(i: int, h: int = 48, w: int = 64, tint: tuple[int, int, int] = (40, 90, 200)) -> np.ndarray:
    """(h, w, 3) uint8 **BGR** frame number ``i`` (0 ≤ i < 256); ``tint`` colours the bottom half."""
    img = np.full((h, w, 3), 128, np.uint8)
    img[h // 2 :] = tint
    bw = w // BITS
    for b in range(BITS):
        on = (i >> (BITS - 1 - b)) & 1
        img[: h // 2, b * bw : (b + 1) * bw] = 255 if on else 0
    return img


def decode_index(rgb: np.ndarray) -> int:
    """Frame number encoded by :func:`frame_image` (works on RGB or BGR, lossy or not)."""
    h, w = rgb.shape[:2]
    bw = w // BITS
    value = 0
    for b in range(BITS):
        block = rgb[h // 8 : h // 2 - h // 8, b * bw + bw // 4 : (b + 1) * bw - bw // 4]
        value = (value << 1) | int(block.mean() > 128)
    return value


def write_image_sequence(folder: Path, n: int, h: int = 48, w: int = 64, start: int = 0) -> str:
    """Write PNG frames ``folder/000000.png`` … and return the ``%06d`` pattern for CAP_IMAGES."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for k in range(n):
        cv2.imwrite(str(folder / f"{k:06d}.png"), frame_image(start + k, h, w))
    return str(folder / "%06d.png")


def write_video(path: Path, n: int, fps: float = 30.0, h: int = 48, w: int = 64) -> str:
    """Write an MJPG .avi with ``n`` numbered frames; returns its path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    if not writer.isOpened():
        raise RuntimeError(f"cannot write {path}")
    for k in range(n):
        writer.write(frame_image(k, h, w))
    writer.release()
    return str(path)


def textured_scene(h: int, w: int, seed: int = 0) -> np.ndarray:
    """A (h, w, 3) uint8 random texture, smoothed so that small shifts stay correlated."""
    rng = np.random.default_rng(seed)
    tex = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    return cv2.GaussianBlur(tex, (0, 0), 1.5)

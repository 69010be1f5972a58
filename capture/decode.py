"""JPEG decoding of grabbed MJPG frames: at a reduced scale when the output needs no more, the
views of a set in parallel, and counted.

``cv2.imdecode`` releases the GIL, so a small thread pool decodes the three views of a set on
as many cores as are free; libjpeg's scaled IDCT (``IMREAD_REDUCED_COLOR_2`` / ``_4``) decodes
at 1/2 or 1/4 of the size for roughly half / a third of the work, and decoding straight to RGB
(``IMREAD_COLOR_RGB``) saves the BGR→RGB pass.

Geometry of a reduced decode: output pixel ``u'`` averages raw pixels ``s·u' … s·u' + s − 1``,
so its centre is raw ``s·u' + (s − 1)/2`` (:func:`scaled_intrinsics` uses that). Its size is
``ceil(w / s) × ceil(h / s)`` (:func:`reduced_size`).
"""

from __future__ import annotations

import math
import threading
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from rig.errors import DataError

SCALES = (1, 2, 4)
_FLAGS = {
    1: cv2.IMREAD_COLOR_RGB,
    2: (cv2.IMREAD_REDUCED_COLOR_2 & ~cv2.IMREAD_COLOR) | cv2.IMREAD_COLOR_RGB,
    4: (cv2.IMREAD_REDUCED_COLOR_4 & ~cv2.IMREAD_COLOR) | cv2.IMREAD_COLOR_RGB,
}


def reduced_size(width: int, height: int, scale: int) -> tuple[int, int]:
    """(width, height) of an image of ``width × height`` decoded at 1/``scale``."""
    return math.ceil(width / scale), math.ceil(height / scale)


def scaled_intrinsics(K: np.ndarray, scale: int) -> np.ndarray:
    """The 3×3 camera matrix of the same camera seen through a 1/``scale`` reduced decode."""
    K2 = np.asarray(K, np.float64).copy()
    if scale == 1:
        return K2
    K2[0, 0] /= scale
    K2[1, 1] /= scale
    K2[0, 1] /= scale
    K2[0, 2] = (K2[0, 2] - (scale - 1) / 2) / scale
    K2[1, 2] = (K2[1, 2] - (scale - 1) / 2) / scale
    return K2


def is_jpeg(data: np.ndarray | bytes | None) -> bool:
    """True when ``data`` (bytes, or a uint8 buffer as OpenCV's raw mode returns) is a JPEG."""
    if data is None:
        return False
    b = data.ravel()[:2].tobytes() if isinstance(data, np.ndarray) else bytes(data[:2])
    return b == b"\xff\xd8"


def decode_jpeg(data: np.ndarray | bytes, scale: int = 1) -> np.ndarray:
    """(H, W, 3) uint8 RGB from JPEG bytes, at 1/``scale`` (1, 2 or 4); DataError when corrupt."""
    if scale not in _FLAGS:
        raise ValueError(f"decode scale: expected one of {SCALES}, got {scale}")
    buf = data if isinstance(data, np.ndarray) else np.frombuffer(data, np.uint8)
    img = cv2.imdecode(buf.reshape(-1), _FLAGS[scale])
    if img is None or img.ndim != 3:
        raise DataError(f"a grabbed frame ({buf.size} bytes) is not a decodable JPEG")
    return img


class Decoder:
    """Decodes JPEGs on a small thread pool and counts what it decoded.

    threads: pool size (the views of one set decode in parallel). ``decoded`` counts images,
    ``decoded_sets`` calls of :meth:`decode_many`; tests read them to prove what was decoded.
    """

    def __init__(self, threads: int = 3):
        self.threads = max(1, int(threads))
        self._pool: ThreadPoolExecutor | None = None
        self._lock = threading.Lock()
        self.decoded = 0
        self.decoded_sets = 0

    def _executor(self) -> ThreadPoolExecutor:
        with self._lock:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(self.threads, thread_name_prefix="jpeg-decode")
            return self._pool

    def decode(self, data, scale: int = 1) -> np.ndarray:
        img = decode_jpeg(data, scale)
        with self._lock:
            self.decoded += 1
        return img

    def decode_many(self, items: dict[str, np.ndarray], scale: int = 1) -> dict[str, np.ndarray]:
        """name → JPEG bytes ⇒ name → RGB image, decoded in parallel (one on this thread)."""
        names = list(items)
        with self._lock:
            self.decoded_sets += 1
        if len(names) <= 1 or self.threads == 1:
            return {n: self.decode(items[n], scale) for n in names}
        ex = self._executor()
        futs = {n: ex.submit(self.decode, items[n], scale) for n in names[1:]}
        out = {names[0]: self.decode(items[names[0]], scale)}
        out.update({n: f.result() for n, f in futs.items()})
        return {n: out[n] for n in names}

    def close(self) -> None:
        with self._lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True)

"""The rectify stage: raw Multiview → rectified, cropped, working-size Multiview.

Undistortion, the common rotation, the crop and the resize are all folded into one fixed-point
map per view (``cv2.initUndistortRectifyMap`` straight to the working size, CV_16SC2), so a view
costs exactly one ``cv2.remap`` straight into its output array, taken from a small pool of
preallocated arrays that are reused once their consumers have let go of them. Fixed-point maps (1/32 px
interpolation steps) are about twice as fast as float maps at no visible cost.

Decode scale: when the working size needs at most a half (a quarter) of the raw resolution —
the working image is at most 1/s of the raw size and its focal length at most 1/s of every raw
camera's, i.e. adjacent rectified pixels are at least s raw pixels apart — the rectifier asks
for the raw frames decoded at 1/s (:attr:`Rectifier.decode_scale`, libjpeg's scaled IDCT) and
remaps them with maps built for the correspondingly scaled intrinsics
(:func:`capture.decode.scaled_intrinsics`); the calibration file does not change. A Multiview
says which scale its raw views were decoded at (``extra["decode_scale"]``, 1 when absent), and
its views must have exactly that size.
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass

import cv2
import numpy as np

from calibration.calibfile import Calibration, load_for_rig
from capture.decode import SCALES, reduced_size, scaled_intrinsics
from capture.multiview import Multiview
from rig.configfile import POSITIVE, setting
from rig.errors import ConfigError, DataError


@dataclass
class RectifyConfig:
    """The rig file's ``rectify:``: the rectified working size (what the network sees), px, and
    the crop margin against vignetting (fraction of the valid rectangle cut from each side)."""

    width: int = setting(640, POSITIVE)
    height: int = setting(480, POSITIVE)
    crop_margin: float = setting(0.0, (lambda v: 0 <= v < 0.5, "a fraction from 0 to 0.5"))


def choose_decode_scale(calib: Calibration, views=None) -> int:
    """The largest decode scale s in (1, 2, 4) at which no view loses resolution: the rectified
    working size is at most 1/s of the raw size and the rectified focal length at most 1/s of
    the raw focal length (so the remap samples the raw image at least s px apart)."""
    W, H = calib.rectified_size
    f_rect = float(calib.K_rect[0, 0])
    best = 1
    for s in SCALES:
        ok = True
        for v in views if views is not None else calib.views:
            c = calib.cameras[v]
            w, h = c.image_size
            f_raw = min(float(c.K[0, 0]), float(c.K[1, 1]))
            ok &= W * s <= w and H * s <= h and f_rect * s <= f_raw * (1 + 1e-6)
        if ok:
            best = s
    return best


class Rectifier:
    """Rectify Multiviews with a calibration.

    calib: the rig's calibration. views: subset of its views to rectify (default all).
    pool_size: output arrays kept per view and reused once nobody else holds them. A returned
        image is never overwritten while any reference to it (a Multiview in a queue, a slice, a
        tensor made with torch.from_numpy) is alive — the daemon's pipeline hands scenes through
        queues to other threads — and a released one is remapped into again, so a steady loop
        allocates nothing. 0 allocates fresh arrays every call.
    decode_scale: the scale raw frames should be decoded at (default: :func:`choose_decode_scale`);
        raw images of full size or of that reduced size are both remapped correctly.
    """

    def __init__(self, calib: Calibration, views=None, pool_size: int = 4,
                 decode_scale: int | None = None):
        self.calib = calib
        self.views = list(views) if views is not None else calib.views
        unknown = [v for v in self.views if v not in calib.cameras]
        if unknown:
            raise DataError(f"calibration {calib.id!r} has no camera {unknown[0]!r} "
                            f"(it has {calib.views}); re-calibrate with this camera")
        self.size = tuple(calib.rectified_size)  # (width, height)
        self.pool_size = int(pool_size)
        self.decode_scale = (choose_decode_scale(calib, self.views) if decode_scale is None
                             else int(decode_scale))
        if self.decode_scale not in SCALES:
            raise ValueError(f"decode_scale: expected one of {SCALES}, got {decode_scale}")
        self._maps: dict[int, dict[str, tuple[np.ndarray, np.ndarray]]] = {}
        self.maps = self.maps_for(1)
        self.maps_for(self.decode_scale)
        self._pool: dict[str, list[np.ndarray]] = {v: [] for v in self.views}

    def maps_for(self, scale: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """view → fixed-point remap maps for raw frames decoded at 1/``scale`` (built once)."""
        if scale not in self._maps:
            W, H = self.size
            maps = {}
            for v in self.views:
                c = self.calib.cameras[v]
                maps[v] = cv2.initUndistortRectifyMap(
                    scaled_intrinsics(c.K, scale), c.dist, c.R, self.calib.K_rect, (W, H),
                    cv2.CV_16SC2)
            self._maps[scale] = maps
        return self._maps[scale]

    def _check_size(self, view: str, image: np.ndarray, scale: int) -> None:
        w, h = self.calib.cameras[view].image_size
        got = (image.shape[1], image.shape[0])
        want = reduced_size(w, h, scale)
        if got != want:
            how = "" if scale == 1 else f" decoded at 1/{scale} of {w}×{h}"
            raise DataError(
                f"view {view!r}: image is {got[0]}×{got[1]}, calibration {self.calib.id!r} is for "
                f"{want[0]}×{want[1]}{how}; set the camera to that size or re-calibrate"
            )

    def _output(self, view: str) -> np.ndarray:
        """A free pooled (H, W, 3) array for ``view``, or a new one (pooled while room is left)."""
        pool = self._pool[view]
        for i in range(len(pool)):
            # References: the pool's list and getrefcount's own argument. Anything more is a
            # consumer still holding the image (or a view of it): leave it alone.
            if sys.getrefcount(pool[i]) <= 2:
                return pool[i]
        out = np.empty((self.size[1], self.size[0], 3), np.uint8)
        if len(pool) < self.pool_size:
            pool.append(out)
        return out

    def remap_view(self, view: str, image: np.ndarray, out: np.ndarray | None = None,
                   scale: int = 1) -> np.ndarray:
        """One raw (h, w, 3) uint8 image of ``view``, decoded at 1/``scale`` of the calibrated
        size, → rectified (H, W, 3) uint8 (into ``out``)."""
        self._check_size(view, image, scale)
        m1, m2 = self.maps_for(scale)[view]
        if out is None:
            out = np.empty((self.size[1], self.size[0], 3), np.uint8)
        cv2.remap(image, m1, m2, cv2.INTER_LINEAR, dst=out, borderMode=cv2.BORDER_CONSTANT)
        return out

    def __call__(self, mv: Multiview) -> Multiview:
        """Rectified copy of ``mv`` (rectified=True, focal_px, positions_m from the calibrated
        baselines, calibration_id); images of views outside this rectifier are dropped."""
        if mv.rectified:
            raise DataError("rectify: the Multiview is already rectified (an ideal sim source "
                            "needs no calibration; drop `calibration:` from the rig file)")
        missing = [v for v in self.views if v not in mv.images]
        if missing:
            raise DataError(f"rectify: views {missing} are missing from the capture "
                            f"(it has {mv.views}); check the rig's cameras")
        scale = int(mv.extra.get("decode_scale", 1))  # set by a source that decoded reduced
        images = {}
        for v in self.views:
            images[v] = self.remap_view(v, mv.images[v], self._output(v), scale)
        positions = {v: self.calib.cameras[v].position_m for v in self.views}
        return dataclasses.replace(
            mv,
            images=images,
            timestamps_ns={v: t for v, t in mv.timestamps_ns.items() if v in images},
            positions_m=positions,
            rectified=True,
            focal_px=self.calib.focal_px,
            calibration_id=self.calib.id,
            gt_disparity=None,  # raw-frame ground truth does not apply to the rectified frame
            occlusion={},
            extra=dict(mv.extra),
        )


def rectifier_for(cfg, source) -> Rectifier | None:
    """The rectify stage for a rig's source: None for an ideal source; a raw one needs the rig's
    calibration (the network needs rectified views), which must fit the rig (views, stops, raw
    sizes: :func:`calibration.calibfile.load_for_rig`). ``cfg``: a rig file
    (:class:`capture.source.RigSpec` with ``calibration``)."""
    if source.rectified:
        return None
    if not cfg.calibration:
        raise ConfigError(
            f"rig {cfg.name!r} ({cfg.kind}) gives raw frames and has no calibration: run "
            "`rigd calibrate` and set `calibration: FILE` in the rig file"
        )
    return Rectifier(load_for_rig(cfg))

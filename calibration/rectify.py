"""The rectify stage: raw Multiview → rectified, cropped, working-size Multiview.

Undistortion, the common rotation, the crop and the resize are all folded into one fixed-point
map per view (``cv2.initUndistortRectifyMap`` straight to the working size, CV_16SC2), so a view
costs exactly one ``cv2.remap`` straight into its output array (allocated once with
``reuse_buffers=True``). Fixed-point maps (1/32 px
interpolation steps) are about twice as fast as float maps at no visible cost.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from calibration.calibfile import Calibration
from capture.multiview import Multiview
from rig.errors import DataError


class Rectifier:
    """Rectify Multiviews with a calibration.

    calib: the rig's calibration. views: subset of its views to rectify (default all).
    reuse_buffers: True writes every call into the same output arrays, allocated once (the
        returned images stay valid only until the next call); False (default) remaps into
        fresh arrays each call. The default is False because the daemon's pipeline hands each
        rectified scene through queues to the ring buffer and the recorder on other threads,
        which may still hold the previous scene when the next one is rectified; the cost is
        small (see benchmarks/bench_rectify.py). Use True in a loop that consumes or copies
        each result before the next call.
    """

    def __init__(self, calib: Calibration, views=None, reuse_buffers: bool = False):
        self.calib = calib
        self.views = list(views) if views is not None else calib.views
        unknown = [v for v in self.views if v not in calib.cameras]
        if unknown:
            raise DataError(f"calibration {calib.id!r} has no camera {unknown[0]!r} "
                            f"(it has {calib.views}); re-calibrate with this camera")
        self.size = tuple(calib.rectified_size)  # (width, height)
        self.reuse_buffers = reuse_buffers
        self.maps: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        W, H = self.size
        for v in self.views:
            c = calib.cameras[v]
            self.maps[v] = cv2.initUndistortRectifyMap(
                c.K, c.dist, c.R, calib.K_rect, (W, H), cv2.CV_16SC2)
        self._buffers = ({v: np.empty((H, W, 3), np.uint8) for v in self.views}
                         if reuse_buffers else {})

    def remap_view(self, view: str, image: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """One raw (h, w, 3) uint8 image of ``view`` → rectified (H, W, 3) uint8 (into ``out``)."""
        want = tuple(self.calib.cameras[view].image_size)
        got = (image.shape[1], image.shape[0])
        if got != want:
            raise DataError(
                f"view {view!r}: image is {got[0]}×{got[1]}, calibration {self.calib.id!r} is for "
                f"{want[0]}×{want[1]}; set the camera to that size or re-calibrate"
            )
        m1, m2 = self.maps[view]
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
        images = {}
        for v in self.views:
            out = self._buffers[v] if self.reuse_buffers else None
            images[v] = self.remap_view(v, mv.images[v], out)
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

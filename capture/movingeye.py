"""The moving-eye rig: one camera on a linear rail, one image per stop.

Per scene: for each configured stop, move and wait until the rail reports it is there and still,
settle, then take a frame grabbed after the settle *and* after ``buffer_size`` + 1 further
grabs — V4L2 queues up to ``buffer_size`` frames, so the first frames after a stop can have
been exposed while the carriage was still moving, and the first grab that *returns* after the
settle may have been *exposed* before it (the one extra grab covers that). After the last stop
the rail returns to the first stop and takes one more frame; if it does not agree with the
first one, something in the scene moved while the camera slid, and the scene is rejected
(counted; the rig carries on with the next attempt).

View naming by stop order: the middle stop ``(N − 1) // 2`` is ``center``; the stops before it
are ``left``, ``left2``, … (nearest first), the stops after it ``right``, ``right2``, … So three
stops are left/center/right, two stops are center/right. The rail direction from the first stop
to the last is the rig's +x: positions are the *measured* stop positions relative to the center
stop, in metres, negative for the left views.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import cv2
import numpy as np

from capture.camera import Camera, CameraConfig, Frame
from capture.multiview import Multiview
from capture.rail.base import Rail, RailConfig
from capture.source import RigSource, RigSpec
from rig.errors import ConfigError, DataError

log = logging.getLogger("rigd.capture.movingeye")


class SceneMovedError(DataError):
    """The re-capture at the first stop differs from the first image: the scene was not static."""


def stop_view_names(n: int) -> list[str]:
    """View name of each of ``n`` stops, in stop order (see the module docstring)."""
    if n < 2:
        raise ConfigError(f"rail.stops_mm: a moving-eye rig needs at least two stops, got {n}")
    c = (n - 1) // 2
    names = []
    for i in range(n):
        if i == c:
            names.append("center")
        else:
            side, k = ("left", c - i) if i < c else ("right", i - c)
            names.append(side if k == 1 else f"{side}{k}")
    return names


def scene_change(a: np.ndarray, b: np.ndarray, width: int = 160) -> dict[str, float]:
    """How different two images of the same viewpoint are.

    a, b: (H, W, 3) uint8. Both are reduced to grey at ``width`` px (area averaging: sensor noise
    and sub-pixel repeatability of the rail wash out) and compared by normalised cross-correlation
    (1 = same structure, robust to a small exposure change) and mean absolute difference in
    [0, 1]. Returns {'ncc', 'mad'}.
    """
    if a.shape != b.shape:
        return {"ncc": 0.0, "mad": 1.0}

    def prep(img: np.ndarray) -> np.ndarray:
        g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        h, w = g.shape
        if w > width:
            g = cv2.resize(g, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)
        return g.astype(np.float64)

    ga, gb = prep(a), prep(b)
    da, db = ga - ga.mean(), gb - gb.mean()
    denom = float(np.sqrt((da * da).sum() * (db * db).sum()))
    # Flat images: correlation is undefined; equal flat images are "the same".
    ncc = float((da * db).sum() / denom) if denom > 1e-9 else (1.0 if np.allclose(ga, gb, atol=2) else 0.0)
    mad = float(np.abs(ga - gb).mean() / 255.0)
    return {"ncc": ncc, "mad": mad}


class MovingEyeRig(RigSource):
    """One camera + one rail → a Multiview per scene.

    Args:
        camera: the camera (not yet opened); rail: the rail (not yet opened).
        stops_mm: stop positions in order (first = leftmost view).
        settle_s: wait after each stop before frames count.
        buffer_size: frames the device may hold; that many grabs after the settle, and one
            more, are skipped.
        min_ncc, max_mad: the re-capture at the first stop must have at least this correlation
            and at most this mean absolute difference with the first image.
        scene_attempts: capture() retries a rejected scene this often, then raises SceneMovedError.
        frame_timeout_s: how long to wait for one frame at a stop.
    """

    kind = "moving-eye"

    def __init__(self, camera: Camera, rail: Rail, stops_mm: list[float], settle_s: float, *,
                 buffer_size: int = 4, min_ncc: float = 0.9, max_mad: float = 0.08,
                 scene_attempts: int = 3, frame_timeout_s: float = 3.0,
                 sleep: Callable[[float], None] = time.sleep):
        self.names = stop_view_names(len(stops_mm))
        if len(set(stops_mm)) != len(stops_mm):
            raise ConfigError(f"rail.stops_mm: stops must differ, got {stops_mm}")
        self.camera = camera
        self.rail = rail
        self.stops_mm = list(stops_mm)
        self.settle_s = settle_s
        self.buffer_size = buffer_size
        self.min_ncc, self.max_mad = min_ncc, max_mad
        self.scene_attempts = max(1, scene_attempts)
        self.frame_timeout_s = frame_timeout_s
        self._sleep = sleep
        self.seq = 0
        self.scenes = 0
        self.rejected = 0
        self.last_change: dict[str, float] = {}
        self._open = False

    @classmethod
    def from_config(cls, cfg: RigSpec,
                    make_camera: Callable[[str, CameraConfig], Camera] | None = None,
                    make_rail: Callable[[RailConfig], Rail] | None = None, **kwargs) -> MovingEyeRig:
        """Build from a RigSpec (its single camera and its rail). ``make_camera(view, cfg)`` and
        ``make_rail(cfg)`` are seams for tests; defaults are OpenCVCamera and :func:`make_rail`."""
        if cfg.rail is None or len(cfg.cameras) != 1:
            raise ConfigError("a moving-eye rig needs exactly one camera and a rail section")
        ((view, cam_cfg),) = cfg.cameras.items()
        if make_camera is None:
            from capture.opencv_camera import OpenCVCamera

            def make_camera(v: str, c: CameraConfig) -> Camera:
                return OpenCVCamera(c, v)

        if make_rail is None:
            from capture.rail.factory import make_rail
        r = cfg.rail
        return cls(make_camera(view, cam_cfg), make_rail(r), r.stops_mm, r.settle_s,
                   buffer_size=cam_cfg.buffer_size, **kwargs)

    # ---- RigSource -------------------------------------------------------------------
    def open(self) -> None:
        if self._open:
            return
        self.rail.open()
        try:
            self.camera.open()
        except BaseException:
            self.rail.close()
            raise
        self._open = True

    def close(self) -> None:
        try:
            self.camera.close()
        finally:
            self.rail.close()
            self._open = False

    def _frame_at(self, stop_mm: float) -> tuple[float, Frame]:
        """Move to a stop, settle, and take a frame that cannot predate the stop."""
        actual = self.rail.move_to(stop_mm)
        if self.settle_s > 0:
            self._sleep(self.settle_s)
        # "Next grab after now", then skip what the device queue may still hold, plus the one
        # grab that returned after now but may have been exposed before it (a grab's timestamp
        # is taken when it returns: a loaded machine delayed it past the request, and the rig
        # took a frame from mid-move: tests/test_movingeye.py failed so once in four full
        # suite runs; the late-stamp test there fails without the extra grab)
        frame = self.camera.read(self.frame_timeout_s, skip=self.buffer_size + 1)
        return actual, frame

    def _capture_once(self) -> Multiview:
        frames: dict[str, Frame] = {}
        actual: dict[str, float] = {}
        for view, stop in zip(self.names, self.stops_mm, strict=True):
            actual[view], frames[view] = self._frame_at(stop)
        back_mm, again = self._frame_at(self.stops_mm[0])
        first = frames[self.names[0]]
        change = scene_change(first.image, again.image)
        self.last_change = change
        if change["ncc"] < self.min_ncc or change["mad"] > self.max_mad:
            raise SceneMovedError(
                f"moving-eye: the scene moved while the camera slid (re-capture at the first stop: "
                f"correlation {change['ncc']:.3f} < {self.min_ncc} or difference {change['mad']:.3f} "
                f"> {self.max_mad}); scene rejected — keep the scene still, or check the rail "
                f"returns to {self.stops_mm[0]:g} mm (it reported {back_mm:g} mm)"
            )
        direction = 1.0 if self.stops_mm[-1] > self.stops_mm[0] else -1.0
        center = actual["center"]
        positions = {v: direction * (actual[v] - center) / 1000.0 for v in self.names}
        return Multiview(
            images={v: f.image for v, f in frames.items()},
            timestamps_ns={v: f.timestamp_ns for v, f in frames.items()},
            positions_m=positions,
            rig_kind=self.kind,
            rectified=False,
            camera_ids={v: self.camera.identity for v in self.names},
            camera_settings={v: self.camera.settings for v in self.names},
            seq=self.seq,
            extra={
                "stops_mm": dict(actual),
                "scene_change": change,
                "rail_position_known": self.rail.position_known,
            },
        )

    def capture(self) -> Multiview:
        if not self._open:
            self.open()
        last: SceneMovedError | None = None
        for _ in range(self.scene_attempts):
            try:
                mv = self._capture_once()
            except SceneMovedError as e:
                self.rejected += 1
                log.warning("%s", e)
                last = e
                continue
            self.seq += 1
            self.scenes += 1
            return mv
        raise last  # type: ignore[misc]  # scene_attempts ≥ 1, so last is set

    def stats(self) -> dict[str, float]:
        out = {"scenes": float(self.scenes), "scenes_rejected": float(self.rejected)}
        if self.last_change:
            out.update({f"scene_{k}": v for k, v in self.last_change.items()})
        out.update({f"camera.{k}": v for k, v in self.camera.stats.as_dict().items()})
        return out

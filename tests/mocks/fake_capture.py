"""Duck-typed cv2.VideoCapture fakes for what a recording cannot show: V4L2 property handling,
native error text at stream start, dead devices, and a camera riding a (simulated) rail.

They go through :class:`capture.opencv_camera.OpenCVCamera`'s ``capture_factory`` seam; the
driver code above them is the real one.
"""

from __future__ import annotations

import collections
import os
import threading
import time
from collections.abc import Callable

import cv2
import numpy as np

from tests.mocks.frames import frame_image


class FakeV4L2Capture:
    """A V4L2-like camera.

    params: open-time properties as given to VideoCapture (pairs).
    refuse: prop id → the value the camera keeps whatever is set (a camera that silently refuses).
    stderr_on_first_grab: text written to fd 2 at the first grab, which then fails (the way
        OpenCV reports ``VIDIOC_STREAMON`` errors).
    dead_after: grabs that succeed before every later grab fails (unplugged, stalled).
    """

    def __init__(self, source, api, params, *, fps: float = 200.0, refuse: dict | None = None,
                 stderr_on_first_grab: str | None = None, dead_after: int | None = None,
                 opened: bool = True, size: tuple[int, int] = (48, 64)):
        self.source, self.api = source, api
        self.props: dict[int, float] = {}
        for k in range(0, len(params), 2):
            self.props[params[k]] = float(params[k + 1])
        self.refuse = refuse or {}
        self.props.update(self.refuse)
        self.period = 1.0 / fps
        self.stderr_msg = stderr_on_first_grab
        self.dead_after = dead_after
        self.opened = opened
        self.h, self.w = size
        self.grabs = 0
        self.released = False

    def isOpened(self) -> bool:
        return self.opened and not self.released

    def set(self, prop: int, value: float) -> bool:
        if prop not in self.refuse:
            self.props[prop] = float(value)
        return True

    def get(self, prop: int) -> float:
        return self.props.get(prop, 0.0)

    def grab(self) -> bool:
        time.sleep(self.period)
        if self.stderr_msg is not None and self.grabs == 0:
            os.write(2, self.stderr_msg.encode() + b"\n")
            return False
        if self.dead_after is not None and self.grabs >= self.dead_after:
            return False
        self.grabs += 1
        return True

    def retrieve(self):
        return True, frame_image(self.grabs % 256, self.h, self.w)

    def release(self) -> None:
        self.released = True


def fake_factory(**kwargs) -> tuple[Callable, list[FakeV4L2Capture]]:
    """A capture factory that builds FakeV4L2Capture(**kwargs) and records every instance."""
    made: list[FakeV4L2Capture] = []

    def factory(source, api, params):
        cap = FakeV4L2Capture(source, api, params, **kwargs)
        made.append(cap)
        return cap

    return factory, made


class RailViewCapture:
    """A camera on a rail looking at a wide textured scene.

    Each grab shows ``scene()[:, x0 : x0 + w]`` with ``x0 = margin + round(position_mm() ·
    px_per_mm)`` as it was ``latency_frames`` grabs ago: frames come out of the camera's queue
    late, so a frame grabbed right after the rail stops can still show it moving.
    """

    def __init__(self, position_mm: Callable[[], float], scene: Callable[[], np.ndarray], *,
                 w: int = 64, px_per_mm: float = 0.5, margin: int = 8, fps: float = 200.0,
                 latency_frames: int = 2):
        self.position_mm = position_mm
        self.scene = scene
        self.w, self.px_per_mm, self.margin = w, px_per_mm, margin
        self.period = 1.0 / fps
        self.queue: collections.deque[np.ndarray] = collections.deque()
        self.latency = latency_frames
        self.current: np.ndarray | None = None
        self.lock = threading.Lock()
        self.props: dict[int, float] = {}
        self.released = False

    def isOpened(self) -> bool:
        return not self.released

    def set(self, prop, value) -> bool:
        self.props[prop] = float(value)
        return True

    def get(self, prop) -> float:
        return self.props.get(prop, 0.0)

    def _expose(self) -> np.ndarray:
        x0 = self.margin + int(round(self.position_mm() * self.px_per_mm))
        view = self.scene()[:, x0 : x0 + self.w]
        return cv2.cvtColor(np.ascontiguousarray(view), cv2.COLOR_RGB2BGR)

    def grab(self) -> bool:
        time.sleep(self.period)
        self.queue.append(self._expose())
        while len(self.queue) > self.latency + 1:
            self.queue.popleft()
        self.current = self.queue[0]
        return True

    def retrieve(self):
        return True, self.current.copy()

    def release(self) -> None:
        self.released = True

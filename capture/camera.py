"""The camera interface every camera backend implements, and the frame/counter types it hands out.

A camera runs its own reader thread that keeps draining the device and timestamps every grab
(``time.monotonic_ns``); a consumer asks for a frame with :meth:`Camera.request` (non-blocking,
returns a Future) or :meth:`Camera.read` (blocking). Only requested frames are decoded, so grabbing
at the full frame rate stays cheap. A request with ``encoded=True`` is answered with the
compressed bytes as grabbed (MJPG), not decoded at all: the multi-eye rig checks a set's skew
first and decodes only the sets a consumer takes (:mod:`capture.decode`).
"""

from __future__ import annotations

import abc
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass, field

import numpy as np

from rig.configfile import NON_NEGATIVE, POSITIVE, setting
from rig.errors import DeviceError


@dataclass
class CameraConfig:
    """One camera (the rig file's ``cameras.<view>``). ``source`` is ``/dev/videoN``, a
    ``/dev/v4l/by-id/...`` path, an integer index, a video file or an image-sequence pattern
    (``dir/%06d.png``), all opened through OpenCV. Units: px, frames/s, kelvin."""

    source: str = ""
    width: int = setting(1920, POSITIVE)
    height: int = setting(1080, POSITIVE)
    fps: float = setting(30.0, POSITIVE)
    fourcc: str = setting("MJPG", (lambda v: len(v) == 4, "a four-character code such as MJPG or YUYV"))
    buffer_size: int = setting(4, (lambda v: 1 <= v <= 10, "an integer from 1 to 10"))
    # Manual settings: None leaves the camera's own value. They must match across cameras,
    # or the photometric loss compares differently exposed images.
    exposure: float | None = None
    gain: float | None = setting(None, NON_NEGATIVE)
    white_balance_k: float | None = setting(
        None, (lambda v: 1000 <= v <= 15000, "a colour temperature from 1000 to 15000 K"))
    serial: str | None = None
    # recordings only (a video file or an image sequence): rewind at the end and play again;
    # false: the end of the recording ends the run, with a summary line that says so
    loop: bool = False


class RecordingEnded(DeviceError):
    """A recording used as a camera source reached its end (and does not loop). Not a device
    fault to reopen: the pipeline ends the capture cleanly, and the run says so."""

    retryable = False


@dataclass
class Frame:
    """One grabbed frame: decoded, or still compressed.

    image: (H, W, 3) uint8 RGB; None while only the compressed bytes are held.
    timestamp_ns: ``time.monotonic_ns()`` (or the injected clock) right after the grab returned.
    index: running grab number of this camera (counts every grab, decoded or not).
    data: the JPEG bytes as grabbed (uint8 buffer) for an ``encoded`` request answered from an
        MJPG stream; None when the backend cannot hand them over (then ``image`` is set).
    """

    image: np.ndarray | None
    timestamp_ns: int
    index: int
    data: np.ndarray | None = None


@dataclass
class CameraStats:
    """Counters of one camera since it was created (they survive reconnects).

    grabbed: frames dequeued with grab(); decoded: frames decoded by the reader thread
    (compressed frames handed over undecoded are counted in ``handed_encoded``);
    dropped: grabbed frames nobody asked for (superseded before a consumer took them);
    read_failures: grab()/retrieve() calls that returned nothing; reconnects: successful reopens
    after a stall or unplug; connected: whether the device is open right now;
    last_error: the last failure, in words (empty when none).
    """

    grabbed: int = 0
    decoded: int = 0
    dropped: int = 0
    read_failures: int = 0
    reconnects: int = 0
    connected: bool = False
    last_grab_ns: int | None = None
    last_error: str = ""
    extra: dict = field(default_factory=dict)
    handed_encoded: int = 0

    def as_dict(self) -> dict[str, float]:
        """Numeric counters for logs/viewer (``connected`` as 0/1)."""
        return {
            "grabbed": float(self.grabbed),
            "decoded": float(self.decoded),
            "dropped": float(self.dropped),
            "read_failures": float(self.read_failures),
            "reconnects": float(self.reconnects),
            "connected": 1.0 if self.connected else 0.0,
            "handed_encoded": float(self.handed_encoded),
        }


class Camera(abc.ABC):
    """A camera with a reader thread. Use as a context manager or call open()/close()."""

    #: view/role name this camera plays in the rig (``left``, ``center`` …)
    name: str = "camera"

    @abc.abstractmethod
    def open(self) -> None:
        """Open the device and start the reader thread; raise DeviceError with advice on failure."""

    @abc.abstractmethod
    def close(self) -> None:
        """Stop the reader thread and release the device. Safe to call twice."""

    @abc.abstractmethod
    def request(self, not_before_ns: int | None = None, skip: int = 0,
                encoded: bool = False) -> Future[Frame]:
        """Ask for the first frame grabbed at or after ``not_before_ns`` (default: the next grab
        after this call), skipping ``skip`` such grabs first. Returns at once; the reader thread
        decodes that frame and completes the Future (or fails it with DeviceError on close).
        ``encoded``: hand over the compressed bytes (``Frame.data``) instead of decoding, where
        the stream is MJPG."""

    @abc.abstractmethod
    def grab_times(self) -> list[int]:
        """Timestamps (ns) of the most recent grabs, oldest first (cheap; no decoding)."""

    @property
    @abc.abstractmethod
    def stats(self) -> CameraStats:
        """A snapshot of the counters."""

    @property
    @abc.abstractmethod
    def identity(self) -> str:
        """Stable identity (by-id path, USB serial, or the recording path)."""

    @property
    @abc.abstractmethod
    def settings(self) -> dict:
        """What the camera reported back for each setting after opening (width, fps, exposure …)."""

    @property
    @abc.abstractmethod
    def period_ns(self) -> int:
        """Nominal frame period in ns (from the configured or reported fps)."""

    def read(self, timeout_s: float, not_before_ns: int | None = None, skip: int = 0) -> Frame:
        """Block until a frame as in :meth:`request` arrives; DeviceError after ``timeout_s``."""
        fut = self.request(not_before_ns=not_before_ns, skip=skip)
        try:
            return fut.result(timeout=timeout_s)
        except FutureTimeout:
            fut.cancel()
            st = self.stats
            why = f" (last error: {st.last_error})" if st.last_error else ""
            raise DeviceError(
                f"camera {self.name} ({self.identity}): no frame within {timeout_s:.1f} s"
                f"{why}; check that it is plugged in and streaming (`rigd devices`)"
            ) from None

    def __enter__(self) -> Camera:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

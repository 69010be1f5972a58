"""OpenCV camera driver: V4L2 devices and recordings through one code path, with a reader thread.

Sources (``CameraConfig.source``):
- ``/dev/videoN``, ``/dev/v4l/by-id/...`` or an integer index → V4L2 device; fourcc, size, fps and
  buffer size are passed as open-time properties (setting them later restarts the stream), then
  exposure, gain and white balance are locked to the configured manual values and read back;
- ``dir/%06d.png`` → image sequence (``cv2.CAP_IMAGES``); anything else → a video file.

The reader thread grabs continuously (devices, paced recordings) or on demand (unpaced
recordings), stamps every grab with the clock, and retrieves only the grabs a consumer asked for.
An MJPG stream (a V4L2 device with fourcc MJPG, an MJPG recording) is opened in OpenCV's raw mode
(``CAP_PROP_CONVERT_RGB = 0`` on V4L2, ``CAP_PROP_FORMAT = -1`` on FFmpeg), so that neither
``grab`` nor ``retrieve`` decodes: a request with ``encoded=True`` gets the JPEG bytes as grabbed,
any other request a frame decoded here straight to RGB (:func:`capture.decode.decode_jpeg`).
Other streams are decoded by ``retrieve`` and converted BGR→RGB once here. A stalled or vanished source is released and
reopened with bounded exponential backoff inside the thread; consumers see a timeout at worst.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import os
import re
import tempfile
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2

from capture.camera import Camera, CameraConfig, CameraStats, Frame, RecordingEnded
from capture.decode import decode_jpeg, is_jpeg
from rig.errors import ConfigError, DataError, DeviceError

log = logging.getLogger("rigd.capture.opencv_camera")

CaptureFactory = Callable[[Any, int, list[int]], Any]
"""(source, api, open-time params) → an object with the cv2.VideoCapture methods used here."""


def default_capture_factory(source: Any, api: int, params: list[int]) -> Any:
    return cv2.VideoCapture(source, api, params)


# --------------------------------------------------------------------------- sources

@dataclass(frozen=True)
class SourceSpec:
    """What a ``source`` string means: kind ``device``/``images``/``video``, the argument for
    VideoCapture (path or int index) and the OpenCV backend id."""

    kind: str
    arg: Any
    api: int

    @property
    def recorded(self) -> bool:
        return self.kind != "device"


def classify_source(source: str) -> SourceSpec:
    """Map a CameraConfig.source string to how OpenCV opens it (pure; no file access)."""
    s = str(source).strip()
    if not s:
        raise DeviceError("camera source: expected a device path, by-id path, index or recording, got nothing")
    if re.fullmatch(r"\d+", s):
        return SourceSpec("device", int(s), cv2.CAP_V4L2)
    if s.startswith("/dev/"):
        return SourceSpec("device", s, cv2.CAP_V4L2)
    if "%" in s:
        return SourceSpec("images", s, cv2.CAP_IMAGES)
    return SourceSpec("video", s, cv2.CAP_ANY)


def fourcc_code(text: str) -> int:
    return cv2.VideoWriter_fourcc(*text)


def fourcc_text(code: float) -> str:
    c = int(code)
    return "".join(chr((c >> (8 * i)) & 0xFF) for i in range(4)) if c > 0 else ""


# --------------------------------------------------------------------------- failure advice

_ADVICE = (
    (
        re.compile(r"No space left on device|errno=28", re.I),
        "the USB bus is out of bandwidth (VIDIOC_STREAMON: No space left on device): use MJPG, "
        "lower the fps or resolution, or spread the cameras over different USB controllers/root hubs",
    ),
    (
        re.compile(r"Permission denied|errno=13", re.I),
        "permission denied: add the user to the video group (sudo usermod -aG video $USER, then log "
        "in again) or install systemd/99-rigd.rules",
    ),
    (
        re.compile(r"Device or resource busy|errno=16", re.I),
        "the device is busy: another program is streaming from it (find it with `fuser <device>`) "
        "and must be closed first",
    ),
)


def advice_for(text: str) -> str | None:
    """Advice for a known V4L2/OpenCV failure found in ``text`` (native log output), else None."""
    for pattern, advice in _ADVICE:
        if pattern.search(text):
            return advice
    return None


_TAP_LOCK = threading.Lock()


@contextlib.contextmanager
def native_stderr_tap():
    """Capture what native code (OpenCV's V4L2 backend) writes to file descriptor 2.

    OpenCV reports errno-level failures (``VIDIOC_STREAMON: No space left on device``) only as
    log text, never to Python, so opening and the first grab run with fd 2 pointed at a
    temporary file; the text is replayed to the real stderr afterwards so nothing is lost.
    Yields a list that holds the captured text after the block. One tap at a time (fd 2 is
    process-wide), which also serialises stream starts across cameras.
    """
    out: list[str] = []
    with _TAP_LOCK:
        try:
            saved = os.dup(2)
        except OSError:  # no fd 2 (daemonised without stderr): nothing to capture
            yield out
            return
        with tempfile.TemporaryFile() as tmp:
            os.dup2(tmp.fileno(), 2)
            try:
                yield out
            finally:
                os.dup2(saved, 2)
                os.close(saved)
                tmp.seek(0)
                data = tmp.read()
                text = data.decode("utf-8", "replace")
                out.append(text)
                if data:
                    with contextlib.suppress(OSError):
                        os.write(2, data)


# --------------------------------------------------------------------------- the driver

@dataclass
class _Request:
    not_before_ns: int | None
    skip: int
    future: Future
    encoded: bool = False


MJPG_CODES = ("MJPG", "mjpg", "MJPE", "AVRn", "LJPG", "JPEG", "jpeg")


def enable_raw_mode(cap: Any, kind: str) -> bool:
    """Ask OpenCV to hand over the compressed buffers of ``cap`` undecoded; True when accepted.
    V4L2 takes ``CAP_PROP_CONVERT_RGB = 0``, FFmpeg ``CAP_PROP_FORMAT = -1``."""
    props = ((cv2.CAP_PROP_CONVERT_RGB, 0.0), (cv2.CAP_PROP_FORMAT, -1.0))
    if kind != "device":
        props = props[::-1]
    for prop, value in props:
        try:
            if cap.set(prop, value):
                return True
        except cv2.error:
            continue
    return False


class OpenCVCamera(Camera):
    """A camera (or recording) read through ``cv2.VideoCapture`` by a reader thread.

    Args:
        cfg: the camera's config (source, size, fps, fourcc, buffer size, manual settings).
        name: role in the rig (``left``/``center``/…), used in messages.
        capture_factory: seam that builds the VideoCapture (tests hand in fakes).
        clock: timestamp source in ns (default ``time.monotonic_ns``; tests inject offsets).
        pace: recordings only: True → grab at ``cfg.fps`` on a grid of the monotonic clock like a
            free-running camera; False → grab one frame per request (frame-exact replay).
        loop: recordings only: rewind at the end instead of ending (default: ``cfg.loop``);
            at the end of a recording that does not loop, requests fail with
            :class:`~capture.camera.RecordingEnded`.
        stall_periods, min_stall_s: no frame for max(min_stall_s, stall_periods × period) → the
            source counts as stalled and is reopened.
        backoff_s: (first, max) delay between reopen attempts; doubles per failure.
        keep_compressed: open MJPG streams in raw mode (see the module docstring); False
            decodes every retrieved frame in OpenCV, as a plain VideoCapture does.
    """

    def __init__(
        self,
        cfg: CameraConfig,
        name: str = "camera",
        *,
        capture_factory: CaptureFactory | None = None,
        clock: Callable[[], int] = time.monotonic_ns,
        pace: bool = True,
        loop: bool | None = None,
        stall_periods: float = 5.0,
        min_stall_s: float = 0.5,
        backoff_s: tuple[float, float] = (0.05, 2.0),
        history: int = 64,
        keep_compressed: bool = True,
    ):
        self.cfg = cfg
        self.name = name
        self.spec = classify_source(cfg.source)
        self._factory = capture_factory or default_capture_factory
        self._clock = clock
        self._pace = pace and self.spec.recorded
        self._on_demand = self.spec.recorded and not pace
        self._loop = cfg.loop if loop is None else loop
        if cfg.loop and not self.spec.recorded:
            raise ConfigError(
                f"cameras.{name}.loop: only a recording (video file or image sequence) can loop; "
                f"{cfg.source!r} is a live camera: remove loop"
            )
        self._period_ns = int(1e9 / cfg.fps)
        self._stall_ns = int(max(min_stall_s, stall_periods / cfg.fps) * 1e9)
        self._backoff = backoff_s
        self._cap: Any = None
        self._cond = threading.Condition()
        self._requests: list[_Request] = []
        self._times: collections.deque[int] = collections.deque(maxlen=history)
        self._stats = CameraStats()
        self._settings: dict = {}
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._ended: str | None = None
        self._index = 0
        self._frames_in_source = 0  # frame count of a recording (0 = unknown)
        self._grabs_since_open = 0
        self._keep_compressed = keep_compressed
        self.raw_mode = False  # the open stream hands over JPEG bytes (set at each connect)

    # ---- Camera interface ------------------------------------------------------------
    @property
    def identity(self) -> str:
        if self.cfg.serial:
            return self.cfg.serial
        if self.spec.kind == "device":
            return _by_id_for(self.spec.arg) or str(self.spec.arg)
        return str(Path(self.cfg.source).absolute())

    @property
    def settings(self) -> dict:
        return dict(self._settings)

    @property
    def period_ns(self) -> int:
        return self._period_ns

    @property
    def stats(self) -> CameraStats:
        with self._cond:
            s = self._stats
            return CameraStats(
                s.grabbed, s.decoded, s.dropped, s.read_failures, s.reconnects, s.connected,
                s.last_grab_ns, s.last_error, dict(s.extra), s.handed_encoded,
            )

    def grab_times(self) -> list[int]:
        with self._cond:
            return list(self._times)

    def open(self) -> None:
        if self._thread is not None:
            return
        self._stop.clear()
        self._ended = None  # reopening a recording starts it again
        self._connect()  # the first open raises to the caller; later ones retry in the thread
        self._thread = threading.Thread(target=self._run, name=f"camera-{self.name}", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self._release()
        self._fail_pending(f"camera {self.name}: closed")

    def request(self, not_before_ns: int | None = None, skip: int = 0,
                encoded: bool = False) -> Future[Frame]:
        fut: Future[Frame] = Future()
        with self._cond:
            if self._ended is not None:
                fut.set_exception(RecordingEnded(self._ended))
                return fut
            if self._thread is None:
                fut.set_exception(DeviceError(f"camera {self.name}: not open; call open() first"))
                return fut
            # "next grab after this call" is expressed as a time bound, so a request never
            # takes a frame that was grabbed before it was made.
            nb = self._clock() if not_before_ns is None else not_before_ns
            self._requests.append(_Request(nb, max(0, skip), fut, encoded))
            self._cond.notify_all()
        return fut

    # ---- opening ---------------------------------------------------------------------
    def _open_params(self) -> list[int]:
        c = self.cfg
        params = [
            cv2.CAP_PROP_FOURCC, fourcc_code(c.fourcc),
            cv2.CAP_PROP_FRAME_WIDTH, c.width,
            cv2.CAP_PROP_FRAME_HEIGHT, c.height,
            cv2.CAP_PROP_FPS, int(round(c.fps)),
            cv2.CAP_PROP_BUFFERSIZE, c.buffer_size,
        ]
        # A grab on an unplugged camera would otherwise block for OpenCV's default 10 s.
        params += [cv2.CAP_PROP_READ_TIMEOUT_MSEC, int(self._stall_ns / 1e6)]
        return params

    def _precheck(self) -> None:
        """Say what is wrong before OpenCV turns it into a bare 'can't open'."""
        spec = self.spec
        if spec.kind == "device":
            self._check_serial()
            if isinstance(spec.arg, str):
                if not os.path.exists(spec.arg):
                    raise DeviceError(
                        f"camera {self.name}: {spec.arg} not found; is it plugged in? "
                        "`rigd devices` lists the cameras present"
                    )
                if not os.access(spec.arg, os.R_OK | os.W_OK):
                    raise DeviceError(f"camera {self.name}: {spec.arg}: {_ADVICE[1][1]}")
            return
        path = Path(spec.arg)
        folder = path.parent if spec.kind == "images" else path
        if not folder.exists():
            raise DeviceError(
                f"camera {self.name}: recording {str(folder)!r} not found; check the source path"
            )

    def _check_serial(self) -> None:
        """With ``serial`` set, the node must be that camera: /dev/videoN numbers follow plug
        order, so after a re-plug they can point at another camera of the rig."""
        want = self.cfg.serial
        if not want:
            return
        link = _by_id_for(self.spec.arg)
        if link is None:
            log.warning("camera %s: cannot verify serial %s of %s (no /dev/v4l/by-id link)",
                        self.name, want, self.spec.arg)
        elif want not in Path(link).name:
            raise DeviceError(
                f"camera {self.name}: {self.spec.arg} is {Path(link).name}, expected serial {want}; "
                "the cameras were re-plugged or swapped: use /dev/v4l/by-id paths as sources "
                "(`rigd devices`)"
            )

    def _connect(self) -> None:
        """Open and configure the source; raise DeviceError (with advice) when it fails."""
        self._precheck()
        spec = self.spec
        first_ok = False
        ts = 0
        tap = native_stderr_tap() if spec.kind == "device" else contextlib.nullcontext([])
        with tap as native:
            params = self._open_params() if spec.kind == "device" else []
            cap = self._factory(spec.arg, spec.api, params)
            opened = bool(cap.isOpened())
            if opened and spec.kind == "device":
                settings = self._apply_controls(cap)
                # V4L2 starts streaming at the first grab: that is where bandwidth and busy
                # errors appear, so it happens inside the tap.
                first_ok = bool(cap.grab())
                ts = self._clock()
        text = "".join(native)
        if not opened:
            advice = advice_for(text)
            if spec.recorded:
                what = "no frames found" if spec.kind == "images" else "not a readable video"
                raise DeviceError(f"camera {self.name}: recording {spec.arg!r}: {what}")
            raise DeviceError(
                f"camera {self.name}: {spec.arg} could not be opened"
                + (f": {advice}" if advice else " by OpenCV's V4L2 backend; `rigd devices` lists the cameras present")
            )
        if spec.kind == "device" and not first_ok:
            cap.release()
            advice = advice_for(text)
            raise DeviceError(
                f"camera {self.name}: {spec.arg} opened but delivered no frame"
                + (f": {advice}" if advice else "; check the cable and that no other program streams it")
            )
        if spec.recorded:
            settings = {
                "source": str(spec.arg),
                "fps": float(self.cfg.fps),
                "width": float(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
                "height": float(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
            }
            self._frames_in_source = max(0, int(cap.get(cv2.CAP_PROP_FRAME_COUNT)))
        raw = False
        if self._keep_compressed and spec.kind != "images":
            codec = self.cfg.fourcc if spec.kind == "device" else fourcc_text(cap.get(cv2.CAP_PROP_FOURCC))
            raw = codec in MJPG_CODES and enable_raw_mode(cap, spec.kind)
        with self._cond:
            self.raw_mode = raw
            self._cap = cap
            self._settings = settings
            self._stats.connected = True
            self._stats.last_grab_ns = None
            self._grabs_since_open = 0
        self._last_good = time.monotonic_ns()
        if first_ok:
            self._on_grab(ts)

    def _apply_controls(self, cap: Any) -> dict:
        """Lock exposure/gain/white balance to the config, read everything back, warn on refusals."""
        c = self.cfg
        wanted: list[tuple[str, int, float]] = []
        if c.exposure is not None:
            # V4L2 exposure_auto is passed raw: 1 = manual, 3 = aperture priority.
            wanted += [("auto_exposure", cv2.CAP_PROP_AUTO_EXPOSURE, 1.0),
                       ("exposure", cv2.CAP_PROP_EXPOSURE, float(c.exposure))]
        if c.gain is not None:
            wanted.append(("gain", cv2.CAP_PROP_GAIN, float(c.gain)))
        if c.white_balance_k is not None:
            wanted += [("auto_wb", cv2.CAP_PROP_AUTO_WB, 0.0),
                       ("wb_temperature", cv2.CAP_PROP_WB_TEMPERATURE, float(c.white_balance_k))]
        for _, prop, value in wanted:
            cap.set(prop, value)
        got = {
            "fourcc": fourcc_text(cap.get(cv2.CAP_PROP_FOURCC)),
            "width": float(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
            "height": float(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
            "fps": float(cap.get(cv2.CAP_PROP_FPS)),
            "buffer_size": float(cap.get(cv2.CAP_PROP_BUFFERSIZE)),
        }
        for key, prop, _ in wanted:
            got[key] = float(cap.get(prop))
        refused = []
        expected = {"fourcc": c.fourcc, "width": float(c.width), "height": float(c.height),
                    "fps": float(c.fps), "buffer_size": float(c.buffer_size)}
        expected.update({k: v for k, _, v in wanted})
        for key, want in expected.items():
            have = got.get(key)
            if isinstance(want, str):
                ok = have == want
            else:
                ok = have is not None and abs(have - want) <= max(1e-3, 0.01 * abs(want))
            if not ok:
                refused.append(f"{key} (asked {want}, camera has {have})")
        if refused:
            log.warning("camera %s (%s) did not accept: %s", self.name, self.spec.arg, "; ".join(refused))
        got["not_accepted"] = [r.split(" ", 1)[0] for r in refused]
        return got

    def _release(self) -> None:
        with self._cond:
            cap, self._cap = self._cap, None
            self._stats.connected = False
        if cap is not None:
            with contextlib.suppress(Exception):
                cap.release()

    # ---- the reader thread -----------------------------------------------------------
    def _fail_pending(self, message: str, error: type[DeviceError] = DeviceError) -> None:
        with self._cond:
            pending, self._requests = self._requests, []
        for r in pending:
            if not r.future.done():
                r.future.set_exception(error(message))

    def _on_grab(self, ts: int) -> None:
        """Book a successful grab; decode it if a request wants it."""
        with self._cond:
            self._index += 1
            self._grabs_since_open += 1
            self._stats.grabbed += 1
            self._stats.last_grab_ns = ts
            self._times.append(ts)
            wanting = []
            keep = []
            for r in self._requests:
                if r.future.cancelled():
                    continue
                if r.not_before_ns is not None and ts < r.not_before_ns:
                    keep.append(r)
                elif r.skip > 0:
                    r.skip -= 1
                    keep.append(r)
                else:
                    wanting.append(r)
            self._requests = keep
            index = self._index
            if not wanting:
                self._stats.dropped += 1
        self._last_good = time.monotonic_ns()
        if not wanting:
            return
        ok, buf = self._cap.retrieve()
        data = buf if ok and is_jpeg(buf) and buf.ndim <= 2 and buf.shape[0] <= 1 else None
        rgb = None
        try:
            if data is None:
                if not ok or buf is None or buf.ndim != 3:
                    raise DataError("retrieve() returned no image")
                rgb = cv2.cvtColor(buf, cv2.COLOR_BGR2RGB)
            elif not all(r.encoded for r in wanting):
                rgb = decode_jpeg(data)
        except DataError as e:
            with self._cond:
                self._stats.read_failures += 1
                self._stats.last_error = str(e)
                self._requests = wanting + self._requests  # try again with the next grab
            return
        frame = Frame(image=rgb, timestamp_ns=ts, index=index, data=data)
        with self._cond:
            if rgb is not None:
                self._stats.decoded += 1
            else:
                self._stats.handed_encoded += 1
        for r in wanting:
            if not r.future.done():
                r.future.set_result(frame)

    def _wait_for_work(self) -> bool:
        """On-demand mode: sleep until a request is pending. False when stopping."""
        with self._cond:
            while not self._requests and not self._stop.is_set():
                self._cond.wait(timeout=0.1)
        return not self._stop.is_set()

    def _pace_wait(self) -> None:
        """Sleep to the next tick of a grid of frame periods on the monotonic clock, so that
        paced recordings at the same fps grab together like free-running cameras."""
        now = time.monotonic_ns()
        nxt = (now // self._period_ns + 1) * self._period_ns
        self._stop.wait((nxt - now) / 1e9)

    def _at_end_of_recording(self) -> bool:
        return self.spec.recorded and 0 < self._frames_in_source <= self._grabs_since_open

    def _handle_end(self) -> None:
        if self._loop:
            ok = bool(self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0))
            self._grabs_since_open = 0
            if not ok:
                self._release()
            return
        msg = f"camera {self.name}: recording {self.spec.arg!r} ended after {self._grabs_since_open} frames"
        with self._cond:
            self._ended = msg
        self._release()
        self._fail_pending(msg, RecordingEnded)

    def _run(self) -> None:
        delay = self._backoff[0]
        ever_connected = self._cap is not None
        while not self._stop.is_set():
            if self._ended is not None:
                self._stop.wait(0.1)
                continue
            if self._cap is None:
                try:
                    self._connect()
                except DeviceError as e:
                    with self._cond:
                        self._stats.last_error = str(e)
                    log.debug("camera %s: reopen failed: %s", self.name, e)
                    self._stop.wait(delay)
                    delay = min(delay * 2, self._backoff[1])
                    continue
                except Exception as e:  # a crashing factory must not kill the thread
                    with self._cond:
                        self._stats.last_error = f"{type(e).__name__}: {e}"
                    self._stop.wait(delay)
                    delay = min(delay * 2, self._backoff[1])
                    continue
                delay = self._backoff[0]
                if ever_connected:
                    with self._cond:
                        self._stats.reconnects += 1
                    log.warning("camera %s: reconnected to %s", self.name, self.spec.arg)
                ever_connected = True
                continue
            if self._on_demand and not self._wait_for_work():
                break
            if self._pace:
                self._pace_wait()
                if self._stop.is_set():
                    break
            if self._loop and self._at_end_of_recording():
                self._handle_end()  # rewind before the grab: a looping replay keeps its rate
                if self._cap is None:
                    continue
            try:
                ok = bool(self._cap.grab())
            except Exception as e:  # cv2.error from a vanished device
                ok = False
                with self._cond:
                    self._stats.last_error = f"grab raised {type(e).__name__}: {e}"
            ts = self._clock()
            if ok:
                self._on_grab(ts)
                continue
            if self._at_end_of_recording() or (
                    self.spec.recorded and self._frames_in_source == 0 and self._grabs_since_open):
                self._handle_end()  # (a recording of unknown length ends at its first failed grab)
                continue
            with self._cond:
                self._stats.read_failures += 1
                if not self._stats.last_error.startswith("grab raised"):
                    self._stats.last_error = "grab() failed (device stalled or unplugged?)"
            if time.monotonic_ns() - self._last_good > self._stall_ns:
                log.warning("camera %s: no frame for %.2f s; reopening %s",
                            self.name, self._stall_ns / 1e9, self.spec.arg)
                self._release()
            else:
                self._stop.wait(min(self._period_ns / 4e9, 0.02))


BY_ID_DIR = Path("/dev/v4l/by-id")


def _by_id_for(dev: Any) -> str | None:
    """The /dev/v4l/by-id link that points at ``dev`` (a /dev/videoN path or index), if any."""
    target = f"/dev/video{dev}" if isinstance(dev, int) else str(dev)
    if "/by-id/" in target:
        return target
    folder = BY_ID_DIR
    try:
        real = os.path.realpath(target)
        for link in sorted(folder.iterdir()):
            if os.path.realpath(link) == real:
                return str(link)
    except OSError:
        return None
    return None


"""Rerun streaming on its own thread, behind a bounded queue that never blocks its callers.

Training and capture hand :class:`StreamFrame` objects to :meth:`RerunStream.submit`, which
returns at once. A *view* frame (images, disparity) goes to a slot that holds only the newest
one: the viewer always shows the latest set, never a backlog, and a superseded view frame is
dropped and counted. Scalar-only frames wait in a small queue whose *oldest* frame is dropped
when it is full, so a slow viewer costs frames, never steps. The streaming thread does all the
work (colour maps, JPEG encoding, back-projection, the Rerun calls).

Size and rate, after Rerun's own guidance: view frames are logged at most ``rate_hz`` times a
second — except a *paced* frame (``StreamFrame.paced``: the live view, which already holds to
that rate from its own hand-over), logged as soon as the thread takes it; colour images (the
views, the colourized disparity and σ) as JPEG (``rr.EncodedImage``, ``jpeg_quality``), the
disparity and σ at the size they come in (the live view's inference size); the side views, the
depth image (uint16 mm, at most ``depth_width`` px wide) and the point cloud only every
``side_every_s`` / ``depth_every_s`` seconds; static data (coordinates, the pinhole, the
blueprint) once per sink. The chunk batcher (``rr.ChunkBatcherConfig``) collects rows for
``flush_tick_s`` or ``flush_bytes`` per entity: two minutes for a file, so a recording holds
few chunks of about the size ``rerun rrd optimize`` aims at, 0.1 s for a live viewer; and to a live
viewer each view frame is flushed as soon as it is logged (``flush_views``), not at the tick. :meth:`RerunStream.close` flushes and disconnects (which writes the
.rrd footer); :meth:`RerunStream.abort` does the same, bounded, for an exit-now path (a second
signal).

Sinks (``StreamConfig.sink``):

- ``save``: an ``.rrd`` file (``RecordingStream.save``, with the default blueprint in the file);
- ``connect``: a running viewer at ``url``. rerun-sdk 0.41 blocks ~5 s in ``connect_grpc`` when
  nothing listens and then drops the data silently, so the thread first *probes* the viewer's
  TCP port (cheap, 0.2 s timeout); while the probe fails frames are dropped and counted
  (``dropped_offline``), and once it answers again the thread reconnects and re-sends the static
  data (camera model, blueprint), so a viewer that comes back gets the stream again;
- ``serve``: launches the ``rerun`` CLI from the same wheel as a web viewer bound to
  ``bind`` (loopback unless configured: the SDK's own ``serve_grpc``/``serve_web_viewer`` bind
  every interface in this version) and streams to it as ``connect`` does. The server is
  :class:`online.rerun_server.RerunServer`: its own process group, gone with rigd (even after
  ``kill -9``), and never a stale server found on the port;
- ``none``: frames are counted and discarded.

Entity tree (all under one recording; timelines ``step`` and ``capture_time``):

- ``rig/<view>``: rectified input images (EncodedImage, JPEG);
- ``disparity``: colourized center disparity (EncodedImage, turbo map over [0, max_disp] px, at
  the size the frame carries it);
- ``uncertainty``: colourized σ = exp(log σ) of the photometric residual (EncodedImage, magma);
- ``world/camera``: Pinhole of the center camera (static, RDF), ``world/camera/depth``: depth
  f·b/d (DepthImage, uint16 mm, at most ``depth_width`` px wide; the pinhole at the same size),
  ``world/points``: coloured point cloud (Points3D, camera frame);
- ``loss/<term>``, ``train/steps_per_s``, ``capture/fps``, ``capture/skew_ms``,
  ``drops/<counter>``, ``buffer/fill``, ``eval/epe``, ``eval/bad2``: scalars (Scalars).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal
from urllib.parse import urlparse

import cv2
import numpy as np

from online.rerun_server import RerunServer, port_open
from rig.configfile import POSITIVE, setting
from rig.errors import DEVICE_FAULTS, ConfigError
from rig.exithooks import forget_exit_now, on_exit_now
from rig.mailbox import Mailbox
from rig.views import TRIPLET

log = logging.getLogger("rigd.online.stream")

SINKS = ("none", "save", "connect", "serve")
#: Faults of the sink (a viewer gone, a full disk) that cost frames, not the run; the SDK raises
#: RuntimeError when a viewer is gone. Anything else raised while streaming is a bug.
SINK_FAULTS = (*DEVICE_FAULTS, RuntimeError)
MIN_DISPARITY_PX = 0.5  # below this, depth f·b/d is beyond any scene of interest: left unknown


@dataclass
class StreamConfig:
    """Where and how to stream (the rig file's ``rerun:``). Units: seconds, px."""

    sink: Literal["none", "save", "connect", "serve"] = "none"
    path: str = "rigd.rrd"  # for sink = save
    # sink = save: a new file NAME-0001.rrd, NAME-0002.rrd … at this size / age; keep the newest N
    # (online.rrd_rotation); unset: one file, unbounded
    rotate_mb: float | None = setting(None, POSITIVE)
    rotate_minutes: float | None = setting(None, POSITIVE)
    keep: int | None = setting(None, POSITIVE)
    url: str = "rerun+http://127.0.0.1:9876/proxy"  # for sink = connect
    bind: str = "127.0.0.1"  # for sink = serve: loopback unless configured
    port: int = setting(9876, POSITIVE)
    web_port: int = setting(9090, POSITIVE)
    queue_size: int = setting(8, POSITIVE)
    probe_interval_s: float = setting(1.0, POSITIVE)
    # the point cloud keeps every n-th pixel per axis of the depth image (depth_width)
    points_stride: int = setting(4, POSITIVE)
    # size and rate (see the module docstring); 0 = every frame
    rate_hz: float = setting(2.0, (lambda v: v >= 0, "a rate ≥ 0 (0 = every view frame)"))
    # 60, not 75: the center view at rate_hz is most of a recording (a 640×480 sim view is
    # 76 KB at 75, 58 KB at 60, hardly different on screen): it keeps a live run ≤ 10 MB/min
    jpeg_quality: int = setting(60, (lambda v: 1 <= v <= 100, "a JPEG quality from 1 to 100"))
    # depth image and point cloud at most this wide (px; a wider disparity is downscaled, the
    # pinhole with it): a uint16 depth image is logged raw, 600 KB at 640×480, 150 KB at 320
    depth_width: int = setting(320, POSITIVE)
    side_every_s: float = setting(10.0, (lambda v: v >= 0, "seconds ≥ 0 (0 = every view frame)"))
    depth_every_s: float = setting(10.0, (lambda v: v >= 0, "seconds ≥ 0 (0 = every view frame)"))
    # chunk batcher tick; 0 = by sink: 120 s for a file, 0.1 s for a live viewer. Each tick cuts
    # one chunk per entity, and `rerun rrd stats` calls a file "unoptimized" at 200 chunks over
    # its lower bound (~24 entities here): a 2 s tick got there in a minute, 120 s keeps a
    # 10-minute recording clear (longer ones: rotate_minutes, or `rerun rrd optimize`); at most
    # a tick of data is lost on a hard kill
    flush_tick_s: float = setting(0.0, (lambda v: v >= 0, "seconds ≥ 0 (0 = by sink)"))
    # an entity's rows are flushed at this size too: 2 MiB, the chunk size `rerun rrd stats` and
    # `rerun rrd optimize` aim at (object-store profile), so images never wait a whole tick
    flush_bytes: int = setting(2 << 20, POSITIVE)
    # live viewer sinks: flush each view frame as soon as it is logged (it reaches the viewer
    # now, not at the next tick); a file is not watched live, and is batched instead
    flush_views: bool = True
    # colour-map range of the disparity image (px)
    max_disp: float = setting(64.0, derived="the network preset's max disparity")
    app_id: str = "rigd"
    recording_id: str | None = None
    views: tuple[str, ...] = setting(TRIPLET, derived="the rig's views")

    def __post_init__(self) -> None:
        if self.sink not in SINKS:
            raise ConfigError(f"rerun sink: expected one of {list(SINKS)}, got {self.sink!r}")
        if self.queue_size < 1:
            raise ConfigError(f"rerun queue size: expected ≥ 1, got {self.queue_size}")
        if self.keep is not None and self.rotate_mb is None and self.rotate_minutes is None:
            raise ConfigError("rerun.keep: only applies to rotated recordings; set rerun.rotate_mb "
                              "and/or rerun.rotate_minutes too, or remove keep")


@dataclass
class StreamFrame:
    """One thing to show. Any field may be missing (a stats-only frame has no images).

    step: training step (the ``step`` timeline); capture_time_s: wall-clock of the scene (s).
    images: view → (H, W, 3) uint8 RGB rectified image.
    disparity: (H, W) float32 center disparity in px for the reference baseline.
    log_sigma: (H, W) float32 log σ of the photometric residual.
    focal_px, baseline_m: rectified focal length and reference baseline (for depth).
    scalars: entity path → value (``loss/total``, ``eval/epe`` …).
    grab_ns: ``time.monotonic_ns()`` at grab of the scene (end-to-end latency).
    paced: the producer already submits at most ``rate_hz`` view frames a second (the live
        view): the frame is logged at once, never held back for the stream's rate limit.

    The disparity and log σ may be smaller than the images by an integer factor (the live
    view's inference size); the disparity's values are px of the images' size either way.
    """

    step: int
    capture_time_s: float | None = None
    images: dict[str, np.ndarray] = field(default_factory=dict)
    disparity: np.ndarray | None = None
    log_sigma: np.ndarray | None = None
    focal_px: float = 0.0
    baseline_m: float = 0.0
    scalars: dict[str, float] = field(default_factory=dict)
    grab_ns: int | None = None
    paced: bool = False


# -- pure helpers ------------------------------------------------------------------------------
def colorize(values: np.ndarray, lo: float, hi: float, cmap: int = cv2.COLORMAP_TURBO) -> np.ndarray:
    """(H, W) float → (H, W, 3) uint8 RGB through an OpenCV colour map over [lo, hi];
    non-finite values are black."""
    v = np.asarray(values, np.float32)
    finite = np.isfinite(v)
    scaled = np.clip((np.where(finite, v, lo) - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    bgr = cv2.applyColorMap((scaled * 255).astype(np.uint8), cmap)
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    rgb[~finite] = 0
    return rgb


def depth_from_disparity(disparity: np.ndarray, focal_px: float, baseline_m: float) -> np.ndarray:
    """(H, W) depth in metres, Z = f·b / d; 0 (unknown) where d < MIN_DISPARITY_PX or not finite."""
    d = np.asarray(disparity, np.float32)
    ok = np.isfinite(d) & (d >= MIN_DISPARITY_PX)
    out = np.zeros_like(d)
    out[ok] = focal_px * baseline_m / d[ok]
    return out


def point_cloud(
    depth: np.ndarray, image: np.ndarray, focal_px: float, stride: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Back-project a (H, W) depth map (m) of a pinhole camera (principal point at the centre)
    to (N, 3) float32 camera-frame points (x right, y down, z forward) and (N, 3) uint8 colours,
    keeping every ``stride``-th pixel per axis with known depth."""
    h, w = depth.shape
    v, u = np.mgrid[0:h:stride, 0:w:stride]
    z = depth[v, u]
    ok = z > 0
    z, u, v = z[ok], u[ok].astype(np.float32), v[ok].astype(np.float32)
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    pts = np.stack([(u - cx) * z / focal_px, (v - cy) * z / focal_px, z], axis=1)
    return pts.astype(np.float32), image[v.astype(int), u.astype(int)]


def depth_size(disparity: np.ndarray, colour: np.ndarray | None,
               max_width: int) -> tuple[np.ndarray, np.ndarray | None]:
    """The disparity (values unchanged: px of the full size) and the colour image at the size the
    depth image is logged at: the disparity's own size, or at most ``max_width`` px wide
    (nearest-neighbour for the disparity, so no depth between two surfaces is invented; area
    filter for the colour)."""
    h, w = disparity.shape
    if w > max_width:
        h, w = max(1, round(h * max_width / w)), max_width
        disparity = cv2.resize(disparity, (w, h), interpolation=cv2.INTER_NEAREST)
    if colour is not None and colour.shape[:2] != (h, w):
        colour = cv2.resize(colour, (w, h), interpolation=cv2.INTER_AREA)
    return disparity, colour


def url_endpoint(url: str) -> tuple[str, int]:
    """(host, port) of a ``rerun+http://host:port/proxy`` URL (port 9876 when absent)."""
    p = urlparse(url.replace("rerun+", "", 1))
    if not p.hostname:
        raise ConfigError(f"rerun url: expected rerun+http://HOST:PORT/proxy, got {url!r}")
    return p.hostname, p.port or 9876


def default_blueprint(views: tuple[str, ...] = TRIPLET):
    """The layout a viewer opens with: inputs and outputs on the left, 3D in the middle,
    time series on the right."""
    import rerun.blueprint as rrb

    sides = [v for v in views if v != "center"]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Tabs(
                    rrb.Spatial2DView(origin="rig/center", name="center"),
                    *[rrb.Spatial2DView(origin=f"rig/{v}", name=v) for v in sides],
                ),
                rrb.Spatial2DView(origin="disparity", name="disparity"),
                rrb.Spatial2DView(origin="uncertainty", name="uncertainty σ"),
            ),
            rrb.Vertical(
                rrb.Spatial3DView(origin="world", name="point cloud"),
                rrb.Spatial2DView(origin="world/camera/depth", name="depth (m)"),
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="loss", name="loss"),
                rrb.TimeSeriesView(origin="eval", name="EPE / Bad-2 (sim)"),
                rrb.TimeSeriesView(origin="train", name="steps/s"),
                rrb.TimeSeriesView(origin="capture", name="capture"),
                rrb.TimeSeriesView(origin="drops", name="drops"),
                rrb.TimeSeriesView(origin="buffer", name="buffer fill"),
            ),
            column_shares=[2, 2, 1],
        ),
        collapse_panels=True,
    )


class RerunStream:
    """The streaming thread and its bounded queue. ``start()``, ``submit()``…, ``close()``."""

    def __init__(self, cfg: StreamConfig):
        self.cfg = cfg
        self._queue = Mailbox(cfg.queue_size)
        self._view = Mailbox(1)  # the newest view frame only
        self._next_view = 0.0  # monotonic time the next view frame may be logged
        self._view_paced = False  # the frame in the view slot is paced (logged when taken)
        self._last_side = self._last_depth = -1e18
        self.bytes_jpeg = 0  # JPEG bytes logged (colour images)
        self._aborted = False
        self._submit_lock = threading.Lock()
        self.superseded = 0  # view frames replaced by a newer one before they were logged
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._rec = None
        self._rotation = None  # online.rrd_rotation.RotatingFile when a save sink rotates
        self._viewer: RerunServer | None = None
        self._connected = False
        self._last_probe = 0.0
        self._last_camera: tuple | None = None
        self.submitted = 0
        self.logged = 0
        self.dropped_offline = 0  # dropped because the viewer was gone
        self.errors = 0
        self.failed: BaseException | None = None  # set when the thread died of a non-sink error
        self.connects = 0
        self.disconnects = 0
        self.last_log_ns: int | None = None  # monotonic time of the latest frame's log call
        self.last_latency_s: float | None = None  # grab → log call of the latest image frame
        if cfg.sink in ("connect", "serve"):
            self._host, self._port = (
                url_endpoint(cfg.url) if cfg.sink == "connect" else (self._serve_host(), cfg.port)
            )

    # -- public API ----------------------------------------------------------------------------
    def start(self) -> RerunStream:
        import rerun as rr

        self._rec = rr.RecordingStream(self.cfg.app_id, recording_id=self.cfg.recording_id,
                                       batcher_config=self._batcher())
        if self.cfg.sink == "save":
            path = self.cfg.path
            if self.cfg.rotate_mb is not None or self.cfg.rotate_minutes is not None:
                from online.rrd_rotation import RotatingFile

                self._rotation = RotatingFile(path, self.cfg.rotate_mb, self.cfg.rotate_minutes,
                                              self.cfg.keep)
                path = str(self._rotation.next())
            # the SDK creates no folder (a `--rerun save new/x.rrd` failed there, after the
            # start-up); the path was checked creatable before the run
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            # The blueprint must go to save(): one given only to init() is not written.
            self._rec.save(path, default_blueprint=default_blueprint(self.cfg.views))
            self._connected = True
            log.info("rerun: recording to %s%s", path, "" if self._rotation is None else
                     f" (rotating: {_rotation_text(self.cfg)})")
        elif self.cfg.sink == "serve":
            self._launch_viewer()
        elif self.cfg.sink == "connect":
            log.info("rerun: streaming to %s (reconnects when the viewer is up)", self.cfg.url)
        self._thread = threading.Thread(target=self._run, name="rerun-stream", daemon=True)
        self._thread.start()
        on_exit_now(self.abort)  # a second signal still leaves a readable recording
        return self

    def _batcher(self):
        """Rows are batched into chunks for ``flush_tick_s`` or ``flush_bytes``: long for a
        file (few large chunks), short for a live viewer (latency)."""
        import datetime

        import rerun as rr

        tick = self.cfg.flush_tick_s or (120.0 if self.cfg.sink == "save" else 0.1)
        return rr.ChunkBatcherConfig(flush_tick=datetime.timedelta(seconds=tick),
                                     flush_num_bytes=int(self.cfg.flush_bytes))

    @property
    def enabled(self) -> bool:
        return self.cfg.sink != "none"

    @property
    def connected(self) -> bool:
        return self._connected

    def submit(self, frame: StreamFrame) -> bool:
        """Hand ``frame`` over without blocking; False when an older frame had to be dropped
        (a view frame replaces the one not logged yet; scalars queue, dropping the oldest)."""
        self.submitted += 1
        if not self.enabled:
            return True
        if frame.images or frame.disparity is not None:
            with self._submit_lock:
                old = self._view.get(0.0) if len(self._view) else None
                self._view_paced = frame.paced
                self._view.put(frame)
            if old is not None:  # superseded: its images go, its values (eval/epe …) stay
                self.superseded += 1
                if old.scalars:
                    self._queue.put(StreamFrame(step=old.step, capture_time_s=old.capture_time_s,
                                                scalars=old.scalars))
            self._queue.wake()  # the thread may be waiting on the scalar queue
            return old is None
        return self._queue.put(frame)

    @property
    def dropped_queue(self) -> int:
        """Frames dropped because the thread fell behind or a newer view frame replaced them."""
        return self._queue.dropped + self.superseded

    @property
    def dropped(self) -> int:
        return self.dropped_queue + self.dropped_offline

    def stats(self) -> dict[str, float]:
        return {
            "stream_submitted": float(self.submitted),
            "stream_logged": float(self.logged),
            "stream_dropped_queue": float(self.dropped_queue),
            "stream_dropped_offline": float(self.dropped_offline),
            "stream_errors": float(self.errors),
            "stream_connects": float(self.connects),
            "stream_disconnects": float(self.disconnects),
            "stream_queue": float(len(self._queue)),
            "stream_jpeg_bytes": float(self.bytes_jpeg),
            "stream_superseded": float(self.superseded),
        }

    def close(self, timeout_s: float = 3.0) -> None:
        """Log what is queued (within ``timeout_s``), flush and close the sink, stop a served
        viewer. Safe to call twice."""
        forget_exit_now(self.abort)
        deadline = time.monotonic() + timeout_s
        if self._thread is not None:
            self._next_view = 0.0  # the last view frame goes out now
            self._view.drain(timeout_s, self._thread.is_alive)
            self._queue.drain(max(0.0, deadline - time.monotonic()), self._thread.is_alive)
            self._stop.set()
            self._queue.wake()
            self._thread.join(max(0.1, deadline - time.monotonic()))
            self._thread = None
        if self._rec is not None:
            rec, self._rec = self._rec, None
            if self._connected or self.cfg.sink == "save":
                try:
                    rec.flush(timeout_sec=max(0.1, min(2.0, deadline - time.monotonic())))
                except Exception as e:  # the SDK raises RuntimeError when a viewer is gone
                    log.warning("rerun: flush failed: %s", e)
            # disconnect() can block ~5 s on a gone viewer: do it off the caller's path.
            t = threading.Thread(target=_quiet_disconnect, args=(rec,), daemon=True)
            t.start()
            t.join(1.0 if self.cfg.sink != "save" else 5.0)
        if self._viewer is not None:
            self._viewer.close()
            self._viewer = None

    def abort(self, timeout_s: float = 1.0) -> None:
        """Exit-now path (a second signal, from the main thread): flush what was logged and
        disconnect, which writes the .rrd footer, within about ``timeout_s``; nothing queued
        is logged any more. Safe from a signal handler while the streaming thread runs."""
        self._aborted = True
        self._stop.set()
        rec = self._rec
        if rec is None:
            return

        def finish() -> None:
            try:
                rec.flush(timeout_sec=max(0.1, timeout_s * 0.7))
            except Exception as e:
                log.debug("rerun: flush on abort: %s", e)
            _quiet_disconnect(rec)
        t = threading.Thread(target=finish, daemon=True)
        t.start()
        t.join(timeout_s)

    # -- sinks ---------------------------------------------------------------------------------
    def _serve_host(self) -> str:
        return "127.0.0.1" if self.cfg.bind in ("0.0.0.0", "::", "") else self.cfg.bind

    def _launch_viewer(self) -> None:
        self._viewer = RerunServer(self.cfg.bind, self.cfg.port, self.cfg.web_port).start()
        self.cfg.url = self._viewer.url
        log.info(
            "rerun: web viewer at http://%s:%d/?url=%s", self._host, self.cfg.web_port,
            self.cfg.url.replace(":", "%3A").replace("/", "%2F").replace("+", "%2B"),
        )

    def _check_link(self) -> None:
        """For network sinks: probe the viewer; connect when it appears, mark it gone when not.
        For a rotating save sink: move to the next file when the current one is due."""
        if self._rotation is not None and self._rotation.due():
            self._rotate()
        if self.cfg.sink not in ("connect", "serve"):
            return
        now = time.monotonic()
        if now - self._last_probe < self.cfg.probe_interval_s:
            return
        self._last_probe = now
        up = port_open(self._host, self._port)
        if up and not self._connected:
            self._rec.connect_grpc(self.cfg.url, default_blueprint=default_blueprint(self.cfg.views))
            self._connected = True
            self._last_camera = None  # re-send static data to the new viewer
            self.connects += 1
            log.info("rerun: viewer at %s connected (connection %d)", self.cfg.url, self.connects)
        elif not up and self._connected:
            self._connected = False
            self.disconnects += 1
            log.warning("rerun: viewer at %s gone; dropping frames until it is back", self.cfg.url)

    def _rotate(self) -> None:
        """The save sink's next file; the previous one is flushed and finished by the SDK."""
        path = self._rotation.next()
        self._rec.save(str(path), default_blueprint=default_blueprint(self.cfg.views))
        self._last_camera = None  # each file gets its own static data
        self._rotation.rotations += 1
        log.info("rerun: recording to %s (file %d of this run)", path, self._rotation.rotations + 1)

    # -- the thread ----------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            self._loop()
        except Exception as e:  # a programming error: keep the traceback, stop the daemon
            self.failed = e
            log.exception("rerun: the streaming thread failed")

    def _next_frame(self) -> StreamFrame | None:
        """The newest view frame when one is due (rate_hz; a paced one always is), else the
        oldest queued scalars."""
        now = time.monotonic()
        if len(self._view) and (now >= self._next_view or self._view_paced):
            frame = self._view.get(0.0)
            if frame is not None:
                rate = self.cfg.rate_hz
                self._next_view = max(self._next_view + 1.0 / rate, now) if rate > 0 else 0.0
                return frame
        if len(self._queue):
            return self._queue.get(0.0)
        wait = 0.2 if not len(self._view) else min(0.2, max(0.0, self._next_view - now))
        # wake on either box; the view box's put notifies only its own waiters
        return self._queue.get(wait) if not len(self._view) else (time.sleep(wait) or None)

    def _loop(self) -> None:
        while True:
            if self._stop.is_set() and not len(self._queue) and not len(self._view):
                return
            if self._aborted:
                return
            frame = self._next_frame()
            try:
                self._check_link()
            except SINK_FAULTS as e:
                self.errors += 1
                log.warning("rerun: connection check failed: %s", e)
            if frame is None:
                continue
            if not self._connected:
                self.dropped_offline += 1
                continue
            try:
                self._log_frame(frame)
                self.logged += 1
            except SINK_FAULTS as e:  # a dying sink must not end the thread
                self.errors += 1
                log.warning("rerun: logging frame at step %d failed: %s", frame.step, e)

    def _jpeg(self, rgb: np.ndarray):
        import rerun as rr

        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_JPEG_QUALITY, int(self.cfg.jpeg_quality)])
        if not ok:
            raise ValueError(f"JPEG encoding of a {rgb.shape} image failed")
        self.bytes_jpeg += int(buf.size)
        return rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg")

    def _log_frame(self, f: StreamFrame) -> None:
        import rerun as rr

        rec = self._rec
        now = time.monotonic()
        rec.set_time("step", sequence=int(f.step))
        if f.capture_time_s is not None:
            rec.set_time("capture_time", timestamp=float(f.capture_time_s))
        if "center" in f.images:
            rec.log("rig/center", self._jpeg(f.images["center"]))
        if f.disparity is not None:
            rec.log("disparity", self._jpeg(colorize(f.disparity, 0.0, self.cfg.max_disp)))
            if f.log_sigma is not None:
                sigma = np.exp(np.asarray(f.log_sigma, np.float32))
                hi = float(np.percentile(sigma, 99)) if sigma.size else 1.0
                rec.log("uncertainty", self._jpeg(colorize(sigma, 0.0, hi, cv2.COLORMAP_MAGMA)))
        for path, value in f.scalars.items():
            rec.log(path, rr.Scalars(float(value)))
        # what the viewer shows of this set now is logged: the latency ends here; the side views,
        # depth and points (every side_every_s / depth_every_s) follow it
        self.last_log_ns = time.monotonic_ns()
        if f.grab_ns is not None and f.images:
            self.last_latency_s = (self.last_log_ns - f.grab_ns) / 1e9
        if f.images and self.cfg.flush_views and self.cfg.sink in ("connect", "serve"):
            rec.flush(timeout_sec=0.0)  # start sending the view frame now, do not wait
        sides = [v for v in f.images if v != "center"]
        if sides and now - self._last_side >= self.cfg.side_every_s:
            self._last_side = now
            for view in sides:
                rec.log(f"rig/{view}", self._jpeg(f.images[view]))
        if f.disparity is not None and f.focal_px > 0 and f.baseline_m > 0:
            self._log_depth(f, now)

    def _log_depth(self, f: StreamFrame, now: float) -> None:
        """The pinhole (static, when it changed), and every ``depth_every_s`` the depth image
        and the point cloud, at most ``depth_width`` px wide."""
        import rerun as rr

        rec = self._rec
        colour = f.images.get("center")
        full_w = colour.shape[1] if colour is not None else f.disparity.shape[1]
        d, colour = depth_size(f.disparity, colour, self.cfg.depth_width)
        h, w = d.shape
        focal = f.focal_px * w / full_w  # the focal length at the depth image's size
        cam = (focal, w, h)
        if cam != self._last_camera:
            # the world is the center camera's frame: x right, y down, z forward
            rec.log("world", rr.ViewCoordinates.RDF, static=True)
            rec.log("world/camera", rr.Pinhole(focal_length=focal, width=w, height=h,
                                               camera_xyz=rr.ViewCoordinates.RDF), static=True)
            self._last_camera = cam
            self._last_depth = -1e18  # a new camera model: show its depth at once
        if now - self._last_depth < self.cfg.depth_every_s:
            return
        self._last_depth = now
        depth = depth_from_disparity(d, f.focal_px, f.baseline_m)  # d: px of the full size
        mm = np.clip(np.rint(depth * 1000.0), 0, 65535).astype(np.uint16)
        rec.log("world/camera/depth", rr.DepthImage(mm, meter=1000.0))
        if colour is not None:
            pts, cols = point_cloud(depth, colour, focal, self.cfg.points_stride)
            rec.log("world/points", rr.Points3D(pts, colors=cols, radii=0.004))


def _rotation_text(cfg: StreamConfig) -> str:
    parts = [f"{cfg.rotate_mb:g} MB" if cfg.rotate_mb is not None else None,
             f"{cfg.rotate_minutes:g} min" if cfg.rotate_minutes is not None else None]
    keep = f", keeping the newest {cfg.keep}" if cfg.keep is not None else ", keeping all"
    return "a new file every " + " or ".join(x for x in parts if x) + keep


def _quiet_disconnect(rec) -> None:
    try:
        rec.disconnect()
    except Exception as e:
        log.debug("rerun: disconnect: %s", e)

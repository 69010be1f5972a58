"""The multi-eye rig: several free-running USB cameras read as synchronized view sets.

Without a hardware trigger, cameras expose at their own phases. Every camera's reader thread
stamps every grab, so the rig knows each camera's recent grab times and period; from them it
predicts the upcoming grabs and picks, for each camera, the grab nearest a common target time
(:func:`plan_set`), asks the readers for exactly those, and measures the actual spread of the
timestamps. A set whose spread exceeds the bound (default half a frame period) is dropped and
counted.

Two phases: :meth:`MultiEyeRig.grab_set` pairs and checks a set on the grab timestamps alone,
holding each camera's JPEG bytes as grabbed (nothing is decoded, so a skewed set, or a set that
a newer one replaces before a consumer takes it, costs no decode); :meth:`MultiEyeRig.decode_set`
decodes a set that a consumer takes, the views in parallel and at the scale the output needs
(:class:`capture.decode.Decoder`). :meth:`capture` does both. Roles (left/center/right/top/bottom) are bound to stable camera identities —
``/dev/v4l/by-id`` paths or USB serials — so they cannot swap after a reboot or re-plug.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass

import numpy as np

from capture.camera import Camera, CameraConfig, Frame
from capture.decode import Decoder
from capture.multiview import Multiview
from capture.source import RigSource, RigSpec
from rig.errors import ConfigError, DeviceError
from rig.views import rig_order

log = logging.getLogger("rigd.capture.multieye")

# Nominal offset of each role along its axis, in units of the baseline (calibration replaces it).
NOMINAL_POSITION = {"left": -1.0, "center": 0.0, "right": 1.0, "top": -1.0, "bottom": 1.0}


def estimate_period_ns(times: list[int], nominal_ns: int) -> int:
    """Median spacing of recent grab times (robust to one late frame); nominal if too few."""
    if len(times) < 3:
        return nominal_ns
    d = np.diff(np.asarray(times, dtype=np.int64))
    d = d[d > 0]
    return int(np.median(d)) if d.size else nominal_ns


def plan_set(
    latest_ns: dict[str, int], period_ns: dict[str, int], start_ns: int
) -> tuple[dict[str, int], dict[str, int], int]:
    """Choose one upcoming grab per camera so that the chosen grabs are as close as possible.

    latest_ns: camera → time of its latest grab (ns); period_ns: camera → frame period (ns);
    start_ns: the earliest time a chosen grab may have (requests must reach the readers first).

    Each camera's future grabs are predicted as ``t + k·T`` (k ≥ 1). The target time τ is tried
    at every camera's first predicted grab after ``start_ns``; for each τ every camera takes its
    predicted grab nearest τ (not before start), and the τ with the smallest spread wins. This
    pairs around the circle: a camera half a period behind is matched with the *next* grab of
    the others rather than the previous one.

    Returns (predicted grab per camera, not_before bound per camera = grab − T/2, spread ns).
    Asking a reader for "the first grab at or after not_before" then yields that grab.
    """
    if not latest_ns:
        raise ValueError("plan_set needs at least one camera")
    first: dict[str, int] = {}
    for cam, t in latest_ns.items():
        T = period_ns[cam]
        k = max(1, math.ceil((start_ns - t) / T))
        first[cam] = t + k * T
    best: tuple[int, dict[str, int]] = (2**62, {})
    for tau in sorted(first.values()):
        chosen = {}
        for cam, g0 in first.items():
            T = period_ns[cam]
            k = max(0, round((tau - g0) / T))
            chosen[cam] = g0 + k * T
        spread = max(chosen.values()) - min(chosen.values())
        if spread < best[0]:
            best = (spread, chosen)
    spread, chosen = best
    not_before = {cam: g - period_ns[cam] // 2 for cam, g in chosen.items()}
    return chosen, not_before, spread


class SkewStats:
    """Skew of accepted sets (ms): mean/max/p95 over the last ``window`` sets, plus counters."""

    def __init__(self, window: int = 1000):
        self.skews_ms: deque[float] = deque(maxlen=window)
        self.accepted = 0
        self.dropped = 0
        self.last_dropped_ms: float | None = None

    def add(self, skew_ms: float) -> None:
        self.skews_ms.append(skew_ms)
        self.accepted += 1

    def as_dict(self) -> dict[str, float]:
        a = np.asarray(self.skews_ms, dtype=np.float64)
        out = {"sets": float(self.accepted), "dropped_sets": float(self.dropped)}
        if a.size:
            out.update(skew_mean_ms=float(a.mean()), skew_max_ms=float(a.max()),
                       skew_p95_ms=float(np.percentile(a, 95)))
        return out


def _check_identities(cameras: dict[str, CameraConfig]) -> None:
    """Roles must be bound to distinct, stable identities."""
    seen: dict[str, str] = {}
    for view, cam in cameras.items():
        key = cam.serial or cam.source
        if key in seen:
            raise ConfigError(
                f"cameras.{view}: same camera as cameras.{seen[key]} ({key}); each role needs its own camera"
            )
        seen[key] = view
        src = str(cam.source)
        if cam.serial and src.startswith("/dev/v4l/by-id/") and cam.serial not in src:
            raise ConfigError(
                f"cameras.{view}: serial {cam.serial!r} does not match the by-id path {src!r}; "
                "fix one of them (`rigd devices` lists each camera's by-id path)"
            )
        if (src.isdigit() or src.startswith("/dev/video")) and not cam.serial:
            log.warning(
                "cameras.%s.source %s is not a stable name: roles may swap after a reboot or "
                "re-plug; use its /dev/v4l/by-id path (`rigd devices`)", view, src,
            )
    keys = ("exposure", "gain", "white_balance_k", "width", "height", "fps")
    for k in keys:
        values = {view: getattr(c, k) for view, c in cameras.items()}
        if len(set(values.values())) > 1:
            log.warning("cameras differ in %s (%s): the photometric loss needs equal settings", k, values)


@dataclass
class PendingSet:
    """A synchronized set of grabs whose skew passed, not decoded yet (frames hold JPEG bytes
    where the cameras are MJPG). ``seq``: the rig's set number."""

    frames: dict[str, Frame]
    seq: int

    @property
    def timestamps_ns(self) -> dict[str, int]:
        return {v: f.timestamp_ns for v, f in self.frames.items()}

    @property
    def skew_ns(self) -> int:
        ts = [f.timestamp_ns for f in self.frames.values()]
        return max(ts) - min(ts)


class MultiEyeRig(RigSource):
    """Synchronized capture from several cameras.

    Args:
        cameras: role → camera (not yet opened).
        baseline_m: nominal spacing; positions are ±baseline by role until calibration replaces them.
        max_skew_s: drop sets whose timestamps spread more than this (default: half the period
            of the slowest camera).
        timeout_s: how long one capture() may take before DeviceError (default max(2 s, 30 periods)).
        decoder: decodes the JPEG bytes of taken sets (default: a pool of one thread per camera).
    """

    kind = "multi-eye"

    def __init__(self, cameras: dict[str, Camera], baseline_m: float,
                 max_skew_s: float | None = None, timeout_s: float | None = None,
                 decoder: Decoder | None = None):
        if "center" not in cameras or len(cameras) < 2:
            raise ConfigError(f"cameras: a multi-eye rig needs center and a side camera, got {sorted(cameras)}")
        self.cameras = {v: cameras[v] for v in rig_order(cameras)}
        self.baseline_m = baseline_m
        slowest = max(c.period_ns for c in cameras.values())
        self.max_skew_ns = int((max_skew_s if max_skew_s is not None else 0.5 * slowest / 1e9) * 1e9)
        self.timeout_s = timeout_s if timeout_s is not None else max(2.0, 30 * slowest / 1e9)
        self.skew = SkewStats()
        self.seq = 0
        self.decoder = decoder if decoder is not None else Decoder(len(self.cameras))
        self._open = False

    @classmethod
    def from_config(cls, cfg: RigSpec, make_camera: Callable[[str, CameraConfig], Camera] | None = None,
                    **kwargs) -> MultiEyeRig:
        """Build from a RigSpec. ``make_camera(view, camera_cfg)`` is the seam for tests;
        the default is an :class:`~capture.opencv_camera.OpenCVCamera` per view."""
        _check_identities(cfg.cameras)
        if make_camera is None:
            from capture.opencv_camera import OpenCVCamera

            def make_camera(view: str, c: CameraConfig) -> Camera:
                return OpenCVCamera(c, view)

        cams = {view: make_camera(view, c) for view, c in cfg.cameras.items()}
        return cls(cams, cfg.baseline_m, cfg.max_skew_s, **kwargs)

    # ---- RigSource -------------------------------------------------------------------
    def open(self) -> None:
        if self._open:
            return
        opened: list[Camera] = []
        try:
            for cam in self.cameras.values():
                cam.open()
                opened.append(cam)
        except BaseException:
            for cam in opened:
                cam.close()
            raise
        self._open = True

    def close(self) -> None:
        for cam in self.cameras.values():
            cam.close()
        self.decoder.close()
        self._open = False

    def _wait_for_history(self, deadline: float) -> dict[str, list[int]]:
        while True:
            times = {v: c.grab_times() for v, c in self.cameras.items()}
            missing = [v for v, t in times.items() if len(t) < 2]
            if not missing:
                return times
            if time.monotonic() > deadline:
                details = "; ".join(
                    f"{v}: {self.cameras[v].stats.last_error or 'no frames yet'}" for v in missing
                )
                raise DeviceError(
                    f"multi-eye: no frames from {', '.join(missing)} within {self.timeout_s:.1f} s "
                    f"({details}); check the cameras (`rigd devices`)"
                )
            time.sleep(0.005)

    def capture_frames(self, encoded: bool = False) -> dict[str, Frame]:
        """One synchronized set of frames (role → Frame); DeviceError when none within timeout.
        ``encoded``: the frames keep their JPEG bytes undecoded (MJPG cameras)."""
        if not self._open:
            self.open()
        deadline = time.monotonic() + self.timeout_s
        last_skew_ms = None
        while True:
            times = self._wait_for_history(deadline)
            periods = {v: estimate_period_ns(t, self.cameras[v].period_ns) for v, t in times.items()}
            latest = {v: t[-1] for v, t in times.items()}
            # Grab times are in each camera's clock; the lead keeps every chosen grab in the
            # future of its reader (a request cannot take a grab that already happened).
            lead = max(periods.values()) // 4 + 2_000_000
            start = max(latest.values()) + lead
            _, not_before, _ = plan_set(latest, periods, start)
            futures = {v: self.cameras[v].request(not_before_ns=not_before[v], encoded=encoded)
                       for v in self.cameras}
            frames: dict[str, Frame] = {}
            for v, fut in futures.items():
                remaining = max(0.0, deadline - time.monotonic()) + 3 * periods[v] / 1e9
                try:
                    frames[v] = fut.result(timeout=remaining)
                except FutureTimeout:
                    for f in futures.values():
                        f.cancel()
                    st = self.cameras[v].stats
                    why = f" (last error: {st.last_error})" if st.last_error else ""
                    raise DeviceError(
                        f"multi-eye: camera {v} ({self.cameras[v].identity}) gave no frame within "
                        f"{self.timeout_s:.1f} s{why}; it is being reopened in the background"
                    ) from None
            ts = [f.timestamp_ns for f in frames.values()]
            skew = max(ts) - min(ts)
            if skew <= self.max_skew_ns:
                self.skew.add(skew / 1e6)
                return frames
            self.skew.dropped += 1
            self.skew.last_dropped_ms = last_skew_ms = skew / 1e6
            log.debug("multi-eye: dropped a set with skew %.1f ms", skew / 1e6)
            if time.monotonic() > deadline:
                spread = ", ".join(f"{v} {f.timestamp_ns / 1e6:.1f}" for v, f in frames.items())
                raise DeviceError(
                    f"multi-eye: no set within the skew bound {self.max_skew_ns / 1e6:.1f} ms for "
                    f"{self.timeout_s:.1f} s (last skew {last_skew_ms:.1f} ms; grab times ms: {spread}); "
                    "the cameras' fps differ or their phases are too far apart: set equal fps, or "
                    "raise max_skew_s in the rig file"
                )

    def grab_set(self) -> PendingSet:
        """The next set within the skew bound, undecoded (phase one; see the module docstring)."""
        frames = self.capture_frames(encoded=True)
        pending = PendingSet(frames, self.seq)
        self.seq += 1
        return pending

    def decode_set(self, grabbed: PendingSet | Multiview, scale: int = 1) -> Multiview:
        """Phase two: decode a set's views in parallel at 1/``scale`` (frames a camera could not
        hand over compressed are already decoded, at full size)."""
        if isinstance(grabbed, Multiview):
            return grabbed
        frames = grabbed.frames
        if not all(f.data is not None for f in frames.values()):
            scale = 1  # one view came decoded at full size: decode the others at full size too
        images = {v: f.image for v, f in frames.items() if f.data is None}
        images.update(self.decoder.decode_many(
            {v: f.data for v, f in frames.items() if f.data is not None}, scale))
        return Multiview(
            images={v: images[v] for v in frames},
            timestamps_ns=grabbed.timestamps_ns,
            positions_m={v: NOMINAL_POSITION.get(v, 0.0) * self.baseline_m for v in frames},
            rig_kind=self.kind,
            rectified=False,
            camera_ids={v: c.identity for v, c in self.cameras.items()},
            camera_settings={v: c.settings for v, c in self.cameras.items()},
            seq=grabbed.seq,
            extra={"skew_ms": grabbed.skew_ns / 1e6, "decode_scale": scale},
        )

    def capture(self) -> Multiview:
        return self.decode_set(self.grab_set())

    def stats(self) -> dict[str, float]:
        out = self.skew.as_dict()
        out["decoded_views"] = float(self.decoder.decoded)
        out["decoded_sets"] = float(self.decoder.decoded_sets)
        for v, cam in self.cameras.items():
            for k, value in cam.stats.as_dict().items():
                out[f"{v}.{k}"] = value
        return out

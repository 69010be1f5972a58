"""Two-phase capture on replayed MJPG cameras: readers keep the JPEG bytes, the multi-eye rig
pairs and skew-checks on grab timestamps, and only sets a consumer takes are decoded (counted by
the rig's Decoder); reduced-scale decode + scaled maps rectify like full decode + remap."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from calibration.collinear import CameraGeometry
from calibration.pipeline import calibration_from_geometry
from calibration.rectify import Rectifier, choose_decode_scale
from capture.camera import CameraConfig
from capture.decode import decode_jpeg, reduced_size, scaled_intrinsics
from capture.multieye import MultiEyeRig
from capture.opencv_camera import OpenCVCamera
from capture.pipeline import Pipeline
from rig.errors import DeviceError
from tests.mocks.frames import decode_index, textured_scene, write_video
from tests.waiting import wait_until

MS = 1_000_000
H, W = 48, 64


def mjpg_rig(tmp_path, offsets_ms: dict[str, float], fps: float = 20.0, **kw) -> MultiEyeRig:
    cams = {}
    for view, off in offsets_ms.items():
        path = write_video(tmp_path / f"{view}.avi", 40, fps=fps, h=H, w=W)
        off_ns = int(off * MS)
        cams[view] = OpenCVCamera(
            CameraConfig(source=path, fps=fps, width=W, height=H), view, pace=True, loop=True,
            clock=lambda o=off_ns: time.monotonic_ns() + o, min_stall_s=0.2, backoff_s=(0.02, 0.1),
        )
    return MultiEyeRig(cams, baseline_m=0.04, **kw)


def test_mjpg_reader_hands_over_jpeg_bytes_undecoded(tmp_path):
    path = write_video(tmp_path / "c.avi", 10, h=H, w=W)
    cam = OpenCVCamera(CameraConfig(source=path, fps=30.0), "center", pace=False)
    with cam:
        assert cam.raw_mode
        f = cam.request(encoded=True).result(timeout=5)
        assert f.image is None and f.data is not None and f.data.ravel()[:2].tobytes() == b"\xff\xd8"
        g = cam.read(5.0)  # a plain request is decoded by the reader, straight to RGB
        st = cam.stats
    assert g.image.shape == (H, W, 3)
    assert decode_index(decode_jpeg(f.data)) == f.index - 1 and decode_index(g.image) == g.index - 1
    assert st.handed_encoded == 1 and st.decoded == 1


def test_skewed_sets_are_dropped_before_any_decode(tmp_path):
    # 25 ms = half a period at 20 fps: the best pairing is 25 ms apart, the bound 5 ms
    rig = mjpg_rig(tmp_path, {"center": 0.0, "right": 25.0}, max_skew_s=0.005, timeout_s=0.5)
    with rig, pytest.raises(DeviceError, match="skew bound"):
        rig.capture()
    st = rig.stats()
    assert st["dropped_sets"] >= 1 and st["sets"] == 0
    assert st["decoded_views"] == 0 and st["decoded_sets"] == 0
    assert st["center.decoded"] == 0 and st["right.decoded"] == 0
    assert st["center.handed_encoded"] >= 1


def test_only_taken_sets_are_decoded_and_skew_stats_are_exact(tmp_path):
    rig = mjpg_rig(tmp_path, {"left": 0.0, "center": 4.0, "right": 8.0})
    with rig:
        pending = [rig.grab_set() for _ in range(5)]
        assert rig.decoder.decoded == 0  # grabbed, paired, skew-checked: nothing decoded
        mv = rig.decode_set(pending[-1])
        st = rig.stats()
    assert rig.decoder.decoded == 3 and rig.decoder.decoded_sets == 1
    assert mv.seq == pending[-1].seq and mv.images["center"].shape == (H, W, 3)
    assert mv.timestamps_ns == pending[-1].timestamps_ns
    # the skew statistics are the accepted sets' grab-time spreads, to the nanosecond
    assert list(rig.skew.skews_ms) == [p.skew_ns / 1e6 for p in pending]
    assert st["sets"] == 5 and all(p.skew_ns <= rig.max_skew_ns for p in pending)
    # grabbed at full rate; the readers decoded nothing themselves
    assert st["center.decoded"] == 0 and st["center.grabbed"] > st["center.handed_encoded"]
    # each view is the frame its camera grabbed (a looping 40-frame recording)
    for v, im in mv.images.items():
        assert decode_index(im) == (pending[-1].frames[v].index - 1) % 40


def test_pipeline_decodes_only_the_sets_its_consumers_take(tmp_path):
    rig = mjpg_rig(tmp_path, {"left": 0.0, "center": 2.0, "right": 4.0}, fps=40.0)
    p = Pipeline(rig, require_rectified=False, take_hz=4.0)
    p.start()
    try:
        assert wait_until(lambda: p.stats()["capture_out"] >= 20)
        viewed = p.newest(timeout_s=5.0)
        again = p.newest(after_seq=viewed.seq - 1)  # the same set: not decoded a second time
    finally:
        p.stop()
    st = p.stats()
    taken = st["rectify_out"] + st["rectify_errors"]
    # every decode is a set a consumer took: the paced buffer side, or the viewer
    assert st["decoded_sets"] <= taken + 1
    assert rig.decoder.decoded == 3 * st["decoded_sets"]
    assert st["decoded_sets"] < st["capture_out"] / 2  # most sets were never decoded
    assert again is viewed or again.seq > viewed.seq


def test_newest_fresh_waits_for_a_set_grabbed_after_the_call(tmp_path):
    rig = mjpg_rig(tmp_path, {"left": 0.0, "center": 2.0, "right": 4.0}, fps=40.0)
    p = Pipeline(rig, require_rectified=False, take_hz=4.0)
    p.start()
    try:
        assert wait_until(lambda: p.stats()["capture_out"] >= 5)
        before = p._latest.seq  # the newest grabbed when the live view asks
        fresh = p.newest(timeout_s=60.0, fresh=True)
        stale = p.newest(after_seq=fresh.seq - 1)
    finally:
        p.stop()
    assert fresh.seq > before  # not the set that was already waiting
    assert stale.seq >= fresh.seq


# -- decode at the scale the output needs ----------------------------------------------------
RAW = (640, 480)


def _geometry() -> dict[str, CameraGeometry]:
    f = 560.0
    geoms = {}
    for i, v in enumerate(("left", "center", "right")):
        K = np.array([[f, 0, 319.5 + 3 * i], [0, f, 239.5 - 2 * i], [0, 0, 1]], np.float64)
        a = np.deg2rad(0.6 * (i - 1))
        R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        dist = np.array([-0.05, 0.01, 0.0, 0.0, 0.0])
        geoms[v] = CameraGeometry(K, dist, R, np.array([0.04 * (i - 1), 0.0, 0.0]), RAW)
    return geoms


@pytest.mark.parametrize("size, scale", [((300, 220), 2), ((150, 110), 4)])
def test_reduced_decode_with_scaled_maps_matches_full_decode_and_remap(size, scale):
    calib = calibration_from_geometry(_geometry(), "center", size, 0.02, "synthetic", "t-reduced")
    assert choose_decode_scale(calib) == scale
    rect = Rectifier(calib)
    assert rect.decode_scale == scale
    scene = cv2.GaussianBlur(textured_scene(RAW[1], RAW[0], seed=3), (0, 0), 2.0)
    ok, jpg = cv2.imencode(".jpg", scene, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    full = rect.remap_view("right", decode_jpeg(jpg, 1))
    small_img = decode_jpeg(jpg, scale)
    assert small_img.shape[1::-1] == reduced_size(*RAW, scale)
    reduced = rect.remap_view("right", small_img, scale=scale)
    diff = np.abs(full.astype(np.int16) - reduced.astype(np.int16))
    inner = diff[4:-4, 4:-4]
    assert inner.mean() < 2.5 and np.percentile(inner, 99) < 8


def test_decode_scale_stays_full_when_the_output_needs_the_resolution():
    calib = calibration_from_geometry(_geometry(), "center", (600, 440), 0.0, "synthetic", "t-full")
    assert choose_decode_scale(calib) == 1
    K = np.array([[100.0, 0, 63.5], [0, 100.0, 47.5], [0, 0, 1]])
    K2 = scaled_intrinsics(K, 2)
    # raw pixel centre u = 2u' + 0.5: raw 63.5 ↔ reduced 31.5
    assert K2[0, 0] == 50.0 and K2[0, 2] == 31.5 and K2[1, 2] == 23.5

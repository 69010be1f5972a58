"""The OpenCV camera driver on recordings, through the real cv2.VideoCapture (CAP_IMAGES, MJPG)."""

from __future__ import annotations

import os
import time

import pytest

from capture.camera import CameraConfig
from capture.opencv_camera import OpenCVCamera, classify_source
from rig.errors import DeviceError
from tests.mocks.frames import decode_index, write_image_sequence, write_video


def wait_until(pred, timeout_s: float = 5.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.01)
    return False


def test_classify_source():
    assert classify_source("0").kind == "device" and classify_source("0").arg == 0
    assert classify_source("/dev/v4l/by-id/usb-x-video-index0").kind == "device"
    assert classify_source("rec/%06d.png").kind == "images"
    assert classify_source("rec/cam.avi").kind == "video"
    with pytest.raises(DeviceError, match="got nothing"):
        classify_source("  ")


def test_image_sequence_on_demand_gives_every_frame_in_order_then_ends(tmp_path):
    pattern = write_image_sequence(tmp_path / "seq", 5)
    cam = OpenCVCamera(CameraConfig(source=pattern, fps=30), "center", pace=False)
    with cam:
        frames = [cam.read(timeout_s=3.0) for _ in range(5)]
        assert [decode_index(f.image) for f in frames] == [0, 1, 2, 3, 4]
        # BGR→RGB once at the boundary: the bottom half was written as BGR (40, 90, 200).
        assert tuple(frames[0].image[-1, 0]) == (200, 90, 40)
        assert all(a.timestamp_ns < b.timestamp_ns for a, b in zip(frames, frames[1:], strict=False))
        with pytest.raises(DeviceError, match="ended after 5 frames"):
            cam.read(timeout_s=3.0)
        st = cam.stats
        assert st.decoded == 5 and st.grabbed == 5 and st.dropped == 0


def test_skip_and_injected_clock(tmp_path):
    pattern = write_image_sequence(tmp_path / "seq", 6)
    offset = 10**12
    cam = OpenCVCamera(CameraConfig(source=pattern), "left", pace=False,
                       clock=lambda: time.monotonic_ns() + offset)
    with cam:
        f = cam.read(timeout_s=3.0, skip=2)
        assert decode_index(f.image) == 2
        assert f.timestamp_ns > offset  # stamped by the injected clock
        assert cam.stats.dropped == 2  # the two skipped grabs were never decoded


def test_paced_video_loops_and_drops_frames_nobody_takes(tmp_path):
    path = write_video(tmp_path / "cam.avi", 4, fps=100)
    cam = OpenCVCamera(CameraConfig(source=path, fps=100), "center", pace=True, loop=True)
    with cam:
        seen = [decode_index(cam.read(timeout_s=3.0).image) for _ in range(7)]
        time.sleep(0.1)  # the reader keeps grabbing at 100 fps while nobody asks
        st = cam.stats
    assert set(seen) <= {0, 1, 2, 3} and len(seen) == 7  # looped past the 4-frame file
    assert st.decoded == 7 and st.dropped > 0 and st.grabbed == st.decoded + st.dropped


def test_missing_or_empty_recording_is_a_clear_error(tmp_path):
    with pytest.raises(DeviceError, match="not found"):
        OpenCVCamera(CameraConfig(source=str(tmp_path / "nope" / "%06d.png"))).open()
    (tmp_path / "empty").mkdir()
    with pytest.raises(DeviceError, match="no frames found"):
        OpenCVCamera(CameraConfig(source=str(tmp_path / "empty" / "%06d.png"))).open()
    with pytest.raises(DeviceError, match="not found"):
        OpenCVCamera(CameraConfig(source=str(tmp_path / "none.avi"))).open()


def test_recording_vanishes_mid_run_and_comes_back(tmp_path):
    folder = tmp_path / "seq"
    pattern = write_image_sequence(folder, 200)
    cam = OpenCVCamera(CameraConfig(source=pattern, fps=100), "right", pace=True, loop=True,
                       min_stall_s=0.1, stall_periods=3, backoff_s=(0.02, 0.1))
    with cam:
        cam.read(timeout_s=3.0)
        os.rename(folder, tmp_path / "away")
        assert wait_until(lambda: not cam.stats.connected), "stall not detected"
        with pytest.raises(DeviceError, match="no frame within"):
            cam.read(timeout_s=0.2)  # a consumer sees a timeout, not a hang
        os.rename(tmp_path / "away", folder)
        frame = cam.read(timeout_s=5.0)
        st = cam.stats
    assert st.reconnects == 1 and st.read_failures >= 1
    assert decode_index(frame.image) < 200


def test_read_before_open_and_after_close_fail_cleanly(tmp_path):
    pattern = write_image_sequence(tmp_path / "seq", 3)
    cam = OpenCVCamera(CameraConfig(source=pattern), pace=False)
    with pytest.raises(DeviceError, match="not open"):
        cam.read(timeout_s=0.5)
    cam.open()
    fut = cam.request(not_before_ns=time.monotonic_ns() + 10**12)  # never satisfiable
    cam.close()
    with pytest.raises(DeviceError, match="closed"):
        fut.result(timeout=1.0)
    cam.close()  # twice is fine

"""Device-path behaviour of the OpenCV driver (open-time props, read-back, advice, reconnects),
with a fake VideoCapture handed in through the capture-factory seam."""

from __future__ import annotations

import logging
import os
import time

import cv2
import pytest

from capture.camera import CameraConfig
from capture.opencv_camera import OpenCVCamera, advice_for, fourcc_code
from rig.errors import DeviceError
from tests.mocks.fake_capture import FakeV4L2Capture, fake_factory

CFG = dict(source="0", width=640, height=480, fps=200.0, fourcc="MJPG", buffer_size=2,
           exposure=156.0, gain=0.0, white_balance_k=4600.0)


def test_open_time_properties_and_manual_controls_are_set_and_read_back(caplog):
    factory, made = fake_factory()
    cam = OpenCVCamera(CameraConfig(**CFG), "left", capture_factory=factory)
    with caplog.at_level(logging.WARNING), cam:
        cam.read(timeout_s=2.0)
        s = cam.settings
    cap = made[0]
    assert cap.api == cv2.CAP_V4L2
    # props were given at open time (before streaming), not set afterwards
    assert cap.props[cv2.CAP_PROP_FOURCC] == fourcc_code("MJPG")
    assert (s["width"], s["height"], s["fourcc"], s["buffer_size"]) == (640, 480, "MJPG", 2)
    assert cap.props[cv2.CAP_PROP_AUTO_EXPOSURE] == 1.0 and s["exposure"] == 156.0
    assert s["auto_wb"] == 0.0 and s["wb_temperature"] == 4600.0
    assert s["not_accepted"] == [] and "did not accept" not in caplog.text


def test_refused_settings_are_named_in_a_warning(caplog):
    factory, _ = fake_factory(refuse={cv2.CAP_PROP_EXPOSURE: 300.0, cv2.CAP_PROP_FPS: 30.0})
    cam = OpenCVCamera(CameraConfig(**CFG), "center", capture_factory=factory)
    with caplog.at_level(logging.WARNING), cam:
        s = cam.settings
    assert set(s["not_accepted"]) == {"exposure", "fps"}
    assert "exposure (asked 156.0, camera has 300.0)" in caplog.text
    assert "fps (asked 200.0, camera has 30.0)" in caplog.text


@pytest.mark.parametrize(
    "native, expect",
    [
        ("VIDIOC_STREAMON: No space left on device", "out of bandwidth"),
        ("VIDEOIO(V4L2:/dev/video0): can't open camera: Permission denied", "video group"),
        ("VIDIOC_STREAMON: Device or resource busy", "another program"),
        ("", "delivered no frame; check the cable"),
    ],
)
def test_stream_start_failures_get_advice(native, expect):
    factory, made = fake_factory(stderr_on_first_grab=native)
    cam = OpenCVCamera(CameraConfig(**CFG), "right", capture_factory=factory)
    with pytest.raises(DeviceError, match=expect):
        cam.open()
    assert made[0].released


def test_advice_patterns():
    assert "MJPG" in advice_for("xx VIDIOC_STREAMON: No space left on device xx")
    assert advice_for("all fine") is None


def test_missing_device_path_points_to_rigd_devices():
    cam = OpenCVCamera(CameraConfig(source="/dev/v4l/by-id/usb-none-video-index0"), "left")
    with pytest.raises(DeviceError, match="not found.*rigd devices"):
        cam.open()


def test_unopenable_device():
    factory, _ = fake_factory(opened=False)
    with pytest.raises(DeviceError, match="could not be opened"):
        OpenCVCamera(CameraConfig(**CFG), capture_factory=factory).open()


def test_stalled_camera_is_reopened_and_counted():
    made: list[FakeV4L2Capture] = []

    def factory(source, api, params):
        # The first device dies after 5 frames (unplugged); the re-plugged one keeps going.
        cap = FakeV4L2Capture(source, api, params, dead_after=5 if not made else None)
        made.append(cap)
        return cap

    cam = OpenCVCamera(CameraConfig(**CFG), "center", capture_factory=factory,
                       min_stall_s=0.05, stall_periods=2, backoff_s=(0.01, 0.05))
    with cam:
        end = time.monotonic() + 5
        while cam.stats.reconnects == 0 and time.monotonic() < end:
            time.sleep(0.01)
        f = cam.read(timeout_s=2.0)
        st = cam.stats
    assert st.reconnects == 1 and st.read_failures >= 1 and len(made) == 2
    assert made[0].released and f.image.shape == (48, 64, 3)


def test_camera_that_never_delivers_after_open_times_out_with_reason():
    factory, made = fake_factory(dead_after=1)  # every instance: one frame, then silence
    cam = OpenCVCamera(CameraConfig(**CFG), "left", capture_factory=factory,
                       min_stall_s=0.05, stall_periods=2, backoff_s=(0.01, 0.02))
    with cam:
        cam.read(timeout_s=1.0)
        time.sleep(0.2)
        with pytest.raises(DeviceError, match="no frame within 0.3 s"):
            cam.read(timeout_s=0.3, not_before_ns=time.monotonic_ns() + 10**9)
    assert len(made) >= 2  # it kept trying to reopen


def test_serial_guards_against_swapped_video_nodes(tmp_path, monkeypatch):
    import capture.opencv_camera as oc

    by_id = tmp_path / "by-id"
    by_id.mkdir()
    os.symlink("/dev/video0", by_id / "usb-HD_USB_Camera_SN0002-video-index0")
    monkeypatch.setattr(oc, "BY_ID_DIR", by_id)
    factory, made = fake_factory()
    right = OpenCVCamera(CameraConfig(**{**CFG, "serial": "SN0001"}), "right", capture_factory=factory)
    with pytest.raises(DeviceError, match="is usb-HD_USB_Camera_SN0002-video-index0, expected serial SN0001"):
        right.open()
    assert made == []  # refused before opening the wrong camera
    ok = OpenCVCamera(CameraConfig(**{**CFG, "serial": "SN0002"}), "center", capture_factory=factory)
    with ok:
        assert ok.identity == "SN0002"

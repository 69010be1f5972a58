"""Multi-eye sync: the pairing plan on known timestamps, and whole rigs of replayed cameras whose
clocks carry known offsets (the injected clock is the test seam)."""

from __future__ import annotations

import logging
import os
import time

import pytest

from capture.camera import CameraConfig
from capture.factory import make_source
from capture.multieye import MultiEyeRig, estimate_period_ns, plan_set
from capture.opencv_camera import OpenCVCamera
from rig.app.config import RigConfig
from rig.errors import ConfigError, DeviceError
from tests.mocks.frames import write_image_sequence

MS = 1_000_000


def test_plan_set_picks_nearest_grabs_around_the_circle():
    T = 33 * MS
    # right lags center by 30 ms = leads by 3 ms on the circle: pair with its *next* grab
    latest = {"left": 1000 * MS, "center": 1002 * MS, "right": 1000 * MS + 30 * MS}
    chosen, nb, spread = plan_set(latest, {k: T for k in latest}, start_ns=1031 * MS)
    assert spread == 5 * MS  # phases 0, 2, −3 ms
    assert chosen["right"] - chosen["left"] == -3 * MS and chosen["center"] - chosen["left"] == 2 * MS
    # every chosen grab is in the future and is what "first grab ≥ not_before" returns
    for v in latest:
        assert chosen[v] >= 1031 * MS and chosen[v] > latest[v]
        assert chosen[v] - T < nb[v] <= chosen[v]


def test_plan_set_spread_is_the_circular_minimum():
    T = 100 * MS
    latest = {"a": 0, "b": 40 * MS, "c": 80 * MS}  # gaps 40, 40, 20 → best span 60
    _, _, spread = plan_set(latest, {k: T for k in latest}, start_ns=90 * MS)
    assert spread == 60 * MS
    with pytest.raises(ValueError):
        plan_set({}, {}, 0)


def test_estimate_period_ignores_one_late_frame():
    times = [0, 10, 20, 45, 50, 60, 70]
    assert estimate_period_ns(times, 99) == 10
    assert estimate_period_ns([5], 99) == 99


def make_rig(tmp_path, offsets_ms: dict[str, float], fps: float = 20.0, **kw) -> MultiEyeRig:
    cams = {}
    for view, off in offsets_ms.items():
        pattern = write_image_sequence(tmp_path / view, 40)
        off_ns = int(off * MS)
        cams[view] = OpenCVCamera(
            CameraConfig(source=pattern, fps=fps), view, pace=True, loop=True,
            clock=lambda o=off_ns: time.monotonic_ns() + o, min_stall_s=0.1, backoff_s=(0.02, 0.1),
        )
    return MultiEyeRig(cams, baseline_m=0.04, **kw)


def test_known_offsets_show_up_as_skew_and_sets_stay_within_bound(tmp_path):
    rig = make_rig(tmp_path, {"left": 0.0, "center": 6.0, "right": 12.0})
    assert rig.max_skew_ns == 25 * MS  # default: half a period at 20 fps
    with rig:
        mvs = [rig.capture() for _ in range(4)]
    st = rig.stats()
    assert all(mv.skew_ns <= 25 * MS for mv in mvs)
    # paced replays grab on a common grid, so the skew is the injected 12 ms (± scheduling jitter)
    assert 6.0 <= st["skew_mean_ms"] <= 25.0 and st["sets"] == 4
    mv = mvs[-1]
    assert mv.positions_m == {"left": -0.04, "center": 0.0, "right": 0.04}
    assert mv.rig_kind == "multi-eye" and not mv.rectified
    assert mv.camera_ids["left"].endswith(os.path.join("left", "%06d.png"))
    assert mv.camera_settings["center"]["fps"] == 20.0
    assert mvs[1].seq == 1 and mv.images["center"].shape == (48, 64, 3)
    # every attempted set decodes one frame per camera; sets lost to scheduling jitter count too
    assert st["center.decoded"] == st["sets"] + st["dropped_sets"]
    assert st["center.grabbed"] > st["center.decoded"]  # grabbed at full rate, decoded on demand


def test_offset_beyond_bound_drops_sets_and_says_why(tmp_path):
    # 25 ms = half a period: the best pairing is still 25 ms apart, bound 5 ms → every set dropped
    rig = make_rig(tmp_path, {"center": 0.0, "right": 25.0}, max_skew_s=0.005, timeout_s=0.5)
    with rig, pytest.raises(DeviceError, match=r"skew bound 5.0 ms.*last skew"):
        rig.capture()
    assert rig.stats()["dropped_sets"] >= 1 and rig.stats()["sets"] == 0


def test_camera_vanishing_fails_capture_cleanly_then_recovers(tmp_path):
    rig = make_rig(tmp_path, {"left": 0.0, "center": 0.0}, fps=50.0, timeout_s=0.4)
    with rig:
        rig.capture()
        os.rename(tmp_path / "left", tmp_path / "left-gone")
        with pytest.raises(DeviceError, match="camera left"):
            for _ in range(20):  # frames already in flight may still complete a set or two
                rig.capture()
        os.rename(tmp_path / "left-gone", tmp_path / "left")
        end = time.monotonic() + 5
        while True:
            try:
                rig.capture()
                break
            except DeviceError:
                assert time.monotonic() < end, "left never came back"
    assert rig.stats()["left.reconnects"] >= 1.0


def test_from_config_binds_roles_and_rejects_bad_identities(tmp_path, caplog):
    pats = {v: write_image_sequence(tmp_path / v, 3) for v in ("left", "center", "right")}
    cfg = RigConfig(kind="multi-eye", cameras={v: CameraConfig(source=p) for v, p in pats.items()})
    rig = make_source(cfg)
    assert isinstance(rig, MultiEyeRig) and list(rig.cameras) == ["left", "center", "right"]
    assert rig.cameras["right"].cfg.source == pats["right"]

    dup = RigConfig(kind="multi-eye", cameras={"left": CameraConfig(source=pats["left"]),
                                               "center": CameraConfig(source=pats["left"])})
    with pytest.raises(ConfigError, match="same camera as cameras.left"):
        MultiEyeRig.from_config(dup)
    bad = RigConfig(kind="multi-eye", cameras={
        "left": CameraConfig(source="/dev/v4l/by-id/usb-Cam_SN0001-video-index0", serial="SN0009"),
        "center": CameraConfig(source="/dev/v4l/by-id/usb-Cam_SN0002-video-index0")})
    with pytest.raises(ConfigError, match="serial 'SN0009' does not match"):
        MultiEyeRig.from_config(bad)
    unstable = RigConfig(kind="multi-eye", cameras={
        "left": CameraConfig(source="/dev/video0", exposure=100), "center": CameraConfig(source="/dev/video2")})
    with caplog.at_level(logging.WARNING):
        MultiEyeRig.from_config(unstable)
    assert "not a stable name" in caplog.text and "differ in exposure" in caplog.text


def test_open_failure_names_the_camera_and_closes_the_others(tmp_path):
    good = write_image_sequence(tmp_path / "c", 3)
    cfg = RigConfig(kind="multi-eye", cameras={"center": CameraConfig(source=good),
                                               "right": CameraConfig(source=str(tmp_path / "x" / "%06d.png"))})
    rig = MultiEyeRig.from_config(cfg)
    with pytest.raises(DeviceError, match="camera right"):
        rig.open()
    assert rig.cameras["center"]._thread is None


def test_close_unblocks_a_waiting_capture(tmp_path):
    import threading

    rig = make_rig(tmp_path, {"center": 0.0, "right": 25.0}, max_skew_s=0.005, timeout_s=30.0)
    rig.open()
    caught: list[Exception] = []

    def cap():
        try:
            rig.capture()
        except Exception as e:
            caught.append(e)

    t = threading.Thread(target=cap)
    t.start()
    time.sleep(0.2)
    rig.close()
    t.join(timeout=3.0)  # the capture would otherwise wait its 30 s timeout
    assert not t.is_alive() and isinstance(caught[0], DeviceError)

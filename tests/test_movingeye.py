"""Moving-eye rig: a camera riding the GRBL simulator's carriage (pyserial on a pty), looking at a
textured scene; the fake camera delivers frames late, as a V4L2 queue does."""

from __future__ import annotations

import time

import numpy as np
import pytest

from capture.camera import CameraConfig
from capture.factory import make_source
from capture.movingeye import MovingEyeRig, SceneMovedError, scene_change, stop_view_names
from capture.opencv_camera import OpenCVCamera
from capture.rail.base import RailConfig, RailError
from capture.rail.grbl import GrblRail
from rig.app.config import RigConfig
from rig.errors import ConfigError, DataError, DeviceError
from tests.mocks.fake_capture import RailViewCapture
from tests.mocks.frames import textured_scene
from tests.mocks.grbl_sim import GrblSim

PX_PER_MM, MARGIN, W = 0.5, 8, 64
STOPS = [0.0, 40.0, 80.0]


class Scene:
    def __init__(self):
        self.image = textured_scene(32, 140, seed=1)

    def __call__(self) -> np.ndarray:
        return self.image

    def view_at(self, mm: float) -> np.ndarray:
        x0 = MARGIN + int(round(mm * PX_PER_MM))
        return self.image[:, x0 : x0 + W]


@pytest.fixture
def rig_parts():
    sim = GrblSim()
    scene = Scene()
    rail_cfg = RailConfig(port=sim.port, speed_mm_s=1000.0, timeout_s=2.0, stops_mm=STOPS, settle_s=0.0)
    rail = GrblRail(rail_cfg, banner_timeout_s=0.2, reply_timeout_s=0.5, poll_s=0.01)
    lag = 3

    def factory(source, api, params):
        cap = RailViewCapture(lambda: sim.x, scene, w=W, px_per_mm=PX_PER_MM, margin=MARGIN,
                              fps=200.0, latency_frames=lag)
        cap.props.update({params[i]: float(params[i + 1]) for i in range(0, len(params), 2)})
        return cap

    cam_cfg = CameraConfig(source="0", width=W, height=32, fps=200.0, buffer_size=lag)
    camera = OpenCVCamera(cam_cfg, "center", capture_factory=factory)
    yield sim, scene, rail, camera, lag
    sim.close()


def test_view_names_by_stop_order():
    assert stop_view_names(3) == ["left", "center", "right"]
    assert stop_view_names(2) == ["center", "right"]
    assert stop_view_names(5) == ["left2", "left", "center", "right", "right2"]
    with pytest.raises(ConfigError):
        stop_view_names(1)


def test_scene_change_metric():
    a = textured_scene(40, 120, seed=3)
    assert scene_change(a, a)["ncc"] == pytest.approx(1.0) and scene_change(a, a)["mad"] == 0.0
    shifted = np.roll(a, 6, axis=1)
    assert scene_change(a, shifted)["ncc"] < 0.5
    brighter = np.clip(a.astype(int) + 5, 0, 255).astype(np.uint8)
    assert scene_change(a, brighter)["ncc"] > 0.99  # exposure drift is not "the scene moved"
    assert scene_change(a, a[:20])["ncc"] == 0.0


def test_scene_captures_each_stop_with_measured_positions_and_no_stale_frames(rig_parts):
    sim, scene, rail, camera, lag = rig_parts
    rig = MovingEyeRig(camera, rail, STOPS, settle_s=0.0, buffer_size=lag)
    with rig:
        mv = rig.capture()
        mv2 = rig.capture()
    assert mv.views == ["left", "center", "right"]
    for view, stop in zip(mv.views, STOPS, strict=True):
        # the exact view from the stop: nothing exposed while the carriage was moving
        np.testing.assert_array_equal(mv.images[view], scene.view_at(stop))
    assert mv.positions_m == pytest.approx({"left": -0.04, "center": 0.0, "right": 0.04})
    assert mv.extra["stops_mm"] == pytest.approx({"left": 0.0, "center": 40.0, "right": 80.0})
    assert mv.rig_kind == "moving-eye" and not mv.rectified
    assert mv.timestamps_ns["left"] < mv.timestamps_ns["center"] < mv.timestamps_ns["right"]
    assert sim.x == 0.0  # back at the first stop, ready for the next scene
    assert mv2.seq == 1 and rig.stats()["scenes"] == 2.0 and rig.stats()["scenes_rejected"] == 0.0


def test_without_draining_the_queue_frames_would_be_stale(rig_parts):
    """The control experiment for the test above: skip=0 takes frames exposed mid-move."""
    sim, scene, rail, camera, lag = rig_parts
    # scene check off: the stale re-capture at the first stop would reject the scene otherwise
    rig = MovingEyeRig(camera, rail, STOPS, settle_s=0.0, buffer_size=0, min_ncc=-1.0, max_mad=1.0)
    with rig:
        mv = rig.capture()
    stale = [v for v, s in zip(mv.views, STOPS, strict=True)
             if not np.array_equal(mv.images[v], scene.view_at(s))]
    assert stale, "fake camera latency did not bite; the stale-frame test proves nothing"


def test_scene_moving_is_rejected_counted_and_the_rig_carries_on(rig_parts):
    sim, scene, rail, camera, lag = rig_parts
    original = scene.image
    rig = MovingEyeRig(camera, rail, STOPS, settle_s=0.0, buffer_size=lag, scene_attempts=1)

    real_move = rail.move_to

    def move_and_disturb(mm, timeout_s=None):
        if mm == 80.0 and scene.image is original:
            scene.image = np.roll(original, 9, axis=1)  # someone moves the scene mid-sequence
        return real_move(mm, timeout_s)

    rail.move_to = move_and_disturb
    with rig:
        with pytest.raises(SceneMovedError, match="the scene moved") as err:
            rig.capture()
        assert isinstance(err.value, DataError)
        mv = rig.capture()  # the scene is still again: accepted
    assert rig.stats()["scenes_rejected"] == 1.0 and rig.stats()["scenes"] == 1.0
    np.testing.assert_array_equal(mv.images["right"], scene.view_at(80.0))


def test_retry_inside_capture_after_rejection(rig_parts):
    sim, scene, rail, camera, lag = rig_parts
    original = scene.image
    rig = MovingEyeRig(camera, rail, STOPS, settle_s=0.0, buffer_size=lag, scene_attempts=3)
    real_move = rail.move_to

    def move_and_disturb(mm, timeout_s=None):
        if mm == 40.0 and scene.image is original:
            scene.image = np.roll(original, 9, axis=1)
        return real_move(mm, timeout_s)

    rail.move_to = move_and_disturb
    with rig:
        mv = rig.capture()
    assert rig.rejected == 1 and mv.seq == 0


def test_rail_fault_mid_scene_is_a_device_error(rig_parts):
    sim, scene, rail, camera, lag = rig_parts
    rig = MovingEyeRig(camera, rail, STOPS, settle_s=0.0, buffer_size=lag)
    rail.cfg.timeout_s = 0.3
    with rig:
        sim.stall_at_mm = 20.0
        with pytest.raises(RailError, match="did not reach 40 mm") as err:
            rig.capture()
        assert isinstance(err.value, DeviceError)
        assert camera.stats.connected  # the camera carried on


def test_from_config_and_descending_stops(rig_parts):
    sim, scene, rail, camera, lag = rig_parts
    cfg = RigConfig(kind="moving-eye", cameras={"center": camera.cfg},
                    rail=RailConfig(port=sim.port, stops_mm=[80.0, 40.0, 0.0], settle_s=0.0,
                                    speed_mm_s=1000.0, timeout_s=2.0))
    built = make_source(cfg)
    assert isinstance(built, MovingEyeRig) and isinstance(built.rail, GrblRail)
    rig = MovingEyeRig.from_config(cfg, make_camera=lambda v, c: camera, make_rail=lambda r: rail)
    rig.stops_mm = [80.0, 40.0, 0.0]
    with rig:
        mv = rig.capture()
    # first stop is still "left" (negative) when the stops run the other way
    assert mv.positions_m == pytest.approx({"left": -0.04, "center": 0.0, "right": 0.04})
    np.testing.assert_array_equal(mv.images["left"], scene.view_at(80.0))


class _LateStampCapture(RailViewCapture):
    """A camera whose grab exposes first and returns (is stamped) a long while later, as a
    loaded machine's reader thread can: the first grab stamped after a stop may have been
    exposed before it, mid-move."""

    def grab(self) -> bool:
        self.queue.append(self._expose())
        while len(self.queue) > self.latency + 1:
            self.queue.popleft()
        self.current = self.queue[0]
        time.sleep(0.2)
        return True


def test_a_grab_stamped_after_the_stop_but_exposed_before_it_is_not_taken():
    sim = GrblSim()
    scene = Scene()
    rail = GrblRail(RailConfig(port=sim.port, speed_mm_s=1000.0, timeout_s=2.0, stops_mm=STOPS,
                               settle_s=0.0), banner_timeout_s=0.2, reply_timeout_s=0.5,
                    poll_s=0.01)

    def factory(source, api, params):
        return _LateStampCapture(lambda: sim.x, scene, w=W, px_per_mm=PX_PER_MM, margin=MARGIN,
                                 latency_frames=1)

    camera = OpenCVCamera(CameraConfig(source="0", width=W, height=32, fps=5.0, buffer_size=1),
                          "center", capture_factory=factory)
    try:
        with MovingEyeRig(camera, rail, STOPS, settle_s=0.0, buffer_size=1) as rig:
            mv = rig.capture()
    finally:
        sim.close()
    for view, stop in zip(mv.views, STOPS, strict=True):
        np.testing.assert_array_equal(mv.images[view], scene.view_at(stop))

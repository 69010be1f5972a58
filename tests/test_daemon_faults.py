"""Faults during a run (in-process daemon): a camera that fails and stalls for a while and a
viewer that vanishes mid-run; the run goes on, and the faults are counted. Also the capture
pipeline's hand-offs and sd_notify on its own."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import threading
import time

import pytest

from capture.factory import sim_config
from capture.pipeline import Mailbox, Pipeline
from capture.recorder import find_scenes, read_scene
from capture.sim_source import SimSource
from capture.source import RigSource
from online.rerun_server import port_open, rerun_executable
from online.stream import StreamConfig
from rig.app.config import load_rig
from rig.app.daemon import Daemon, DaemonOptions
from rig.app.sdnotify import Notifier
from rig.errors import ConfigError, DataError, DeviceError
from tests.conftest import make_multiview
from tests.daemon_util import tiny_rig
from tests.waiting import wait_until


class FlakyCamera(RigSource):
    """The sim rig, except that captures ``fail`` raise DeviceError (a camera unplugged) and
    capture ``stall_at`` blocks for ``stall_s`` (a hung USB transfer)."""

    kind = "sim"

    def __init__(self, inner: RigSource, fail: range, stall_at: int, stall_s: float):
        self.inner, self.fail, self.stall_at, self.stall_s = inner, fail, stall_at, stall_s
        self.calls = 0
        self.opens = 0

    def open(self) -> None:
        self.opens += 1
        self.inner.open()

    def capture(self):
        i = self.calls
        self.calls += 1
        time.sleep(0.05)  # 20 fps
        if i in self.fail:
            raise DeviceError(f"camera /dev/video0: read failed (test fault {i})")
        if i == self.stall_at:
            time.sleep(self.stall_s)
        return self.inner.capture()

    def close(self) -> None:
        self.inner.close()

    @property
    def rectified(self) -> bool:
        return True


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_camera_dropout_and_vanished_viewer_do_not_stop_training(tmp_path):
    exe = rerun_executable()
    if exe is None:
        pytest.skip("rerun CLI not installed")
    cfg = load_rig(tiny_rig(tmp_path))
    port = _free_port()
    viewer = subprocess.Popen([exe, "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              env=dict(os.environ, RERUN_ANALYTICS="0"), start_new_session=True)
    try:
        assert wait_until(lambda: port_open("127.0.0.1", port)), "the viewer never listened"
        camera = FlakyCamera(SimSource(sim_config(cfg)), fail=range(6, 8), stall_at=12, stall_s=1.0)
        cfg.finetune.loop.show_every = 2
        opts = DaemonOptions(
            record_dir=str(tmp_path / "scenes"),
            stream=StreamConfig(sink="connect", url=f"rerun+http://127.0.0.1:{port}/proxy",
                                probe_interval_s=0.2),
        )
        d = Daemon(cfg, opts, source=camera, notifier=Notifier(None))
        stop = threading.Event()
        ended = threading.Event()

        def steps() -> int:
            return d.loop.stats.steps_run if d.loop is not None else 0

        def conduct():
            """Kill the viewer once it has frames; stop the run once capture has come back
            from the failures and the stall, and frames were dropped while the viewer was
            gone — counters, not a step budget that a busy machine may spend first."""
            try:
                if wait_until(lambda: ended.is_set() or (
                        d.stream is not None and d.stream.connects and steps() >= 8)):
                    os.killpg(viewer.pid, signal.SIGKILL)
                wait_until(lambda: ended.is_set() or (
                    camera.calls > 20 and steps() >= 12 and d.stream.dropped_offline > 0))
            finally:
                stop.set()

        conductor = threading.Thread(target=conduct)
        conductor.start()
        try:
            rc = d.run(stop)
        finally:
            ended.set()
            conductor.join()
    finally:
        try:
            os.killpg(viewer.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        viewer.wait()
    r = d.result
    assert rc == 0 and d.stop_reason == "signal"  # the conductor's stop, not a failure
    assert r["steps_run"] >= 12
    assert r["capture_errors"] == 2 and r["source_reopens"] == 2 and camera.opens == 3
    assert camera.calls > 20  # capture went on after the failures and the stall
    assert r["stream_connects"] == 1 and r["stream_disconnects"] == 1
    assert r["stream_logged"] > 0 and r["stream_dropped_offline"] > 0
    # the scenes recorded alongside are all complete, and all of them were flushed at the stop
    scenes = find_scenes(tmp_path / "scenes")
    # (a repeat of a recorded scene is counted, not written: the tiny sim repeats its layout)
    assert len(scenes) == d.writer.written == r["recorded"] > 0
    assert d.writer.written + r["record_duplicates"] == r["record_out"] > 10
    assert read_scene(scenes[-1]).size == (64, 128)
    assert not list((tmp_path / "scenes").glob(".tmp-*"))


def test_mailbox_drops_oldest_and_never_blocks():
    box = Mailbox(2)
    assert box.put(1) and box.put(2)
    assert not box.put(3)  # full: 1 is dropped
    assert box.dropped == 1 and box.get(0) == 2 and box.get(0) == 3 and box.get(0.01) is None


def test_slow_consumer_never_blocks_the_camera_reader():
    """A recorder that hangs: capture keeps its rate, the record hand-off drops and counts."""
    gate = threading.Event()

    class Fast(RigSource):
        n = 0

        def open(self): pass

        def close(self): pass

        def capture(self):
            self.n += 1
            time.sleep(0.005)
            return make_multiview(24, 32, seed=self.n % 7, seq=self.n)

    src = Fast()
    p = Pipeline(src, record=lambda mv: gate.wait(10), record_queue=3, max_scenes=200)
    p.start()
    assert p.finished.wait(30)  # all 200 captured while the recorder sat on the first scene
    stats = p.stats()
    gate.set()
    assert p.stop() == []
    assert stats["capture_out"] == 200
    assert stats["dropped_before_record"] >= 150
    assert stats["record_out"] <= 1


def test_rejected_view_set_is_counted_without_reopening_the_source():
    """A DataError (e.g. the moving-eye rig saw the scene move) skips that set; no reopen."""

    class Moving(RigSource):
        n = 0
        opens = 0

        def open(self):
            self.opens += 1

        def close(self): pass

        def capture(self):
            self.n += 1
            time.sleep(0.005)
            if self.n % 3 == 0:
                raise DataError("moving-eye rig: the scene moved during the sweep")
            return make_multiview(24, 32, seed=self.n, seq=self.n)

    src = Moving()
    p = Pipeline(src, max_scenes=10)
    p.start()
    assert p.finished.wait(30)
    stats = p.stats()
    p.stop()
    assert stats["capture_out"] == 10
    assert stats["capture_rejected"] >= 4 and stats["capture_errors"] == 0
    assert stats["source_reopens"] == 0 and src.opens == 1


def test_sd_notify_abstract_socket_and_watchdog_interval():
    name = f"@rigd-test-{os.getpid()}"
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind("\0" + name[1:])
    srv.settimeout(2)
    try:
        n = Notifier.from_env({"NOTIFY_SOCKET": name, "WATCHDOG_USEC": "3000000"})
        assert n.watchdog_interval_s == 1.5
        assert n.ready("starting") and n.watchdog() and n.stopping()
        msgs = [srv.recv(512).decode() for _ in range(3)]
        assert msgs == ["READY=1\nSTATUS=starting", "WATCHDOG=1", "STOPPING=1"]
    finally:
        srv.close()
    # the watchdog is meant for another process: no pings
    other = Notifier.from_env({"NOTIFY_SOCKET": name, "WATCHDOG_USEC": "1000", "WATCHDOG_PID": "1"})
    assert other.watchdog_interval_s is None and not other.watchdog()
    # nobody listens any more: a failed send is counted, never raised
    assert not n.status("x") and n.errors == 1
    assert not Notifier.from_env({}).ready()


def test_pipeline_rectifies_raw_scenes_and_resizes_to_the_buffer():
    """raw → rectifier (here: marks rectified, 2× the buffer size) → resized into the buffer,
    with ground truth disparity and focal length scaled by the same factor."""
    from dataclasses import replace

    from capture.ringbuffer import RingBuffer

    class Raw(RigSource):
        n = 0

        def open(self): pass

        def close(self): pass

        def capture(self):
            self.n += 1
            time.sleep(0.002)
            mv = make_multiview(48, 64, seed=self.n, seq=self.n)
            return replace(mv, rectified=False)

    def rectify(mv):
        return replace(mv, rectified=True, focal_px=200.0)

    buf = RingBuffer(4, ("left", "center", "right"), 24, 32, with_gt=True, min_change=0)
    seen = []
    p = Pipeline(Raw(), rectifier=rectify, buffer=buf, max_scenes=10,
                 on_scene=lambda mv, accepted: seen.append(mv))
    p.start()
    assert p.finished.wait(10)
    assert p.stop() == []
    assert p.stats()["rectify_errors"] == 0 and len(seen) >= 5
    mv = seen[-1]
    assert mv.size == (24, 32) and mv.rectified and mv.focal_px == 100.0
    raw = make_multiview(48, 64, seed=mv.seq, seq=mv.seq)
    assert abs(float(mv.gt_disparity.mean()) - 0.5 * float(raw.gt_disparity.mean())) < 1.0
    assert buf.newest_meta()["focal_px"] == 100.0

    # without a rectifier, raw scenes never reach the buffer (training needs rectified views)
    buf2 = RingBuffer(4, ("left", "center", "right"), 24, 32, min_change=0)
    p2 = Pipeline(Raw(), buffer=buf2, max_scenes=3)
    p2.start()
    assert p2.finished.wait(10)
    p2.stop()
    st = p2.stats()
    assert len(buf2) == 0 and st["rectify_errors"] >= 1
    assert st["rectify_errors"] + st["dropped_before_rectify"] == 3


def test_watchdog_pings_stop_while_a_step_hangs(tmp_path, monkeypatch):
    """WATCHDOG=1 only while the training thread shows signs of life: a step hung for longer
    than the watchdog timeout stops the pings (systemd would restart the daemon)."""
    from online.trainer import Trainer

    real_step = Trainer.step
    calls = {"n": 0}
    hung, release = threading.Event(), threading.Event()
    span: dict[str, float] = {}

    def step(self, batch):
        calls["n"] += 1
        if calls["n"] == 3:  # a hang, held until the test has seen the pings stop
            span["start"] = time.monotonic()
            hung.set()
            release.wait(120)
        return real_step(self, batch)

    monkeypatch.setattr(Trainer, "step", step)
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    path = str(tmp_path / "notify.sock")
    srv.bind(path)
    srv.settimeout(0.05)
    pings: list[float] = []
    stop = threading.Event()

    def receive():
        while not stop.is_set():
            try:
                if srv.recv(512) == b"WATCHDOG=1":
                    pings.append(time.monotonic())
            except TimeoutError:
                pass

    def hold():
        if hung.wait(120):
            # 3 s of hang = 7.5 watchdog timeouts; the pings must stop within the first second
            # (a ping decided just before the hang may still be on its way)
            time.sleep(3.0)
            span["end"] = time.monotonic()
        release.set()

    rx = threading.Thread(target=receive)
    rx.start()
    holder = threading.Thread(target=hold)
    holder.start()
    try:
        cfg = load_rig(tiny_rig(tmp_path))
        n = Notifier(path, watchdog_usec=400_000)  # ping every 0.2 s, alive = within 0.36 s
        d = Daemon(cfg, DaemonOptions(steps=8), notifier=n)
        assert d.run(threading.Event()) == 0
    finally:
        release.set()
        holder.join()
        stop.set()
        rx.join()
        srv.close()
    assert calls["n"] >= 5 and "end" in span
    before = [t for t in pings if t < span["start"]]
    during = [t for t in pings if span["start"] + 1.0 <= t < span["end"]]
    after = [t for t in pings if t >= span["end"]]
    assert before and after  # pinged while the thread moved, and again once it moved on
    assert during == []  # silent while the step hung


class BrokenDriver(RigSource):
    """A driver with a bug (or a config error it raises) on its ``n``-th capture."""

    kind = "sim"

    def __init__(self, error: Exception, n: int = 3):
        self.error, self.n = error, n
        self.calls = self.opens = 0

    def open(self):
        self.opens += 1

    def close(self):
        pass

    def capture(self):
        self.calls += 1
        if self.calls >= self.n:
            raise self.error
        return make_multiview(24, 32, seed=self.calls, seq=self.calls)

    @property
    def rectified(self) -> bool:
        return True


@pytest.mark.parametrize("error", [AttributeError("'NoneType' object has no attribute 'read'"),
                                   ConfigError("rail.stops_mm[2]: outside the soft limits")])
def test_a_programming_or_config_error_in_capture_stops_the_pipeline_with_its_traceback(error, caplog):
    src = BrokenDriver(error)
    p = Pipeline(src, require_rectified=False)
    p.start()
    try:
        assert wait_until(lambda: p.failed is not None), "the error was swallowed"
    finally:
        p.stop()
    assert p.failed is error and p.reopens == 0 and src.opens == 1  # not a device fault
    rec = [r for r in caplog.records if "stage capture failed" in r.getMessage()]
    assert rec and rec[0].exc_info is not None and rec[0].exc_info[1] is error


def test_a_device_fault_reopens_and_goes_on():
    class Unplugged(BrokenDriver):
        def capture(self):
            self.calls += 1
            if self.calls == self.n:
                raise DeviceError("camera /dev/video0: read failed")
            return make_multiview(24, 32, seed=self.calls, seq=self.calls)

    src = Unplugged(DeviceError("unused"))
    p = Pipeline(src, require_rectified=False, max_scenes=6)
    p.start()
    assert wait_until(p.finished.is_set)
    p.stop()
    assert p.failed is None and p.reopens == 1 and src.opens == 2
    assert p.stats()["capture_out"] == 6 and p.stats()["capture_errors"] == 1


def test_daemon_exits_non_zero_when_a_driver_has_a_bug(tmp_path):
    cfg = load_rig(tiny_rig(tmp_path))

    class Scenes(BrokenDriver):  # the tiny rig's size, so the buffer takes them
        def capture(self):
            self.calls += 1
            if self.calls >= self.n:
                raise self.error
            return make_multiview(64, 128, seed=self.calls, seq=self.calls)

    src = Scenes(TypeError("unsupported operand"), n=8)
    d = Daemon(cfg, DaemonOptions(), source=src, notifier=Notifier(None))
    assert d.run(threading.Event()) == 1
    assert d.stop_reason == "capture failed" and isinstance(d.pipeline.failed, TypeError)


def test_first_capture_is_not_retried_when_retrying_cannot_help():
    """A locked rail (RailLocked.retryable = False) fails the first capture at once: no 30 s of
    reopening a rail that only a person can home or unlock."""
    from capture.rail.base import RailLocked
    from rig.app.daemon import Daemon

    class Locked:
        calls = 0

        def capture(self):
            self.calls += 1
            raise RailLocked("rail: in alarm; home the rail (rigd rail home)")

    src = Locked()
    with pytest.raises(RailLocked):
        Daemon._first_scene(None, src, None)
    assert src.calls == 1

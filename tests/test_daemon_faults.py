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

from capture.recorder import find_scenes, read_scene
from capture.source import RigSource, SimSource
from online.stream import StreamConfig, port_open, rerun_executable
from rig.config import load_rig
from rig.daemon import Daemon, DaemonOptions
from rig.errors import DataError, DeviceError
from rig.pipeline import Mailbox, Pipeline
from rig.sdnotify import Notifier
from tests.conftest import make_multiview
from tests.daemon_util import tiny_rig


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
        for _ in range(200):
            if port_open("127.0.0.1", port):
                break
            time.sleep(0.05)
        camera = FlakyCamera(SimSource(cfg), fail=range(6, 8), stall_at=12, stall_s=1.0)
        opts = DaemonOptions(
            steps=30, show_every=2, record_dir=str(tmp_path / "scenes"),
            stream=StreamConfig(sink="connect", url=f"rerun+http://127.0.0.1:{port}/proxy",
                                probe_interval_s=0.2),
        )
        d = Daemon(cfg, opts, source=camera, notifier=Notifier(None))
        stop = threading.Event()

        def kill_viewer_mid_run():
            while not stop.is_set():
                if d.loop is not None and d.stream is not None and d.stream.connects and \
                        d.loop.stats.steps_run >= 8:
                    os.killpg(viewer.pid, signal.SIGKILL)
                    return
                time.sleep(0.05)

        killer = threading.Thread(target=kill_viewer_mid_run)
        killer.start()
        rc = d.run(stop)
        stop.set()
        killer.join()
    finally:
        try:
            os.killpg(viewer.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        viewer.wait()
    r = d.result
    assert rc == 0
    assert r["steps_run"] == 30
    assert r["capture_errors"] == 2 and r["source_reopens"] == 2 and camera.opens == 3
    assert camera.calls > 15  # capture went on after the failures and the stall
    assert r["stream_connects"] == 1 and r["stream_disconnects"] == 1
    assert r["stream_logged"] > 0 and r["stream_dropped_offline"] > 0
    # the scenes recorded alongside are all complete, and all of them were flushed at the stop
    scenes = find_scenes(tmp_path / "scenes")
    assert len(scenes) == r["record_out"] == d.writer.written > 10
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

    def step(self, batch):
        calls["n"] += 1
        if calls["n"] == 3:
            time.sleep(2.0)  # a hang, 5× the watchdog timeout below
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

    rx = threading.Thread(target=receive)
    rx.start()
    try:
        cfg = load_rig(tiny_rig(tmp_path))
        n = Notifier(path, watchdog_usec=400_000)  # ping every 0.2 s, alive = within 0.36 s
        d = Daemon(cfg, DaemonOptions(steps=5), notifier=n)
        assert d.run(threading.Event()) == 0
    finally:
        stop.set()
        rx.join()
        srv.close()
    gaps = [b - a for a, b in zip(pings, pings[1:], strict=False)]
    assert len(pings) >= 3
    assert max(gaps) >= 1.5  # silent during the hang
    assert sorted(gaps)[len(gaps) // 2] < 0.5  # otherwise every ~0.2 s

"""Rerun streaming: pure helpers, a saved recording read back, a bounded queue that drops
instead of blocking, and a viewer that is absent, comes, goes and comes back."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from online.rerun_server import port_open, rerun_executable
from online.stream import (
    RerunStream,
    StreamConfig,
    StreamFrame,
    colorize,
    depth_from_disparity,
    point_cloud,
    url_endpoint,
)
from rig.errors import ConfigError
from tests.rrd import read_rrd
from tests.waiting import wait_until


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _frame(step: int, h: int = 12, w: int = 16, d: float = 8.0) -> StreamFrame:
    rng = np.random.default_rng(step)
    return StreamFrame(
        step=step,
        capture_time_s=1_700_000_000.0 + step,
        images={v: rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for v in ("left", "center", "right")},
        disparity=np.full((h, w), d, np.float32),
        log_sigma=np.zeros((h, w), np.float32),
        focal_px=100.0,
        baseline_m=0.04,
        scalars={"loss/total": 1.0 / (step + 1), "eval/epe": 0.5 * step},
        grab_ns=time.monotonic_ns(),
    )


# -- pure helpers --------------------------------------------------------------------------
def test_depth_is_focal_times_baseline_over_disparity_and_unknown_below_half_a_pixel():
    d = np.array([[8.0, 0.2], [np.nan, 40.0]], np.float32)
    z = depth_from_disparity(d, 100.0, 0.04)
    np.testing.assert_allclose(z, [[0.5, 0.0], [0.0, 0.1]], rtol=1e-6)


def test_point_cloud_back_projects_through_the_pinhole():
    depth = np.zeros((5, 7), np.float32)
    depth[2, 3] = 2.0  # the principal point: straight ahead
    depth[0, 6] = 1.0  # top-right corner
    img = np.zeros((5, 7, 3), np.uint8)
    img[0, 6] = (10, 20, 30)
    pts, cols = point_cloud(depth, img, focal_px=10.0)
    assert pts.shape == (2, 3)
    np.testing.assert_allclose(pts[0], [(6 - 3) * 1.0 / 10, (0 - 2) * 1.0 / 10, 1.0])
    np.testing.assert_allclose(pts[1], [0.0, 0.0, 2.0])
    assert cols[0].tolist() == [10, 20, 30]


def test_colorize_maps_range_ends_and_blacks_out_nonfinite():
    c = colorize(np.array([[0.0, 10.0, np.inf]], np.float32), 0.0, 10.0)
    assert c.shape == (1, 3, 3) and c.dtype == np.uint8
    assert not np.array_equal(c[0, 0], c[0, 1])
    assert c[0, 2].tolist() == [0, 0, 0]


def test_bad_sink_and_url_are_config_errors():
    with pytest.raises(ConfigError, match="rerun sink"):
        StreamConfig(sink="tv")
    with pytest.raises(ConfigError, match="rerun url"):
        url_endpoint("nonsense")
    assert url_endpoint("rerun+http://127.0.0.1:9877/proxy") == ("127.0.0.1", 9877)


# -- save sink -----------------------------------------------------------------------------
def test_saved_recording_holds_entities_values_and_blueprint(tmp_path):
    path = tmp_path / "s.rrd"
    s = RerunStream(StreamConfig(sink="save", path=str(path), queue_size=16, rate_hz=0,
                                 side_every_s=0, depth_every_s=0)).start()
    for i in range(3):
        s.submit(_frame(i))
        assert wait_until(lambda i=i: s.logged == i + 1)  # a newer view frame would replace it
    s.close()
    assert s.logged == 3 and s.dropped == 0
    rec = read_rrd(path)
    for e in ("/rig/center", "/rig/left", "/rig/right", "/disparity", "/uncertainty",
              "/world/camera", "/world/camera/depth", "/world/points", "/loss/total", "/eval/epe"):
        assert e in rec.entities, e
    assert rec.scalars("/eval/epe") == {0: 0.0, 1: 0.5, 2: 1.0}
    assert rec.image_sizes("/rig/center") == [(12, 16, 3)] * 3
    depth = rec.depth_images("/world/camera/depth")
    np.testing.assert_allclose(depth[0], np.full((12, 16), 100.0 * 0.04 / 8.0), rtol=1e-6)
    assert rec.has_blueprint
    # colour images travel as JPEG
    assert all(b[:2] == b"\xff\xd8" for b in rec.encoded_images("/disparity"))
    assert len(rec.encoded_images("/rig/center")) == 3


# -- bounded queue ---------------------------------------------------------------------------
def test_slow_viewer_drops_frames_and_never_blocks_the_caller(tmp_path, monkeypatch):
    s = RerunStream(StreamConfig(sink="save", path=str(tmp_path / "slow.rrd"), queue_size=2))
    gate = threading.Event()
    real = s._log_frame

    def slow(frame):
        gate.wait(5)
        real(frame)

    monkeypatch.setattr(s, "_log_frame", slow)
    s.start()
    results = [s.submit(_frame(i)) for i in range(20)]  # returns at once though nothing logs
    assert results.count(False) >= 18 and s.superseded == results.count(False)
    gate.set()
    s.close()
    assert s.dropped_queue >= 17  # superseded views, and their values beyond the scalar queue
    # the newest frames survived, the oldest were dropped
    assert 19 in read_rrd(tmp_path / "slow.rrd").scalars("/eval/epe").keys() or s.logged < 2


# -- network viewer ----------------------------------------------------------------------------
def _start_viewer(port: int) -> subprocess.Popen:
    exe = rerun_executable()
    if exe is None:
        pytest.skip("rerun CLI not installed")
    p = subprocess.Popen(
        [exe, "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        env=dict(os.environ, RERUN_ANALYTICS="0"), start_new_session=True,
    )
    for _ in range(200):
        if port_open("127.0.0.1", port):
            return p
        time.sleep(0.05)
    _kill(p)
    pytest.fail("rerun viewer did not start")


def _kill(p: subprocess.Popen) -> None:
    """SIGKILL the viewer's whole process group (a vanished viewer, not a polite exit)."""
    try:
        os.killpg(p.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    p.wait()


def _wait(cond, timeout=10.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.05)
    return False


def test_viewer_absent_then_present_then_gone_then_back():
    port = _free_port()
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    s = RerunStream(StreamConfig(sink="connect", url=url, probe_interval_s=0.1, rate_hz=0)).start()
    step = 0

    def feed(n: int) -> None:
        nonlocal step
        for _ in range(n):
            s.submit(_frame(step))
            step += 1
            time.sleep(0.03)

    feed(10)  # nobody listens: dropped, counted
    assert s.dropped_offline >= 1 and s.connects == 0 and s.logged == 0
    viewer = _start_viewer(port)
    try:
        assert _wait(lambda: (feed(1), s.connects == 1)[1])
        logged = s.logged
        feed(5)
        assert _wait(lambda: s.logged > logged)
        _kill(viewer)  # the viewer vanishes mid-run
        assert _wait(lambda: (feed(1), s.disconnects == 1)[1])
        offline = s.dropped_offline
        feed(5)
        assert s.dropped_offline > offline
        viewer = _start_viewer(port)  # and comes back: it gets the stream again
        assert _wait(lambda: (feed(1), s.connects == 2)[1])
        logged = s.logged
        feed(3)
        assert _wait(lambda: s.logged > logged)
    finally:
        s.close(timeout_s=2.0)
        _kill(viewer)
    assert s.errors == 0


def test_serve_binds_loopback_only():
    """`--rerun serve` runs the rerun CLI's web viewer bound to 127.0.0.1 (the SDK's own
    serve functions would listen on every interface)."""
    if rerun_executable() is None:
        pytest.skip("rerun CLI not installed")
    grpc, web = _free_port(), _free_port()
    s = RerunStream(StreamConfig(sink="serve", port=grpc, web_port=web, probe_interval_s=0.1)).start()
    try:
        assert s.cfg.url == f"rerun+http://127.0.0.1:{grpc}/proxy"
        listening = _listening_ports()
        assert listening.get(grpc) == {"127.0.0.1"}, listening.get(grpc)
        assert _wait(lambda: (s.submit(_frame(0)), s.connects == 1)[1])
    finally:
        s.close(timeout_s=2.0)
    assert grpc not in _listening_ports()  # the viewer went with the stream


def _listening_ports() -> dict[int, set[str]]:
    """port → local addresses of listening TCP sockets (IPv4 and IPv6), from /proc/net."""
    out: dict[int, set[str]] = {}
    for name, v6 in (("/proc/net/tcp", False), ("/proc/net/tcp6", True)):
        try:
            lines = open(name).read().splitlines()[1:]
        except OSError:
            continue
        for ln in lines:
            local, state = ln.split()[1], ln.split()[3]
            if state != "0A":  # LISTEN
                continue
            addr, port = local.split(":")
            if v6:
                ip = "::" if set(addr) == {"0"} else ("::1" if addr.endswith("01000000") and set(addr[:24]) == {"0"} else addr)
            else:
                ip = ".".join(str(int(addr[i:i + 2], 16)) for i in (6, 4, 2, 0))
            out.setdefault(int(port, 16), set()).add(ip)
    return out


# -- newest view, rate, size, and a recording that survives the stop --------------------------
def test_view_frames_keep_only_the_newest_and_scalars_queue(tmp_path, monkeypatch):
    s = RerunStream(StreamConfig(sink="save", path=str(tmp_path / "v.rrd"), rate_hz=0))
    gate = threading.Event()
    real = s._log_frame
    monkeypatch.setattr(s, "_log_frame", lambda f: (gate.wait(5), real(f)))
    s.start()
    for i in range(10):
        s.submit(_frame(i))
        s.submit(StreamFrame(step=i, scalars={"train/steps_per_s": float(i)}))
    gate.set()
    s.close()
    rec = read_rrd(tmp_path / "v.rrd")
    # at most the frame taken before the gate and the newest one: never a backlog of views
    assert len(rec.encoded_images("/rig/center")) <= 2 and s.superseded >= 8
    assert 9 in rec.scalars("/eval/epe")  # the newest view was shown


def test_rate_and_cadence_bound_what_a_long_run_logs(tmp_path):
    cfg = StreamConfig(sink="save", path=str(tmp_path / "r.rrd"), rate_hz=1000.0,
                       side_every_s=3600, depth_every_s=3600)
    s = RerunStream(cfg).start()
    for i in range(5):
        s.submit(_frame(i))
        assert wait_until(lambda i=i: s.logged == i + 1)
    s.close()
    rec = read_rrd(tmp_path / "r.rrd")
    assert len(rec.encoded_images("/rig/center")) == 5
    assert len(rec.encoded_images("/rig/left")) == 1  # side views: once per side_every_s
    assert len(rec.depth_images("/world/camera/depth")) == 1  # depth + points: once per depth_every_s


_STOP_SCRIPT = """
import os, signal, sys, time
import numpy as np
from online.stream import RerunStream, StreamConfig, StreamFrame
from rig.app.signals import GracefulStop
with GracefulStop() as stop:
    s = RerunStream(StreamConfig(sink="save", path=sys.argv[1], rate_hz=0)).start()
    img = np.zeros((24, 32, 3), np.uint8)
    for i in range(50):
        s.submit(StreamFrame(step=i, images={"center": img}, scalars={"loss/total": 1.0}))
        time.sleep(0.01)
    print("ready", flush=True)
    stop.event.wait(30)
    if sys.argv[2] == "twice":
        time.sleep(30)  # the second signal exits from the handler
    s.close()
"""


@pytest.mark.parametrize("signals", [("SIGTERM",), ("SIGINT", "SIGINT")])
def test_recording_verifies_after_sigterm_and_after_a_second_sigint(tmp_path, signals):
    exe = rerun_executable()
    if exe is None:
        pytest.skip("no rerun CLI")
    path = tmp_path / "stop.rrd"
    p = subprocess.Popen([sys.executable, "-c", _STOP_SCRIPT, str(path),
                          "twice" if len(signals) == 2 else "once"],
                         stdout=subprocess.PIPE, text=True, cwd=os.getcwd())
    assert p.stdout.readline().strip() == "ready"
    for name in signals:
        p.send_signal(getattr(signal, name))
        time.sleep(0.2)
    assert p.wait(30) == (130 if len(signals) == 2 else 0)
    out = subprocess.run([exe, "rrd", "verify", str(path)], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
    assert read_rrd(path).scalars("/loss/total")


# -- the live view's frames: logged at once, drawn at the size they come in ------------------
def test_a_paced_frame_is_logged_without_waiting_for_the_rate_limit(tmp_path):
    """The live view paces itself: its frames skip the stream's rate-limit window (here a
    minute), while an unpaced view frame still waits for it."""
    path = tmp_path / "p.rrd"
    s = RerunStream(StreamConfig(sink="save", path=str(path), rate_hz=1 / 60)).start()
    t0 = time.monotonic()
    for i in range(3):
        f = _frame(i)
        f.paced = True
        s.submit(f)
        assert wait_until(lambda i=i: s.logged == i + 1)
        assert s.last_latency_s is not None
    assert time.monotonic() - t0 < 60.0  # three frames inside one window
    s.submit(_frame(3))  # not paced: held for the window
    time.sleep(0.5)
    assert s.logged == 3
    s.close()  # the last view frame goes out at close
    steps = [st for st, _ in read_rrd(path)._column("/rig/center", "EncodedImage:blob")]
    assert steps == [0, 1, 2, 3]


def test_disparity_is_drawn_at_its_size_and_depth_at_most_depth_width(tmp_path):
    """A disparity at half the images' size (values in px of the full size) is drawn as it is;
    the depth image and the pinhole are at most depth_width wide, with the focal scaled."""
    path = tmp_path / "d.rrd"
    s = RerunStream(StreamConfig(sink="save", path=str(path), rate_hz=0, depth_every_s=0,
                                 depth_width=8)).start()
    f = _frame(0, h=24, w=32, d=8.0)
    f.disparity, f.log_sigma = np.full((12, 16), 8.0, np.float32), np.zeros((12, 16), np.float32)
    s.submit(f)
    assert wait_until(lambda: s.logged == 1)
    s.close()
    rec = read_rrd(path)
    assert rec.image_sizes("/disparity") == [(12, 16, 3)]
    assert rec.image_sizes("/uncertainty") == [(12, 16, 3)]
    assert rec.image_sizes("/rig/center") == [(24, 32, 3)]
    (depth,) = rec.depth_images("/world/camera/depth")
    np.testing.assert_allclose(depth, np.full((6, 8), 100.0 * 0.04 / 8.0), rtol=1e-3)
    (res,) = [r for _, r in rec._column("/world/camera", "Pinhole:resolution") if r]
    (k,) = [m for _, m in rec._column("/world/camera", "Pinhole:image_from_camera") if m]
    assert list(res[0]) == [8.0, 6.0]
    assert k[0][0] == pytest.approx(100.0 * 8 / 32)  # focal at the depth image's width
    pts = [p for _, p in rec._column("/world/points", "Points3D:positions") if p]
    assert pts and len(pts[0]) == 2 * 2  # every 4th pixel of 8×6


def test_batching_by_sink_two_minutes_for_a_file_a_tenth_of_a_second_for_a_viewer():
    assert RerunStream(StreamConfig(sink="save"))._batcher().flush_tick.total_seconds() == 120.0
    viewer = RerunStream(StreamConfig(sink="connect"))._batcher()
    assert viewer.flush_tick.total_seconds() == pytest.approx(0.1)
    assert viewer.flush_num_bytes == 2 << 20

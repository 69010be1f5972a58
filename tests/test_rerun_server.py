"""The `--rerun serve` viewer server dies with rigd and is never a stale one reused.

``kill -9`` of ``rigd finetune --live --rerun serve`` leaves no ``rerun`` process (the kernel's
parent-death signal), and the next run starts its own server on the same ports; a server that is
not ours on the port is reported, in one line, before anything else starts.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from online.rerun_server import RerunServer, port_holders, port_open, rerun_executable
from rig.errors import DeviceError
from tests.conftest import REPO
from tests.waiting import wait_until

pytestmark = pytest.mark.skipif(rerun_executable() is None, reason="no rerun CLI installed")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ppid(pid: int) -> int | None:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return int(stat.rsplit(")", 1)[1].split()[1])


def _alive(pid: int) -> bool:
    """A process that exists and is not a zombie (an unreaped zombie holds no port)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _rerun_processes(port: int) -> list[int]:
    """Pids of `rerun --serve-web` processes started for ``port``, from /proc."""
    out = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            args = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"--serve-web" in args and str(port).encode() in args and _alive(int(pid)):
            out.append(int(pid))
    return out


def _start_rigd(tmp: Path, port: int, web: int) -> subprocess.Popen:
    rig = tmp / "rig.yaml"
    rig.write_text(
        "kind: sim\nsim: {seed: 0}\nrectify: {width: 128, height: 96}\n"
        "finetune:\n  train: {crop: [64, 128], batch: 1}\n  loop: {torch_threads: 1}\n"
        f"rerun: {{port: {port}, web_port: {web}, probe_interval_s: 0.2}}\n"
    )
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    return subprocess.Popen(
        [sys.executable, "-m", "rig.app.cli", "finetune", "--live", "--rig", str(rig),
         "--duration", "600", "--rerun", "serve", "--checkpoint-dir", str(tmp / "ck")],
        cwd=tmp, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )


def _server_of(p: subprocess.Popen, port: int) -> int:
    """The pid of rigd ``p``'s own viewer server, once it listens on ``port``."""
    def ours() -> bool:
        assert p.poll() is None, p.stderr.read()
        return any(_ppid(h) == p.pid for h in port_holders(port))
    assert wait_until(ours, timeout_s=240), "the viewer server never came up"
    (pid,) = [h for h in port_holders(port) if _ppid(h) == p.pid]
    return pid


def test_kill_9_of_rigd_takes_its_viewer_server_along_and_the_next_run_starts_its_own(tmp_path):
    port, web = _free_port(), _free_port()
    first = _start_rigd(tmp_path, port, web)
    try:
        server = _server_of(first, port)
        first.kill()  # kill -9: no handler, no close()
        first.wait(10)
        assert wait_until(lambda: not _alive(server), timeout_s=10), "the server outlived rigd"
        assert _rerun_processes(port) == []
        assert wait_until(lambda: not port_open("127.0.0.1", port), timeout_s=10)

        second = _start_rigd(tmp_path, port, web)
        try:
            assert _server_of(second, port) != server
            second.send_signal(signal.SIGTERM)
            assert second.wait(60) == 0
        finally:
            if second.poll() is None:
                second.kill()
                second.wait(10)
        assert wait_until(lambda: _rerun_processes(port) == [], timeout_s=10)
    finally:
        if first.poll() is None:
            first.kill()
            first.wait(10)


def test_a_server_already_on_the_port_is_reported_not_reused():
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(DeviceError) as e:
            RerunServer("127.0.0.1", port, _free_port()).start()
    msg = str(e.value)
    assert f"127.0.0.1:{port} is already taken by pid {os.getpid()}" in msg, msg
    assert f"kill {os.getpid()}" in msg and "rerun.port" in msg


def test_close_stops_the_server_and_frees_the_ports():
    port, web = _free_port(), _free_port()
    s = RerunServer("127.0.0.1", port, web).start()
    pid = s.proc.pid
    assert port_holders(port) == [pid]
    s.close()
    s.close()  # twice is fine
    assert not _alive(pid)
    t0 = time.monotonic()
    assert wait_until(lambda: not port_open("127.0.0.1", port), timeout_s=5), time.monotonic() - t0

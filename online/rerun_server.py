"""The ``rerun --serve-web`` child of ``--rerun serve``: started, owned and stopped by rigd.

The server is a child in the daemon's care, so it never outlives it:

- it runs in its own process group (``close()`` stops the group, children included);
- on Linux it gets a parent-death signal (``prctl(PR_SET_PDEATHSIG, SIGKILL)`` in the child
  before ``exec``): a ``kill -9`` of rigd, or the exit-now path of a second signal, takes the
  server down with it. The signal follows the *thread* that started the child, so
  :meth:`RerunServer.start` is called from the daemon's main thread;
- before it starts, the gRPC and web ports are checked: a server already listening there is
  reported in one line (which process holds which port, what to kill), never silently reused,
  and once ours is up the listening socket must belong to our child.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from rig.errors import DeviceError
from rig.exithooks import forget_exit_now, on_exit_now

log = logging.getLogger("rigd.online.rerun_server")

PR_SET_PDEATHSIG = 1
START_TIMEOUT_S = 10.0


def port_open(host: str, port: int, timeout: float = 0.2) -> bool:
    """True when a TCP connect to (host, port) succeeds within ``timeout`` s."""
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


def is_loopback(host: str) -> bool:
    return host in ("localhost", "::1") or host.startswith("127.")


def rerun_executable() -> str | None:
    """The viewer binary shipped in the rerun-sdk wheel (``rerun_cli/rerun``), else ``rerun`` on
    PATH. The PATH entry is often a wrapper that starts the binary as a child process, which a
    terminate() of the wrapper would orphan; the binary itself is stopped cleanly."""
    override = os.environ.get("RERUN_CLI_PATH")
    if override:
        return override
    try:
        import rerun_cli

        exe = Path(rerun_cli.__file__).parent / "rerun"
        if exe.is_file():
            return str(exe)
    except ImportError:
        pass
    return shutil.which("rerun")


# -- who holds a port (Linux /proc; None elsewhere or when it is not ours to see) --------------
def _listening_inodes(port: int) -> set[str]:
    inodes = set()
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(name).read_text().splitlines()[1:]
        except OSError:
            continue
        for ln in lines:
            f = ln.split()
            if len(f) > 9 and f[3] == "0A" and int(f[1].rsplit(":", 1)[1], 16) == port:
                inodes.add(f[9])
    return inodes


def port_holders(port: int) -> list[int]:
    """Pids of the processes with a socket listening on TCP ``port`` (those we may inspect)."""
    inodes = {f"socket:[{i}]" for i in _listening_inodes(port)}
    if not inodes:
        return []
    pids = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            fds = os.listdir(f"/proc/{pid}/fd")
        except OSError:
            continue
        for fd in fds:
            try:
                if os.readlink(f"/proc/{pid}/fd/{fd}") in inodes:
                    pids.append(int(pid))
                    break
            except OSError:
                continue
    return pids


def describe_pid(pid: int) -> str:
    try:
        raw = Path(f"/proc/{pid}/cmdline").read_bytes()
        cmd = " ".join(a.decode(errors="replace") for a in raw.split(b"\0") if a)
    except OSError:
        cmd = ""
    return f"pid {pid} ({cmd[:80]})" if cmd else f"pid {pid}"


def _pdeathsig_preexec():
    """A preexec_fn that asks the kernel to SIGKILL the child when its parent dies (Linux).
    libc is resolved here, before the fork: the child only makes the call."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        prctl = libc.prctl
    except (OSError, AttributeError):
        return None
    parent = os.getpid()

    def preexec() -> None:
        prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        if os.getppid() != parent:  # the parent died between fork and prctl
            os._exit(1)

    return preexec


class RerunServer:
    """``rerun --serve-web`` on ``bind``:``port`` (gRPC) and ``web_port`` (web viewer)."""

    def __init__(self, bind: str, port: int, web_port: int):
        self.bind, self.port, self.web_port = bind, port, web_port
        self.host = "127.0.0.1" if bind in ("0.0.0.0", "::", "") else bind
        self.proc: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"rerun+http://{self.host}:{self.port}/proxy"

    def check_ports_free(self) -> None:
        """One line when a port is taken: by whom and what to do (a stale server is never
        reused: it may be an older rerun, another user's, or left by a killed run)."""
        for key, port in (("rerun.port", self.port), ("rerun.web_port", self.web_port)):
            holders = port_holders(port)
            if not holders and not port_open(self.host, port):
                continue
            who = ", ".join(describe_pid(p) for p in holders) or "another process"
            kill = f"stop it (kill {' '.join(map(str, holders))})" if holders else "stop it"
            raise DeviceError(
                f"rerun serve: port {self.host}:{port} is already taken by {who}, "
                f"probably a stale viewer server from an earlier run; {kill} or set {key}"
            )

    def check(self) -> str:
        """The viewer binary, after checking that it exists and both ports are free (cheap:
        the daemon's preflight calls it before the rig and the network start)."""
        exe = rerun_executable()
        if exe is None:
            raise DeviceError(
                "rerun serve: the `rerun` command (from rerun-sdk) is not on PATH; "
                "install rerun-sdk in this environment or use --rerun save FILE.rrd"
            )
        self.check_ports_free()
        return exe

    def start(self) -> RerunServer:
        exe = self.check()
        if not is_loopback(self.bind):
            log.warning("rerun: serving on %s (not loopback) as configured", self.bind)
        cmd = [exe, "--serve-web", "--bind", self.bind, "--port", str(self.port),
               "--web-viewer-port", str(self.web_port)]
        env = dict(os.environ, RERUN_ANALYTICS="0")
        self.proc = subprocess.Popen(
            cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            env=env, start_new_session=True, preexec_fn=_pdeathsig_preexec(),
        )
        on_exit_now(self.kill)
        deadline = time.monotonic() + START_TIMEOUT_S
        while not port_open(self.host, self.port):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                code = self.proc.poll()
                self.close()
                raise DeviceError(
                    f"rerun serve: the web viewer did not start on {self.bind}:{self.port} "
                    f"(exit {code}); is the port taken? set rerun.port"
                )
            time.sleep(0.1)
        holders = port_holders(self.port)
        if holders and self.proc.pid not in holders:  # someone else won the race for the port
            self.close()
            raise DeviceError(
                f"rerun serve: port {self.host}:{self.port} is held by "
                f"{', '.join(describe_pid(p) for p in holders)}, not by our server; stop it or "
                f"set rerun.port"
            )
        return self

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def kill(self) -> None:
        """Exit-now path: SIGKILL the server's group, no waiting."""
        if self.proc is not None:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass

    def close(self) -> None:
        """SIGTERM the server's process group, SIGKILL it after 2 s. Safe to call twice."""
        forget_exit_now(self.kill)
        p, self.proc = self.proc, None
        if p is None:
            return
        for sig in (signal.SIGTERM, signal.SIGKILL):
            try:
                os.killpg(p.pid, sig)
            except (ProcessLookupError, PermissionError):
                break
            try:
                p.wait(2.0)
                break
            except subprocess.TimeoutExpired:
                continue

"""Plumbing of the fault run (benchmarks/fault_run.py): a rigd child process whose output is
read line by line on a thread (so the run waits on a line, never on a fixed sleep), the signals
it is sent (by its own PID only), and samples of its memory, threads and the disk it fills."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def child_env() -> dict[str, str]:
    """The environment of every rigd child: one thread each for OpenMP/MKL (the machine is
    shared), no Rerun analytics, the repository importable."""
    return dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", RERUN_ANALYTICS="0",
                PYTHONPATH=str(ROOT))


class Child:
    """``python -m rig.app.cli ARGS`` in its own session (process group), stdout and stderr
    merged and collected line by line by a reader thread."""

    def __init__(self, args: list[str]):
        self.args = [str(a) for a in args]
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "rig.app.cli", *self.args], cwd=str(ROOT), env=child_env(),
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
        self.pid = self.proc.pid
        self.lines: list[str] = []
        self._cv = threading.Condition()
        self._eof = False
        self._reader = threading.Thread(target=self._read, name=f"child-{self.pid}", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._cv:
                self.lines.append(line.rstrip("\n"))
                self._cv.notify_all()
        with self._cv:
            self._eof = True
            self._cv.notify_all()

    def wait_line(self, pattern: str, timeout_s: float) -> re.Match:
        """The first line (old or new) matching ``pattern``; RuntimeError when the child ends or
        ``timeout_s`` passes first (the message has the child's last lines)."""
        rx = re.compile(pattern)
        end = time.monotonic() + timeout_s
        seen = 0
        with self._cv:
            while True:
                for line in self.lines[seen:]:
                    m = rx.search(line)
                    if m:
                        return m
                seen = len(self.lines)
                left = end - time.monotonic()
                if self._eof or left <= 0:
                    why = "ended" if self._eof else f"said nothing matching within {timeout_s:g} s"
                    raise RuntimeError(f"rigd {' '.join(self.args[:1])} {why} (waiting for "
                                       f"{pattern!r}); its last lines: {self.lines[-5:]}")
                self._cv.wait(min(left, 1.0))

    def kill9(self) -> int:
        """SIGKILL this child (by its PID) and reap it; returns its exit status."""
        if self.proc.poll() is None:
            os.kill(self.pid, signal.SIGKILL)
        return self.finish(30.0)

    def finish(self, timeout_s: float) -> int:
        """Wait for the exit (and the end of its output); SIGKILL it past ``timeout_s``."""
        try:
            rc = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            os.kill(self.pid, signal.SIGKILL)
            rc = self.proc.wait()
        self._reader.join(timeout=10.0)
        return rc

    def leftovers(self) -> int:
        """Processes still in the child's process group after it exited (0: nothing left)."""
        try:
            os.killpg(self.pid, 0)
        except ProcessLookupError:
            return 0
        except PermissionError:
            return 1
        return len([p for p in _pids() if _pgid(p) == self.pid])

    def __enter__(self) -> Child:
        return self

    def __exit__(self, *exc) -> None:
        if self.proc.poll() is None:
            self.kill9()


def _pids() -> list[int]:
    return [int(d) for d in os.listdir("/proc") if d.isdigit()]


def _pgid(pid: int) -> int | None:
    try:
        return os.getpgid(pid)
    except OSError:
        return None


@dataclass
class Sample:
    """One look at a process: seconds since the first sample, resident memory (MB), threads,
    bytes under the watched folder (MB)."""

    t_s: float
    rss_mb: float
    threads: int
    disk_mb: float


def proc_usage(pid: int) -> tuple[float, int]:
    """(RSS in MB, thread count) of ``pid``: psutil when installed, else /proc/PID/status."""
    try:
        import psutil
    except ImportError:
        fields = dict(line.split(":", 1) for line in Path(f"/proc/{pid}/status").read_text().splitlines()
                      if ":" in line)
        return int(fields["VmRSS"].split()[0]) / 1024.0, int(fields["Threads"])
    p = psutil.Process(pid)
    return p.memory_info().rss / 2**20, p.num_threads()


def folder_mb(path: Path) -> float:
    """Bytes of every file at or below ``path``, in MB (files vanishing meanwhile are skipped)."""
    total = 0
    for dirpath, _, files in os.walk(path):
        for f in files:
            try:
                total += os.stat(os.path.join(dirpath, f)).st_size
            except FileNotFoundError:
                pass
    return total / 2**20


def git_state() -> dict[str, object]:
    """The commit the run measured and the source files that differed from it (uncommitted
    edits in the working tree run too), so a figure can be traced to its code."""
    def git(*args: str) -> str:
        try:
            return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True,
                                  timeout=30).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    modified = [line[3:] for line in git("status", "--porcelain").splitlines()
                if line[:2].strip() and line[3:].endswith(".py")]
    return {"commit": git("rev-parse", "HEAD"), "modified": modified}


def span(values: list[float]) -> dict[str, float]:
    """start / end / max / min of a series."""
    return {"start": values[0], "end": values[-1], "max": max(values), "min": min(values)}

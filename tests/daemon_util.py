"""Helpers for the daemon tests: a tiny sim rig file, a real sd_notify socket, a rigd process."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parent.parent


def tiny_rig(tmp_path: Path, **loop) -> Path:
    """A 64×128 sim rig with a 32×64 crop, batch 1 (≈0.15 s a step on one core); ``loop``
    replaces keys of ``finetune.loop``."""
    ft = {
        "train": {"preset": "small", "crop": [32, 64], "batch": 1, "lr": 1.0e-4},
        "loop": {"checkpoint_dir": str(tmp_path / "ck"), "checkpoint_every": 5,
                 "torch_threads": 1, **loop},
    }
    rig = {
        "kind": "sim", "name": "tiny-sim",
        # focal 100 px at 128 px width keeps disparities (≤ 8 px at 0.5 m) well inside the net's range
        "sim": {"views": ["left", "center", "right"], "baseline_m": 0.04, "focal_px": 100.0,
                "fps": 20.0, "seed": 3},
        "rectify": {"width": 128, "height": 64},
        "buffer_capacity": 12,
        "finetune": ft,
        "rerun": {"sink": "none"},
    }
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(rig))
    return path


class NotifySocket:
    """A bound AF_UNIX datagram socket standing in for systemd's $NOTIFY_SOCKET."""

    def __init__(self, tmp_path: Path):
        self.path = str(tmp_path / "notify.sock")
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.2)
        self.messages: list[dict[str, str]] = []

    def poll(self, timeout: float = 0.2) -> None:
        end = time.monotonic() + timeout
        while True:
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                data = None
            if data:
                self.messages.append(dict(line.split("=", 1) for line in data.decode().split("\n") if line))
            if time.monotonic() >= end:
                return

    def wait_for(self, pred, timeout: float = 60.0) -> dict[str, str] | None:
        """First message (old or new) with pred(msg) true, polling up to ``timeout`` s."""
        end = time.monotonic() + timeout
        seen = 0
        while time.monotonic() < end:
            for m in self.messages[seen:]:
                if pred(m):
                    return m
            seen = len(self.messages)
            self.poll(0.2)
        return None

    def keys(self) -> set[str]:
        return {k for m in self.messages for k in m}

    def close(self) -> None:
        self.sock.close()


def status_step(msg: dict[str, str]) -> int:
    """The step number of a ``STATUS=step N, …`` message (-1 for others)."""
    st = msg.get("STATUS", "")
    if st.startswith("step "):
        return int(st.split(",")[0].split()[1])
    return -1


def rigd(args: list[str], env: dict[str, str] | None = None, **kw) -> subprocess.Popen:
    """Start ``python -m rig.app.cli ARGS`` in the repo with one torch thread."""
    # RIGD_WEIGHTS_DIR: no shipped default weights, so every run starts from a fresh init at step 0
    e = dict(os.environ, OMP_NUM_THREADS="1", RERUN_ANALYTICS="0", PYTHONPATH=str(REPO),
             RIGD_WEIGHTS_DIR=str(REPO / "tests" / "no-default-weights"))
    e.update(env or {})
    return subprocess.Popen(
        [sys.executable, "-m", "rig.app.cli", *args], cwd=str(REPO), env=e,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw,
    )

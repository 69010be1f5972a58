"""Daemon lifecycle in real processes: kill -9 mid-training then restart resumes from the last
checkpoint; SIGTERM stops within the bound with the checkpoint written; a second signal exits
at once."""

from __future__ import annotations

import json
import signal
import subprocess

import pytest

from tests.daemon_util import NotifySocket, rigd, status_step, tiny_rig

STOP_BOUND_S = 10.0  # the daemon's promise (systemd TimeoutStopSec is set above it)


def _load_step(path) -> int:
    import torch

    from online.checkpoint import load_checkpoint
    from online.trainer import TrainConfig, Trainer

    torch.set_num_threads(1)
    t = Trainer(TrainConfig(preset="small", batch=1, crop=(32, 64)))
    load_checkpoint(path, t)
    return t.step_count


def _kill(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.kill()
    p.communicate()


def test_kill9_then_restart_resumes_and_sigterm_stops_cleanly(tmp_path):
    rig = tiny_rig(tmp_path, checkpoint_every=2)
    ck = tmp_path / "ck"
    notify = NotifySocket(tmp_path)
    env = {"NOTIFY_SOCKET": notify.path}
    p = rigd(["finetune", "--live", "--rig", str(rig), "--duration", "600"], env=env)
    try:
        assert notify.wait_for(lambda m: status_step(m) >= 3), "no training progress"
        assert (ck / "latest.pt").exists()
    finally:
        p.send_signal(signal.SIGKILL)  # no chance to clean up
        _kill(p)
    assert p.returncode == -signal.SIGKILL
    killed_at = _load_step(ck / "latest.pt")
    assert killed_at >= 2 and killed_at % 2 == 0  # a periodic checkpoint, complete
    # what a kill during a write leaves behind: a partial temp file, never to be trusted
    (ck / ".latest.pt.tmp-99999").write_bytes(b"PK\x03\x04 half a zip")

    notify.messages.clear()
    summary = tmp_path / "s.json"
    p = rigd(["finetune", "--live", "--rig", str(rig), "--duration", "600", "--summary-json",
              str(summary)], env=env)
    try:
        assert notify.wait_for(lambda m: "READY" in m)
        assert notify.wait_for(lambda m: status_step(m) >= killed_at + 2)
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=STOP_BOUND_S)
    finally:
        _kill(p)
    notify.poll(0.3)
    notify.close()
    assert p.returncode == 0, err[-2000:]
    assert f"resumed from {ck / 'latest.pt'} at step {killed_at}" in err
    assert "removing incomplete checkpoint" in err and not (ck / ".latest.pt.tmp-99999").exists()
    assert "SIGTERM received" in err
    s = json.loads(summary.read_text())
    assert s["start_step"] == killed_at and s["stop_reason"] == "signal"
    assert _load_step(ck / "latest.pt") == s["end_step"] >= killed_at + 2  # written at shutdown
    assert "STOPPING" in notify.keys()
    assert "stopped: signal" in out


def test_second_signal_exits_at_once(tmp_path):
    rig = tiny_rig(tmp_path)
    notify = NotifySocket(tmp_path)
    p = rigd(["finetune", "--live", "--rig", str(rig), "--duration", "600"],
             env={"NOTIFY_SOCKET": notify.path})
    try:
        assert notify.wait_for(lambda m: status_step(m) >= 1)
        p.send_signal(signal.SIGINT)
        # Python folds two pending identical signals into one: send the second once the first
        # is being handled (the daemon says STOPPING=1 as its shutdown begins).
        assert notify.wait_for(lambda m: "STOPPING" in m, timeout=STOP_BOUND_S)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=STOP_BOUND_S)
    finally:
        _kill(p)
        notify.close()
    assert p.returncode == 130, err[-2000:]
    assert "exiting now" in err


@pytest.mark.parametrize("bad", ["--steps=0", "--duration=-1"])
def test_bad_bounds_are_one_line_errors(tmp_path, bad, capsys):
    from rig.app.cli import main

    assert main(["finetune", "--live", "--rig", str(tiny_rig(tmp_path)), bad]) == 2
    err = capsys.readouterr().err
    assert err.strip().splitlines()[-1].startswith("rigd finetune: error: --")
    assert "Traceback" not in err


def test_capture_command_speaks_sd_notify(tmp_path):
    """`rigd capture` (the rigd-capture.service) runs on the same pipeline and notifies."""
    rig = tmp_path / "rig.yaml"
    rig.write_text("kind: sim\nrectify: {width: 96, height: 64}\nsim: {focal_px: 80.0, fps: 20.0}\n")
    notify = NotifySocket(tmp_path)
    p = rigd(["capture", "--rig", str(rig), "--out", str(tmp_path / "out"), "--scenes", "3",
              "--quiet"], env={"NOTIFY_SOCKET": notify.path, "WATCHDOG_USEC": "500000"})
    while p.poll() is None:
        notify.poll(0.2)
    out, err = p.communicate()
    notify.poll(0.3)
    notify.close()
    assert p.returncode == 0, err[-2000:]
    assert "captured 3 scene(s)" in out
    assert {"READY", "STATUS", "STOPPING"} <= notify.keys()
    assert len(list((tmp_path / "out").iterdir())) == 3


def test_a_natural_end_waits_for_the_end_of_run_evaluation_on_a_slow_cpu():
    """After --steps the stop bound covers the end-of-run evaluation however slow the CPU was
    at the start (a run whose start evaluation took 113 s was killed at a fixed 120 s, status
    1); after a signal it stays systemd's stop timeout."""
    from rig.app.daemon import stop_bound

    assert stop_bound(False, 10.0, 5.0) == 120.0
    assert stop_bound(False, 10.0, 113.0) >= 2 * 113.0
    assert stop_bound(False, 300.0, 5.0) == 300.0
    assert stop_bound(True, 10.0, 113.0) == 10.0

"""End to end: `rigd finetune --live` on the sim rig writes a recording whose entities and
values are what the loop computed, sends sd_notify messages, and writes a loadable checkpoint."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from tests.daemon_util import NotifySocket, rigd, status_step, tiny_rig
from tests.rrd import read_rrd

STEPS = 12


@pytest.fixture(scope="module")
def live_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("live")
    rig = tiny_rig(tmp)
    notify = NotifySocket(tmp)
    rrd, summary = tmp / "run.rrd", tmp / "summary.json"
    p = rigd(
        ["finetune", "--live", "--rig", str(rig), "--steps", str(STEPS), "--rerun", "save", str(rrd),
         "--summary-json", str(summary)],
        env={"NOTIFY_SOCKET": notify.path, "WATCHDOG_USEC": "400000"},
    )
    while p.poll() is None:
        notify.poll(0.2)
    out, err = p.communicate()
    notify.poll(0.3)
    notify.close()
    return {"rc": p.returncode, "out": out, "err": err, "rrd": rrd, "tmp": tmp,
            "summary": json.loads(summary.read_text()) if summary.exists() else None,
            "notify": notify}


def test_run_succeeds_and_reports_how_the_error_moved(live_run):
    assert live_run["rc"] == 0, live_run["err"][-2000:]
    s = live_run["summary"]
    # the run starts from the shipped default weights (online/weights/small.pt) when present
    start = s["end_step"] - s["steps_run"]
    assert s["steps_run"] == STEPS and s["skipped_steps"] == 0
    assert s["start"] is not None and s["end"] is not None and s["eval_scenes"] >= 1
    line = f"EPE {s['start']['epe']:.3f} → {s['end']['epe']:.3f} px"
    assert line in live_run["out"]
    # it says where it started: fresh weights at step 0, else the default weights' own step
    assert ("fresh initialisation" in live_run["out"]) == (start == 0)
    assert ("started from the default weights" in live_run["out"]) == (start > 0)
    assert "bytes preallocated" in live_run["err"]


def test_recording_holds_every_entity_at_the_right_size(live_run):
    rec = read_rrd(live_run["rrd"])
    expected = {
        "/rig/center", "/rig/left", "/rig/right", "/disparity", "/uncertainty", "/world/camera",
        "/world/camera/depth", "/world/points", "/loss/total", "/loss/photo", "/loss/smooth",
        "/train/steps_per_s", "/capture/fps", "/capture/skew_ms", "/drops/stream",
        "/drops/capture", "/buffer/fill", "/eval/epe", "/eval/bad2",
    }
    assert expected <= rec.entities, expected - rec.entities
    assert rec.has_blueprint
    for e in ("/rig/center", "/rig/right"):
        sizes = rec.image_sizes(e)
        assert sizes and all(sz == (64, 128, 3) for sz in sizes), (e, sizes)
    # the live view draws disparity and σ at the size it inferred them: 1/scale of the views
    # (LiveViewConfig's default scale, 2, in the tiny rig)
    from online.liveview import LiveViewConfig

    s = LiveViewConfig().scale
    for e in ("/disparity", "/uncertainty"):
        sizes = rec.image_sizes(e)
        assert sizes and all(sz == (64 // s, 128 // s, 3) for sz in sizes), (e, sizes)
    depth = rec.depth_images("/world/camera/depth")[-1]
    assert depth.shape == (64 // s, 128 // s)  # the disparity's size, the pinhole scaled with it
    known = depth[depth > 0]
    # Z = f·b/d with d in (0.5, 64·s] px of the views (the net's 64 px range at 1/s size): between
    # 100·0.04/(64·s) and 100·0.04/0.5 metres
    assert known.size > 0 and known.min() >= 4.0 / (64 * s) - 1e-6 and known.max() <= 8.0 + 1e-6


def test_logged_values_are_what_the_loop_computed(live_run):
    rec = read_rrd(live_run["rrd"])
    s = live_run["summary"]
    epe = rec.scalar_list("/eval/epe")
    bad2 = [v for _, v in rec.scalar_list("/eval/bad2")]
    assert epe and len(bad2) == len(epe) and all(math.isfinite(v) for _, v in epe)
    # the live view shows several sets per weights step: each logged (step, EPE, Bad-2) is one
    # the loop recorded (its live history), and every recorded one was logged
    computed = sorted((int(st), e, b) for st, e, b in s["live"])
    logged = sorted((int(st), e, b) for (st, e), b in zip(epe, bad2, strict=True))
    assert len(logged) == len(computed)
    for got, want in zip(logged, computed, strict=True):
        assert got == pytest.approx(want, rel=1e-6)
    losses = rec.scalars("/loss/total")
    start = s["end_step"] - STEPS  # > 0 when it started from the shipped default weights
    assert sorted(losses) == list(range(start + 1, start + STEPS + 1))
    assert losses[start + STEPS] == pytest.approx(s["last_loss"]["total"], rel=1e-6)
    fill = [v for _, v in rec.scalar_list("/buffer/fill")]
    assert fill and all(0.0 < v <= 1.0 for v in fill)


def test_sd_notify_ready_status_watchdog_stopping(live_run):
    n = live_run["notify"]
    keys = n.keys()
    assert {"READY", "STATUS", "WATCHDOG", "STOPPING"} <= keys
    order = [next(i for i, m in enumerate(n.messages) if k in m) for k in ("READY", "STOPPING")]
    assert order[0] < order[1]
    assert max(status_step(m) for m in n.messages) >= 1
    assert any("steps/s" in m.get("STATUS", "") and "fps" in m["STATUS"] for m in n.messages)


def test_checkpoint_loads_with_the_final_step(live_run):
    import torch

    from online.checkpoint import load_checkpoint
    from online.trainer import TrainConfig, Trainer

    torch.set_num_threads(1)
    ck = live_run["tmp"] / "ck"
    assert not [p for p in ck.iterdir() if ".tmp" in p.name]
    t = Trainer(TrainConfig(preset="small", batch=1, crop=(32, 64)))
    load_checkpoint(ck / "latest.pt", t)
    assert t.step_count == live_run["summary"]["end_step"]
    assert all(np.isfinite(p.detach().numpy()).all() for p in t.net.parameters())

"""`rigd finetune --data DIR`: the same daemon on recorded scenes (in-process)."""

from __future__ import annotations

import argparse
import json
import threading

import pytest

from capture.recorder import SceneWriter, find_scenes
from capture.sim import SimConfig, SimRig
from rig.app.commands import finetune as cmd
from rig.app.config import load_rig
from rig.app.daemon import Daemon, DaemonOptions
from rig.app.sdnotify import Notifier
from rig.errors import ConfigError, DataError
from tests.daemon_util import tiny_rig
from tests.waiting import HANG_S, wait_until


def _record(root, n: int, output: str = "ideal") -> None:
    rig = SimRig(SimConfig(width=128, height=64, focal_px=100.0, seed=9, relayout_every=1,
                           output=output, raw_width=128, raw_height=64))
    w = SceneWriter(root)
    for _ in range(n):
        w.write(rig.capture())


def _run_until(d: Daemon, done) -> None:
    """Run ``d`` on a thread until ``done(d)`` holds (or the hang bound), then signal it."""
    stop = threading.Event()
    status: list[int] = []
    t = threading.Thread(target=lambda: status.append(d.run(stop)), daemon=True)
    t.start()
    try:
        # the parts exist once the daemon says it runs; a failed wait must still stop it, or
        # its training thread would go on into the next test (and its monkeypatches)
        assert wait_until(lambda: d.running.is_set() and done(d) or not t.is_alive())
    finally:
        stop.set()
        t.join(HANG_S)
    assert status == [0]


def test_finetunes_on_recorded_scenes_reading_each_once(tmp_path, caplog):
    data = tmp_path / "scenes"
    _record(data, 4)
    cfg = load_rig(tiny_rig(tmp_path))
    d = Daemon(cfg, DaemonOptions(data_dir=str(data), steps=4), notifier=Notifier(None))
    with caplog.at_level("INFO", logger="rigd"):
        assert d.run(threading.Event()) == 0
    r = d.result
    assert r["steps_run"] == 4 and (tmp_path / "ck" / "latest.pt").exists()
    # each scene read, labelled and stored once, then the source stopped (it used to replay
    # the folder for as long as the run lasted, and every lap took the trainer's CPU)
    assert r["source_replayed"] == 4 and r["source_done"] == 1.0
    assert d.pipeline.finished.is_set() and d.pipeline.ended is None
    assert r["buffer_offered"] == 4 and r["buffer_accepted"] == 4 and len(d.buffer) == 4
    assert r["start"] is not None and r["end"] is not None  # recorded ground truth scores it
    assert d.buffer.views == ["left", "center", "right"] and (d.buffer.height, d.buffer.width) == (64, 128)
    # no viewer sink: no live view; the CPU by thread group, the training thread's included
    assert d.live is None and r["live_view"].startswith("off")
    assert set(r["cpu_s"]) == {"training", "capture", "labels", "live view", "other"}
    assert r["cpu_s"]["training"] > 0 and r["cpu_s"]["live view"] == 0
    assert r["steps_per_s"] > 0
    line = d._status_line()
    assert "scenes read 4/4 (source stopped)" in line and "live view off" in line
    assert "CPU " in line and "training " in line
    summary = cmd.format_summary(r)
    assert "read each of the 4 scene(s) once, then stopped the source" in summary
    assert "CPU " in summary and "training " in summary and "steps/s after the first step" in summary


def test_a_folder_larger_than_the_buffer_goes_round_paced_by_training(tmp_path):
    # with --record: a scene that comes round again is counted, never written twice
    data = tmp_path / "scenes"
    _record(data, 3)
    cfg = load_rig(tiny_rig(tmp_path, refill_every=2))
    cfg.buffer_capacity = 2
    out = tmp_path / "again"
    d = Daemon(cfg, DaemonOptions(data_dir=str(data), record_dir=str(out)),
               notifier=Notifier(None))
    _run_until(d, lambda d: d.writer.duplicates >= 1 and d.loop.stats.steps_run >= 6)
    r = d.result
    steps, read = r["steps_run"], r["source_replayed"]
    assert r["source_done"] == 0.0 and read > 3  # round the folder …
    # … one scene per refill_every steps once the buffer is full (the last may be in flight)
    assert read <= 2 + steps // 2 + 1, (read, steps)
    assert r["buffer_accepted"] == read - r["buffer_skipped_similar"]
    assert r["recorded"] == len(find_scenes(out)) <= 3
    assert "duplicate(s) of recorded scenes not written" in cmd.format_summary(r)
    assert "from a folder of 3 (larger than the buffer)" in cmd.format_summary(r)


def test_a_one_scene_folder_adapts_with_held_back_loss_and_proxies(tmp_path, caplog):
    # a folder with ONE scene waited forever at "buffer 1/64" (min_scenes 2, and the replayed
    # scene is a near-duplicate of itself)
    data = tmp_path / "one"
    _record(data, 1)
    cfg = load_rig(tiny_rig(tmp_path))
    d = Daemon(cfg, DaemonOptions(data_dir=str(data), steps=3), notifier=Notifier(None))
    with caplog.at_level("INFO", logger="rigd"):
        assert d.run(threading.Event()) == 0
    r = d.result
    assert r["steps_run"] == 3
    hb = r["heldback_loss"]
    assert set(hb) == {"before", "after"} and hb["before"] > 0
    # the end rolls back exactly when the held-back loss rose
    assert r["rolled_back_at_end"] == (hb["after"] > hb["before"])
    # the start-up line names the real source; the proxies were computed into the buffer
    assert any(f"1 recorded scene(s) in {data}" in m for m in caplog.messages)
    batch = d.buffer.recent(1)
    assert batch.proxy is not None and batch.proxy_keep.any()
    summary = cmd.format_summary(r)
    assert "held-back photometric loss" in summary


def test_raw_recordings_and_empty_folders_are_clear_errors(tmp_path):
    raw = tmp_path / "raw"
    _record(raw, 1, output="raw")
    cfg = load_rig(tiny_rig(tmp_path))
    with pytest.raises(DataError, match="expected rectified scenes, got raw frames"):
        Daemon(cfg, DaemonOptions(data_dir=str(raw), steps=1), notifier=Notifier(None))._setup()
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="no recorded scenes found"):
        Daemon(cfg, DaemonOptions(data_dir=str(tmp_path / "empty"), steps=1),
               notifier=Notifier(None))._setup()


@pytest.mark.parametrize(
    "words, sink, message",
    [
        (["save", "x.rrd"], "save", None),
        (["connect"], "connect", None),
        (["connect", "rerun+http://127.0.0.1:9999/proxy"], "connect", None),
        (["serve"], "serve", None),
        (["save"], None, "expected one FILE.rrd"),
        (["save", "x.txt"], None, "ending in .rrd"),
        (["connect", "http://x"], None, "rerun\\+http"),
        (["tv"], None, "expected save FILE.rrd, connect"),
    ],
)
def test_rerun_option_words(tmp_path, words, sink, message):
    cfg = load_rig(None)
    if message:
        with pytest.raises(ConfigError, match=message):
            cmd.stream_config(words, cfg)
    else:
        sc = cmd.stream_config(words, cfg)
        assert sc.sink == sink
        if sink == "connect" and len(words) == 2:
            assert sc.url == words[1]


def test_parser_requires_live_or_data():
    p = argparse.ArgumentParser()
    cmd.add_parser(p.add_subparsers(dest="command"))
    a = p.parse_args(["finetune", "--live", "--steps", "3", "--rerun", "save", "a.rrd"])
    assert a.live and a.steps == 3 and a.rerun == ["save", "a.rrd"] and a.func is cmd.run
    with pytest.raises(SystemExit):
        p.parse_args(["finetune", "--steps", "3"])
    with pytest.raises(SystemExit):
        p.parse_args(["finetune", "--live", "--steps", "3", "--duration", "4"])


def test_before_and_after_score_the_same_held_back_scenes_when_labels_come_late(
        tmp_path, monkeypatch, caplog):
    """A folder's second held-back scene labelled only after the first step: the start's
    held-back score saw one scene; the end scores the start weights again on both, so that
    before and after are of the same scenes (they were of one and two)."""
    import rig.app.daemon as daemon_mod
    from online.adapt import photometric_of
    from online.finetune import to_tensors
    from online.trainer import Trainer

    stepped, made = threading.Event(), []
    real_step, real_annotator = Trainer.step, daemon_mod._proxy_annotator

    def step(self, batch):  # the run ends only once the second held-back scene is stored
        out = real_step(self, batch)
        stepped.set()
        assert wait_until(lambda: made[0].buffer.held_back >= 2)
        return out

    def late_annotator(tcfg):  # scenes 7-9 are labelled after the first step
        label, calls = real_annotator(tcfg), []

        def annotate(mv):
            calls.append(1)
            if len(calls) > 6:
                assert stepped.wait(HANG_S)
            return label(mv)
        return annotate

    monkeypatch.setattr(Trainer, "step", step)
    monkeypatch.setattr(daemon_mod, "_proxy_annotator", late_annotator)
    data = tmp_path / "scenes"
    _record(data, 9)
    cfg = load_rig(tiny_rig(tmp_path))
    d = Daemon(cfg, DaemonOptions(data_dir=str(data), steps=2, holdout_every=4),
               notifier=Notifier(None))
    made.append(d)
    start = Trainer(d.cfg.finetune.train)
    with caplog.at_level("INFO", logger="rigd"):
        assert d.run(threading.Event()) == 0
    r = d.result
    assert r["buffer_held_back"] == 2 and r["heldback_scenes"] == 2
    assert "on the 2 held-back scene(s) of the end" in caplog.text
    assert "at the start, on 1:" in caplog.text
    # "before" is the start weights' score of both scenes
    start.load_state_dict(d.loop._start_state)
    hold = d.buffer.holdout()
    both = [photometric_of(start, [to_tensors(hold.select([i]))]) for i in range(hold.size)]
    assert abs(r["heldback_loss"]["before"] - sum(both) / 2) < 1e-6


def test_a_run_that_made_the_held_back_loss_worse_says_it_kept_the_start_weights(
        tmp_path, monkeypatch):
    import online.adapt
    from online.checkpoint import load_checkpoint

    real = online.adapt.photometric_of
    first_step: list[int] = []  # the step of the first scoring: the start weights

    def worse_once_trained(trainer, batches):  # the real loss, +1 for weights past the start
        first_step[:] = first_step or [trainer.step_count]
        return real(trainer, batches) + (1.0 if trainer.step_count > first_step[0] else 0.0)

    monkeypatch.setattr(online.adapt, "photometric_of", worse_once_trained)
    data = tmp_path / "scenes"
    _record(data, 2)
    cfg = load_rig(tiny_rig(tmp_path))
    d = Daemon(cfg, DaemonOptions(data_dir=str(data), steps=3), notifier=Notifier(None))
    assert d.run(threading.Event()) == 0
    r = d.result
    start = r["start_step"]
    hb = r["heldback_loss"]
    assert hb["after"] > hb["before"]
    assert r["kept_start_weights"] is True and r["adapted_step"] == start + 3
    assert r["end_step"] == start  # the start weights, in memory and in latest.pt
    ck = load_checkpoint(tmp_path / "ck" / "latest.pt", d.loop.trainer)
    assert ck["extra"]["step"] == start
    summary = cmd.format_summary(r).splitlines()
    assert summary[0].startswith(f"fine-tuned 3 step(s): step {start} → {start + 3} ")
    assert "then kept the start weights" in summary[0]
    kept = [ln for ln in summary if "kept the start weights (step" in ln]
    assert kept == [f"  kept the start weights (step {start}): the run made the held-back "
                    f"photometric loss worse, {hb['before']:.4f} → {hb['after']:.4f}; "
                    "latest.pt holds the start weights"]
    assert not any(ln.startswith("  held-back photometric loss") for ln in summary)  # one line
    json.dumps(r, default=float)  # what --summary-json writes


def test_with_a_viewer_sink_the_live_view_shows_the_stored_scenes_at_a_bounded_share(tmp_path):
    from online.stream import StreamConfig

    data = tmp_path / "scenes"
    _record(data, 3)
    cfg = load_rig(tiny_rig(tmp_path))
    rrd = tmp_path / "view" / "run.rrd"  # a new folder: made for it
    d = Daemon(cfg, DaemonOptions(data_dir=str(data), stream=StreamConfig(sink="save",
                                                                          path=str(rrd))),
               notifier=Notifier(None))
    _run_until(d, lambda d: d.live is not None and d.live.shown >= 2
               and d.loop.stats.steps_run >= 1)
    r = d.result
    assert r["source_replayed"] == 3 and r["source_done"] == 1.0  # shown again, never re-read
    assert d.live.max_share == cfg.finetune.live.data_share == 0.1
    assert r["live_view"] == "≤ 10 % of the time" and r["live_shown"] >= 2
    assert r["cpu_s"]["live view"] > 0
    assert "live view ≤ 10 % of the time" in d._status_line()
    assert rrd.is_file() and rrd.stat().st_size > 0

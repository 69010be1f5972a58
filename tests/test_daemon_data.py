"""`rigd finetune --data DIR`: the same daemon on recorded scenes (in-process)."""

from __future__ import annotations

import argparse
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


def _record(root, n: int, output: str = "ideal") -> None:
    rig = SimRig(SimConfig(width=128, height=64, focal_px=100.0, seed=9, relayout_every=1,
                           output=output, raw_width=128, raw_height=64))
    w = SceneWriter(root)
    for _ in range(n):
        w.write(rig.capture())


def test_finetunes_on_recorded_scenes(tmp_path):
    data = tmp_path / "scenes"
    _record(data, 4)
    cfg = load_rig(tiny_rig(tmp_path))
    d = Daemon(cfg, DaemonOptions(data_dir=str(data), steps=4), notifier=Notifier(None))
    assert d.run(threading.Event()) == 0
    r = d.result
    assert r["steps_run"] == 4 and (tmp_path / "ck" / "latest.pt").exists()
    assert r["source_replayed"] >= 4  # every recorded scene was read (and cycled)
    assert r["start"] is not None and r["end"] is not None  # recorded ground truth scores it
    assert d.buffer.views == ["left", "center", "right"] and (d.buffer.height, d.buffer.width) == (64, 128)


def test_recording_a_replayed_folder_writes_each_scene_once(tmp_path):
    # --data replays its folder in a loop; --record used to write every lap again
    data = tmp_path / "scenes"
    _record(data, 3)
    cfg = load_rig(tiny_rig(tmp_path))
    out = tmp_path / "again"
    d = Daemon(cfg, DaemonOptions(data_dir=str(data), steps=4, record_dir=str(out)),
               notifier=Notifier(None))
    assert d.run(threading.Event()) == 0
    r = d.result
    assert r["source_replayed"] > 3  # at least one scene came round a second time
    assert r["recorded"] == len(find_scenes(out)) <= 3
    assert r["record_duplicates"] >= 1
    assert "duplicate(s) of recorded scenes not written" in cmd.format_summary(r)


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

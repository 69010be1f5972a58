"""Scene writer/reader: round trip, both layouts, atomicity and every bad output path."""

from __future__ import annotations

import errno
import os

import cv2
import numpy as np
import pytest

from capture import recorder
from capture.recorder import (
    SceneWriter,
    decode_disparity,
    encode_disparity,
    find_scenes,
    read_scene,
)
from rig.errors import DataError
from tests.conftest import make_multiview


def test_round_trip(tmp_path, small_mv):
    w = SceneWriter(tmp_path / "out")
    path = w.write(small_mv)
    assert path.parent == tmp_path / "out" and w.written == 1
    back = read_scene(path)
    assert back.views == ["left", "center", "right"]
    for v in back.views:
        np.testing.assert_array_equal(back.images[v], small_mv.images[v])
    assert back.positions_m == small_mv.positions_m
    assert back.focal_px == 560.0 and back.rectified and back.rig_kind == "sim"
    assert back.timestamps_ns == small_mv.timestamps_ns
    # disparity quantised to 1/256 px
    assert np.abs(back.gt_disparity - small_mv.gt_disparity).max() <= 1 / 512 + 1e-6
    for v in ("left", "right"):
        np.testing.assert_array_equal(back.occlusion[v], small_mv.occlusion[v])
    assert not any(p.name.startswith(".tmp-") for p in (tmp_path / "out").iterdir())


def test_disparity_png_convention():
    d = np.array([[0.0, 1.0, 2.5, np.nan, -3.0, 300.0]], np.float32)
    raw = encode_disparity(d)
    assert raw.dtype == np.uint16
    assert raw.tolist() == [[0, 256, 640, 0, 0, 65535]]
    assert decode_disparity(raw)[0, 2] == 2.5


def test_find_scenes_both_layouts_and_ignores_tmp(tmp_path, small_mv):
    w = SceneWriter(tmp_path / "ours")
    a, b = w.write(small_mv), w.write(make_multiview(seq=1))
    paper = tmp_path / "paper" / "train" / "SyntheData" / "scene_7"
    paper.mkdir(parents=True)
    for i in range(3):
        img = np.full((8, 10, 3), 40 * i, np.uint8)
        img[0, 0] = (255, 0, 0)  # red in RGB: checks the BGR→RGB conversion
        cv2.imwrite(str(paper / f"view{i}.png"), img[..., ::-1])
    (tmp_path / "ours" / ".tmp-half").mkdir()
    (tmp_path / "ours" / ".tmp-half" / "meta.json").write_text("{}")
    scenes = find_scenes(tmp_path)
    assert scenes == sorted([a, b, paper])
    mv = read_scene(paper)
    assert mv.views == ["left", "center", "right"]
    assert mv.images["left"][0, 0].tolist() == [255, 0, 0]
    assert mv.images["right"][1, 1].tolist() == [80, 80, 80]
    assert mv.scale("left") == 1.0 and mv.gt_disparity is None
    assert find_scenes(a) == [a]


def test_reader_refuses_broken_scenes(tmp_path, small_mv):
    path = SceneWriter(tmp_path).write(small_mv)
    (path / "left.png").write_bytes(b"\x89PNG garbage")
    with pytest.raises(DataError, match="cannot be decoded"):
        read_scene(path)
    (path / "left.png").unlink()
    with pytest.raises(DataError, match="missing"):
        read_scene(path)
    (path / "meta.json").write_text("{not json")
    with pytest.raises(DataError, match="unreadable"):
        read_scene(path)
    with pytest.raises(DataError, match="not a scene folder"):
        read_scene(tmp_path / "nothing")
    with pytest.raises(DataError, match="not found"):
        find_scenes(tmp_path / "absent")


def test_out_is_a_file(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(DataError, match="is a file, not a folder"):
        SceneWriter(f)
    with pytest.raises(DataError, match="cannot create the folder"):
        SceneWriter(f / "sub")


def test_out_not_writable(tmp_path, monkeypatch):
    d = tmp_path / "ro"
    d.mkdir()
    # Tests run as root, for whom chmod does not bite: refuse through the same check instead.
    real_access = os.access
    monkeypatch.setattr(recorder.os, "access", lambda p, m: False if str(p) == str(d) else real_access(p, m))
    with pytest.raises(DataError, match="is not writable"):
        SceneWriter(d)


def test_disk_full_keeps_earlier_scenes(tmp_path, monkeypatch):
    w = SceneWriter(tmp_path)
    first = w.write(make_multiview(seq=0))
    calls = {"n": 0}
    real = recorder._write_bytes

    def full(path, data):
        calls["n"] += 1
        if calls["n"] == 3:
            raise OSError(errno.ENOSPC, "No space left on device")
        real(path, data)

    monkeypatch.setattr(recorder, "_write_bytes", full)
    with pytest.raises(DataError, match=r"disk full .* the 1 scene\(s\) written before are complete"):
        w.write(make_multiview(seq=1))
    assert find_scenes(tmp_path) == [first]
    assert list(tmp_path.glob(".tmp-*")) == []
    read_scene(first)


def test_real_tiny_tmpfs(tmp_path):
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    if os.system(f"mount -t tmpfs -o size=64k tmpfs {mnt} 2>/dev/null") != 0:
        pytest.skip("cannot mount a tmpfs here")
    try:
        w = SceneWriter(mnt)
        with pytest.raises(DataError, match="disk full"):
            for i in range(100):
                w.write(make_multiview(h=48, w=64, seed=i, seq=i))
        assert w.written >= 1
        scenes = find_scenes(mnt)
        assert len(scenes) == w.written
        for s in scenes:
            read_scene(s)
    finally:
        os.system(f"umount {mnt}")


def test_stale_tmp_swept(tmp_path):
    (tmp_path / ".tmp-old").mkdir()
    SceneWriter(tmp_path)
    assert not (tmp_path / ".tmp-old").exists()

"""Ring buffer: fixed preallocated storage, drop-oldest, near-duplicate skip, aligned crops,
held-back scenes, thread safety."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from capture.ringbuffer import RingBuffer, scene_change, thumbnail
from rig.errors import DataError
from tests.conftest import make_multiview

H, W = 24, 32


def _buf(**kw) -> RingBuffer:
    kw.setdefault("with_gt", True)
    return RingBuffer(kw.pop("capacity", 4), ("left", "center", "right"), H, W, **kw)


def test_memory_is_preallocated_and_stated():
    buf = _buf(capacity=5)
    images = 5 * 3 * H * W * 3
    gt = 5 * H * W * 4 + 5 * 3 * H * W  # float32 disparity + bool occlusion per view
    assert buf.nbytes >= images + gt
    assert buf.nbytes < images + gt + 5 * 64  # plus a few per-slot scalars, nothing per image
    assert str(buf.nbytes) in buf.describe()
    before = buf.nbytes
    for i in range(12):
        buf.push(make_multiview(H, W, seed=i, seq=i))
    assert buf.nbytes == before  # nothing grows with use


def test_drop_oldest_counts_and_keeps_newest():
    buf = _buf(capacity=3)
    for i in range(7):
        assert buf.push(make_multiview(H, W, seed=i, seq=i))
    assert len(buf) == 3 and buf.overwritten == 4
    got = buf.sample(64, (H, W), np.random.default_rng(0))
    assert set(got.seqs.tolist()) == {4, 5, 6}
    assert int(buf.newest().seqs[0]) == 6


def test_near_duplicate_scene_is_skipped_but_a_changed_one_is_kept():
    buf = _buf(capacity=4, min_change=1.0)
    a = make_multiview(H, W, seed=1, seq=0)
    assert buf.push(a)
    same = make_multiview(H, W, seed=1, seq=1)
    # sensor noise of ±1 grey level on a static scene: still "the same scene"
    rng = np.random.default_rng(3)
    same.images["center"] = np.clip(
        same.images["center"].astype(int) + rng.integers(-1, 2, (H, W, 3)), 0, 255
    ).astype(np.uint8)
    assert not buf.push(same)
    assert buf.skipped_similar == 1 and len(buf) == 1
    assert buf.push(make_multiview(H, W, seed=2, seq=2))
    assert len(buf) == 2


def test_scene_change_measure():
    img = make_multiview(H, W, seed=0).images["center"]
    t = thumbnail(img)
    assert scene_change(t, t) == 0.0
    assert scene_change(t, thumbnail(255 - img)) > 20.0


def test_sample_uses_one_crop_window_in_every_view():
    buf = _buf(capacity=4, min_change=0)
    scenes = {i: make_multiview(H, W, seed=10 + i, seq=i) for i in range(4)}
    for mv in scenes.values():
        buf.push(mv)
    b = buf.sample(16, (10, 12), np.random.default_rng(1))
    assert b.images["center"].shape == (16, 10, 12, 3)
    assert len({tuple(o) for o in b.origins}) > 1  # windows vary between samples
    for k in range(b.size):
        mv = scenes[int(b.seqs[k])]
        y, x = b.origins[k]
        for v in ("left", "center", "right"):
            np.testing.assert_array_equal(b.images[v][k], mv.images[v][y : y + 10, x : x + 12])
        np.testing.assert_array_equal(b.gt_disparity[k], mv.gt_disparity[y : y + 10, x : x + 12])
        np.testing.assert_array_equal(b.occlusion["right"][k], mv.occlusion["right"][y : y + 10, x : x + 12])
        assert b.scales["left"][k] == pytest.approx(1.0) and b.scales["center"][k] == 1.0


def test_unequal_baselines_give_scales():
    buf = _buf(capacity=2)
    mv = make_multiview(H, W, seed=0)
    mv.positions_m = {"left": -0.02, "center": 0.0, "right": 0.04}
    buf.push(mv)
    b = buf.sample(1, (H, W), np.random.default_rng(0))
    assert b.scales["left"][0] == pytest.approx(0.5) and b.scales["right"][0] == pytest.approx(1.0)


def test_held_back_scenes_are_never_sampled():
    buf = _buf(capacity=8, holdout_every=3, holdout_capacity=2, min_change=0)
    for i in range(1, 13):
        buf.push(make_multiview(H, W, seed=i, seq=i))
    hold = buf.holdout()
    assert hold is not None and set(hold.seqs.tolist()) == {9, 12}  # the newest two of 3,6,9,12
    assert buf.held_back == 4
    sampled = set(buf.sample(200, (8, 8), np.random.default_rng(0)).seqs.tolist())
    assert sampled.isdisjoint({3, 6, 9, 12}) and len(sampled) == 8


def test_recent_returns_newest_first():
    buf = _buf(capacity=4, min_change=0)
    for i in range(6):
        buf.push(make_multiview(H, W, seed=i, seq=i))
    assert buf.recent(3).seqs.tolist() == [5, 4, 3]
    assert buf.recent(10).size == 4


def test_wrong_size_or_views_is_a_clear_error():
    buf = _buf()
    with pytest.raises(DataError, match="rectify.width/height"):
        buf.push(make_multiview(H + 2, W, seed=0))
    mv = make_multiview(H, W)
    del mv.images["left"]
    with pytest.raises(DataError, match="missing \\['left'\\]"):
        buf.push(mv)


def test_empty_buffer_sample_raises_and_wait_times_out():
    buf = _buf()
    with pytest.raises(ValueError, match="empty"):
        buf.sample(1, (4, 4), np.random.default_rng(0))
    assert not buf.wait_for(1, timeout=0.05)


def test_concurrent_writer_and_readers_never_see_torn_scenes():
    """Each scene has constant images equal to its seq: a torn read would mix values."""
    buf = RingBuffer(4, ("left", "center", "right"), H, W, min_change=0)
    stop = threading.Event()
    bad: list[str] = []

    def writer():
        i = 0
        while not stop.is_set():
            mv = make_multiview(H, W, seed=0, gt=False, seq=i)
            for v in mv.images:
                mv.images[v][:] = i % 251
            buf.push(mv)
            i += 1

    def reader():
        rng = np.random.default_rng()
        while not stop.is_set():
            if not buf.wait_for(1, 0.1):
                continue
            b = buf.sample(2, (8, 8), rng)
            for k in range(b.size):
                want = int(b.seqs[k]) % 251
                if any((b.images[v][k] != want).any() for v in b.images):
                    bad.append(f"scene {b.seqs[k]}")

    threads = [threading.Thread(target=writer)] + [threading.Thread(target=reader) for _ in range(2)]
    for t in threads:
        t.start()
    assert buf.wait_for(4, timeout=5)
    while buf.accepted < 300:
        threading.Event().wait(0.01)
    stop.set()
    for t in threads:
        t.join()
    assert not bad


def test_annotate_labels_each_stored_scene_once_and_crops_them_with_the_views():
    calls = []

    def annotate(mv):
        calls.append(mv.seq)
        h, w = mv.size
        proxy = np.arange(h * w, dtype=np.float32).reshape(h, w) + 1000 * mv.seq
        return proxy, proxy % 2 == 0

    rb = RingBuffer(4, ["left", "center", "right"], 24, 32, annotate=annotate)
    a, b = make_multiview(seed=1, seq=0), make_multiview(seed=2, seq=1)
    assert rb.push(a) and rb.push(b)
    assert not rb.push(make_multiview(seed=2, seq=2))  # a near-duplicate: not labelled
    assert calls == [0, 1]
    batch = rb.sample(6, (8, 12), np.random.default_rng(0))
    for i in range(batch.size):
        y, x = batch.origins[i]
        want = np.arange(24 * 32, dtype=np.float32).reshape(24, 32)[y:y + 8, x:x + 12]
        np.testing.assert_array_equal(batch.proxy[i], want + 1000 * batch.seqs[i])
        np.testing.assert_array_equal(batch.proxy_keep[i], batch.proxy[i] % 2 == 0)
    plain = RingBuffer(4, ["left", "center", "right"], 24, 32)
    plain.push(a)
    assert plain.sample(1, (8, 8), np.random.default_rng(0)).proxy is None

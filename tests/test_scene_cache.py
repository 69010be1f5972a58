"""train_default's scenes. benchmarks/scene_cache.py: a restart reads the scenes it rendered
before, bit for bit; a code change, a half-written list (kill -9) or a full disk never serves or
loses scenes. ``--crop``: the real sets a larger stage-2 crop cannot draw from are left out."""

from __future__ import annotations

import errno

import numpy as np
import pytest

from benchmarks import scene_cache, train_default


def _same(a, b) -> None:
    assert a.name == b.name and a.scales == b.scales
    assert a.images.keys() == b.images.keys()
    for v in a.images:
        np.testing.assert_array_equal(a.images[v], b.images[v])
    for k in ("proxy", "keep", "hint", "hint_keep"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    np.testing.assert_array_equal(a.extra["gt"], b.extra["gt"])
    assert a.extra["stats"] == pytest.approx(b.extra["stats"])


class Counting:
    """``train_default.sim_scenes``' renderer, counting its calls."""

    def __init__(self, monkeypatch):
        self.calls = 0
        real = train_default._render_sim

        def render(**kw):
            self.calls += 1
            return real(**kw)

        monkeypatch.setattr(train_default, "_render_sim", render)


def test_a_restart_reads_the_rendered_scenes_back_unchanged(tmp_path, monkeypatch):
    fresh = train_default.sim_scenes(2, 160, 120, 140.0, seed=5, hard=False)
    counting = Counting(monkeypatch)
    first = train_default.sim_scenes(2, 160, 120, 140.0, seed=5, hard=False, cache=tmp_path)
    again = train_default.sim_scenes(2, 160, 120, 140.0, seed=5, hard=False, cache=tmp_path)
    assert counting.calls == 1  # the second start rendered nothing
    assert len(again) == 2 and fresh[0].extra["gt"] is not None
    for a, b, c in zip(fresh, first, again, strict=True):
        _same(a, b)
        _same(a, c)
    # other parameters are another list
    other = train_default.sim_scenes(2, 160, 120, 140.0, seed=6, hard=False, cache=tmp_path)
    assert counting.calls == 2
    assert not np.array_equal(other[0].images["center"], fresh[0].images["center"])


def test_a_code_change_misses_the_cache(tmp_path, monkeypatch):
    (tmp_path / "src").mkdir()
    mod = tmp_path / "src" / "render.py"
    mod.write_text("A = 1\n")
    monkeypatch.setattr(scene_cache, "ROOT", tmp_path)
    before = scene_cache.source_digest(["src"])
    assert scene_cache.source_digest(["src"]) == before
    mod.write_text("A = 2\n")
    assert scene_cache.source_digest(["src"]) != before
    # and the repository's own renderer is among what the trainer's digest reads
    assert any(p.startswith("capture/sim") for p in scene_cache.SOURCES)


def test_a_list_killed_while_written_is_never_read(tmp_path, monkeypatch):
    counting = Counting(monkeypatch)
    params = dict(n=1, width=160, height=120, focal=140.0, seed=5, hard=False)
    digest = scene_cache.source_digest(extra="x")
    key = scene_cache.cache_key(params, digest)
    half = tmp_path / f"{key}.tmp-99999"  # what kill -9 mid-write leaves
    half.mkdir()
    (half / "0.npz").write_bytes(b"truncated")
    scenes = scene_cache.cached_scenes(tmp_path, params, lambda: train_default._render_sim(**params),
                                       digest)
    assert counting.calls == 1 and len(scenes) == 1
    assert (tmp_path / key / "meta.json").is_file()
    _same(scene_cache.load_scenes(tmp_path / key)[0], scenes[0])


def test_a_full_disk_keeps_the_scenes_and_stores_nothing(tmp_path, monkeypatch, capsys):
    params = dict(n=1, width=160, height=120, focal=140.0, seed=5, hard=False)

    def full(*a, **kw):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(scene_cache.np, "savez", full)
    scenes = scene_cache.cached_scenes(tmp_path, params, lambda: train_default._render_sim(**params),
                                       "d")
    assert len(scenes) == 1 and scenes[0].proxy.shape == (120, 160)
    assert list(tmp_path.iterdir()) == []  # no half list left behind
    assert "scene cache: could not store" in capsys.readouterr().out


def test_the_stage2_crop_leaves_out_real_sets_smaller_than_it(tmp_path):
    import cv2

    rng = np.random.default_rng(0)
    for name, (h, w) in {"tall": (300, 640), "short": (200, 640)}.items():
        d = tmp_path / name
        d.mkdir()
        img = (rng.random((h, w + 8, 3)) * 255).astype(np.uint8)
        cv2.imwrite(str(d / "left.png"), img[:, 8:])
        cv2.imwrite(str(d / "right.png"), img[:, :-8])  # 8 px of disparity everywhere
    args = train_default.parser().parse_args(["--out", str(tmp_path / "run")])
    assert tuple(args.crop) == (160, 320)  # the shipped weights' crop
    both = train_default.real_pairs([str(tmp_path)], [640], tuple(args.crop))
    assert sorted(s.name.split("-")[2] for s in both) == ["short", "tall"]
    args = train_default.parser().parse_args(["--out", str(tmp_path / "run"), "--crop", "256", "512"])
    tall = train_default.real_pairs([str(tmp_path)], [640], tuple(args.crop))
    assert [s.name.split("-")[2] for s in tall] == ["tall"]

"""The supervised pretraining script (benchmarks/pretrain.py): scene specs, the rotating scene
pool, crops with ground truth, and a resumable run."""

from __future__ import annotations

import json
import os
import signal

import numpy as np
import pytest
import torch

from benchmarks.pretrain import (
    ScenePool,
    crop_shape,
    lr_at,
    main,
    sample_gt_batch,
    stop_on_signals,
)
from benchmarks.pretrain_scenes import (
    SIZES,
    RenderedScene,
    SceneSpec,
    draw_spec,
    ideal_spec,
    render_spec,
    sim_config,
)
from capture.sim import SimConfig
from online.checkpoint import read_checkpoint


def ramp_scene(h=48, w=80, name="s") -> RenderedScene:
    """A scene whose images and GT encode their column and row, to follow the flips."""
    ys, xs = np.mgrid[0:h, 0:w]
    img = np.stack([xs % 256, ys % 256, np.zeros_like(xs)], -1).astype(np.uint8)
    views = {"left": img.copy(), "center": img.copy(), "right": img.copy()}
    views["left"][..., 2] = 1
    views["right"][..., 2] = 2
    return RenderedScene(name, views, (1.0 + xs + 1000.0 * ys).astype(np.float32), 0.0)


def test_batch_crops_and_flips_images_and_gt_together():
    pool = [ramp_scene()]
    b = sample_gt_batch(pool, 16, (32, 48), np.random.default_rng(0))
    assert b["gt"].shape == (16, 1, 32, 48) and b["images"]["center"].shape == (16, 3, 32, 48)
    col = b["images"]["center"][:, 0] * 255  # the center view's column code
    row = b["images"]["center"][:, 1] * 255
    # the GT was cut and flipped with the center view: its code is that pixel's position
    assert torch.allclose(b["gt"][:, 0], 1.0 + col.round() + 1000.0 * row.round())
    mirrored = b["images"]["left"][:, 2, 0, 0] * 255 > 1.5  # the left slot holds the right view
    assert 0 < int(mirrored.sum()) < 16  # both mirrored and plain crops were drawn
    flipped = b["images"]["center"][:, 1, 0, 0] > b["images"]["center"][:, 1, -1, 0]
    assert 0 < int(flipped.sum()) < 16
    assert set(b["scales"]) == {"left", "right"}


def test_batch_draws_one_crop_shape_from_mixed_sizes():
    pool = [ramp_scene(48, 80, "big"), ramp_scene(24, 40, "small")]
    shapes = {tuple(sample_gt_batch(pool, 2, (32, 48), np.random.default_rng(i))["gt"].shape[-2:])
              for i in range(12)}
    assert shapes == {(32, 48), (16, 32)}
    assert crop_shape(pool[1], (32, 48)) == (16, 32)  # multiples of 16


def test_specs_stay_in_the_nets_range_and_sizes():
    rng = np.random.default_rng(0)
    specs = [draw_spec(rng, i, None) for i in range(200)]
    assert all(s.d_max < 64 and 0.5 <= s.d_min < s.d_max for s in specs)
    assert {s.width for s in specs} == {w for w, _, _ in SIZES}
    assert 0.7 < np.mean([s.style == "things" for s in specs]) < 0.95
    ideal = [draw_spec(rng, i, None, p_ideal=0.5) for i in range(200)]
    share = np.mean([s.realism == 0 and s.style == "planes" and s.n_surfaces == 6
                     and (s.width, s.focal_px, s.factors) == (640, 560.0, (1,)) for s in ideal])
    assert 0.4 < share < 0.7  # the ideal specs plus the few random ones that look alike

    # an ideal spec renders the live sim's default configuration
    c, d = sim_config(ideal_spec(5)), SimConfig()
    assert c.min_depth_m == pytest.approx(d.min_depth_m)
    assert c.max_depth_m == pytest.approx(d.max_depth_m)
    assert (c.width, c.height, c.focal_px, c.n_surfaces, c.realism, c.style) == (
        d.width, d.height, d.focal_px, d.n_surfaces, d.realism, d.style)
    small = [draw_spec(rng, i, None, max_width=320) for i in range(10)]
    assert {s.width for s in small} == {320}
    with pytest.raises(ValueError, match="max_width"):
        draw_spec(rng, 0, None, max_width=100)


def test_render_spec_gives_each_size_with_its_disparity_range():
    spec = SceneSpec(1, "things", 192, 144, (1, 2), 168.0, d_max=30.0, d_min=2.0,
                     n_surfaces=6, realism=0.5, photo_dir=None)
    full, half = render_spec(spec)
    assert full.gt.shape == (144, 192) and half.gt.shape == (72, 96)
    assert 2.0 - 1e-3 <= full.gt.min() and full.gt.max() <= 30.0 + 1e-3
    assert half.gt.max() == pytest.approx(full.gt.max() / 2, rel=0.05)
    assert full.name.endswith("/1") and half.name.endswith("/2")


def test_pool_rotates_oldest_out(monkeypatch):
    import benchmarks.pretrain as pretrain

    made = []

    def fake_render(spec):
        made.append(spec.seed)
        return [ramp_scene(name=f"{spec.seed}/1"), ramp_scene(24, 40, f"{spec.seed}/2")]

    monkeypatch.setattr(pretrain, "render_spec", fake_render)
    pool = ScenePool(size=5, workers=0, photo_dir=None, seed=0, start_step=0)
    for _ in range(4):
        pool.refill()
    assert len(pool.scenes) == 5
    assert [s.name for s in pool.scenes][0] == f"{made[1]}/2"  # the first render's left first
    assert len(set(made)) == 4
    assert min(made) >= pretrain.TRAIN_SEED_BASE > 777  # never the ideal validation's seed
    assert pool.refill(submit=False) == 0  # inline pool: nothing rendered when not asked
    other = ScenePool(size=5, workers=0, photo_dir=None, seed=0, start_step=1)
    other.refill()
    assert made[-1] not in made[:4]  # a resumed run (another start step) draws new scenes


def test_lr_schedule():
    assert lr_at(0, 100, 1e-3, 1e-5, 10) == pytest.approx(1e-4)
    assert lr_at(10, 100, 1e-3, 1e-5, 10) == pytest.approx(1e-3)
    assert lr_at(100, 100, 1e-3, 1e-5, 10) == pytest.approx(1e-5)


def test_run_resumes_from_last_checkpoint(tmp_path, monkeypatch):
    import benchmarks.pretrain as pretrain

    scene = ramp_scene(64, 96)
    scene.gt = np.full_like(scene.gt, 3.0)  # within the net's range
    monkeypatch.setattr(pretrain, "render_spec", lambda spec: [scene])
    out = tmp_path / "run"
    common = ["--out", str(out), "--workers", "0", "--val-things", "0", "--val-ideal", "0",
              "--crop", "32", "64", "--batch", "1", "--min-pool", "1", "--pool", "2",
              "--checkpoint-every", "1", "--warmup", "1", "--threads", "1"]
    assert main(common + ["--steps", "2"]) == 0
    first = read_checkpoint(out / "last.pt")
    assert first["trainer"]["step"] == 2
    assert main(common + ["--steps", "3", "--resume"]) == 0
    assert read_checkpoint(out / "last.pt")["trainer"]["step"] == 3
    steps = [json.loads(line)["step"] for line in (out / "log.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3]
    rec = json.loads((out / "log.jsonl").read_text().splitlines()[-1])
    assert rec["sup"] > 0 and "photo" in rec  # supervised and self-supervised terms
    # --eval-only logs a validation of the weights and takes no step
    assert main(common + ["--steps", "9", "--resume", "--eval-only", "--val-ideal", "1"]) == 0
    rec = json.loads((out / "log.jsonl").read_text().splitlines()[-1])
    assert rec["step"] == 3 and rec["eval_only"] and rec["val"]["ideal640"]["epe"] > 0
    assert read_checkpoint(out / "last.pt")["trainer"]["step"] == 3


def test_signal_sets_the_stop_event_and_handlers_come_back():
    before = signal.getsignal(signal.SIGTERM)
    with stop_on_signals() as stop:
        assert not stop.is_set()
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.wait(5.0)
    assert signal.getsignal(signal.SIGTERM) is before


def test_sigterm_ends_the_run_with_a_checkpoint(tmp_path, monkeypatch, capsys):
    import benchmarks.pretrain as pretrain

    scene = ramp_scene(64, 96)
    scene.gt = np.full_like(scene.gt, 3.0)
    calls = []

    def render(spec):  # the pool renders once per step: the third step's render sends TERM
        calls.append(spec.seed)
        if len(calls) == 3:
            os.kill(os.getpid(), signal.SIGTERM)
        return [scene]

    monkeypatch.setattr(pretrain, "render_spec", render)
    out = tmp_path / "run"
    assert main(["--out", str(out), "--workers", "0", "--val-things", "0", "--val-ideal", "0",
                 "--crop", "32", "64", "--batch", "1", "--min-pool", "1", "--pool", "2",
                 "--render-every", "1", "--checkpoint-every", "100", "--steps", "50"]) == 0
    step = read_checkpoint(out / "last.pt")["trainer"]["step"]
    assert 1 <= step < 50  # stopped early, and saved where it stopped
    assert f"stopped by a signal at step {step}" in capsys.readouterr().out


def test_status_summary_keeps_the_later_record_of_a_step(tmp_path):
    from benchmarks.pretrain_status import main as status_main
    from benchmarks.pretrain_status import read_log, summary

    recs = [{"step": s, "dt": 1.0, "total": 2.0, "sup": 1.0, "pool_s": 0.01} for s in (1, 2, 3)]
    recs[0]["render_s"] = 4.0
    recs.append({"step": 2, "dt": 3.0, "total": 9.0, "sup": 5.0,  # a resumed run's repeat
                 "val": {"things640": {"epe": 1.25, "bad2": 10.0}}})
    recs.insert(0, {"step": 0, "eval_only": True,  # the weights before training
                    "val": {"things640": {"epe": 2.5, "bad2": 30.0}}})
    log = tmp_path / "log.jsonl"
    log.write_text("\n".join(json.dumps(r) for r in recs) + "\n{\"step\": 4, \"dt")  # torn
    rows = read_log(log)
    assert [r["step"] for r in rows] == [0, 1, 2, 3] and rows[2]["total"] == 9.0
    text = summary(rows, window=2)
    assert "| 0 | 2.500 / 30.00 |" in text and "steps 1–3" in text
    # the loop waited (0.01 + 0 + 0.01) / 3 s of a (1 + 3 + 1) / 3 s step
    assert "renders: 1, 4.00 s each" in text and "(0.40% of the step)" in text
    assert "| 1–2 | 5.500 | 3.000 | 2.000 |" in text  # total, sup, dt of steps 1–2
    assert "| 2 | 1.250 / 10.00 |" in text
    assert status_main([str(tmp_path), "--write", "--window", "2"]) == 0
    assert (tmp_path / "STATUS.md").read_text().endswith(text)
    (tmp_path / "STATUS_NOTES.md").write_text("# notes\nkeep an eye on ideal640\n")
    assert status_main([str(tmp_path), "--write", "--window", "2"]) == 0
    status = (tmp_path / "STATUS.md").read_text()
    assert status.startswith("# notes\nkeep an eye on ideal640\n\n") and status.endswith(text)


def test_validation_sets_grow_past_the_fixed_three(monkeypatch):
    import benchmarks.pretrain as pretrain

    assert pretrain.validation_sets(None, n_things=0, n_ideal=0) == {}
    specs = []

    def fake(spec):
        specs.append(spec)
        return [ramp_scene(name=f"{spec.seed}/{k}") for k in spec.factors]

    monkeypatch.setattr(pretrain, "render_spec", fake)
    sets = pretrain.validation_sets(None, n_things=5, n_ideal=0)
    assert [len(v) for v in sets.values()] == [5, 5, 5]
    assert [s.seed for s in specs] == [pretrain.VAL_SEED_BASE + i for i in range(5)]
    assert all((s.width, s.height, s.factors) == (640, 480, (1, 2, 4)) for s in specs)
    assert all(s.style == "things" for s in specs)

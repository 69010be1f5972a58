"""The live view (online/liveview.py): inference on its own copy of the net, on its own thread,
never queued behind a training step; frames carry the grab time of the set they show."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

from capture.ringbuffer import RingBuffer
from capture.sim import SimConfig, SimRig
from online.finetune import FinetuneLoop, LoopConfig
from online.liveview import LiveView, LiveViewConfig, batch_of
from online.trainer import TrainConfig, Trainer
from rig.errors import DataError
from tests.waiting import wait_until

CROP = (32, 64)


def _trainer() -> Trainer:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    return Trainer(TrainConfig(preset="small", batch=1, crop=CROP))


class SimSets:
    """A ``newest(after_seq, timeout_s)`` stand-in for Pipeline.newest: a fresh sim set per
    call, its grab time remembered by seq."""

    def __init__(self, seed: int = 7, fail_first: int = 0):
        self.rig = SimRig(SimConfig(width=128, height=64, focal_px=100.0, seed=seed,
                                    relayout_every=2))
        self.grabs: dict[int, int] = {}
        self.images: dict[int, np.ndarray] = {}
        self.fail_first = fail_first
        self.calls = 0

    def __call__(self, after_seq=None, timeout_s=0.0, fresh=False):
        self.calls += 1
        if self.calls <= self.fail_first:
            raise DataError("scene 0: expected 64×128 rectified views, got 32×32")
        mv = self.rig.capture()
        assert after_seq is None or mv.seq > after_seq
        self.grabs[mv.seq] = max(mv.timestamps_ns.values())
        self.images[mv.seq] = mv.images["center"]
        return mv


@pytest.fixture(scope="module")
def buffer() -> RingBuffer:
    rig = SimRig(SimConfig(width=128, height=64, focal_px=100.0, seed=5, relayout_every=3))
    buf = RingBuffer(8, ("left", "center", "right"), 64, 128, with_gt=True, min_change=0)
    for _ in range(6):
        buf.push(rig.capture())
    return buf


def test_live_view_shows_newer_sets_while_a_training_step_is_blocked(tmp_path, buffer):
    trainer = _trainer()
    in_step, release = threading.Event(), threading.Event()
    real_step = trainer.step

    def blocked_step(batch):  # holds the loop's training lock until released
        in_step.set()
        assert release.wait(120), "the test never released the step"
        return real_step(batch)

    trainer.step = blocked_step
    cfg = LoopConfig(checkpoint_dir=str(tmp_path / "ck"), show_every=1, guard_every=0,
                     n_eval_scenes=1, max_steps=3)
    loop = FinetuneLoop(cfg, buffer, trainer)
    sets = SimSets()
    frames: list = []
    live = LiveView(LiveViewConfig(), sets, _trainer(), weights=loop.published_weights,
                    rate_hz=0.0, on_frame=frames.append, on_metrics=loop.record_live)
    assert live.step == 0 and live.refreshes == 1  # the loop's start weights
    loop.start()
    try:
        assert in_step.wait(120), "the first training step never started"
        live.start()
        # three sets shown while the step still holds the lock: inference did not queue
        assert wait_until(lambda: len(views(frames)) >= 3)
        assert not release.is_set() and loop.stats.steps_run == 0
        shown = views(frames)
        seqs = [live_seq(f, sets) for f in shown]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)  # always a newer set
        for f, seq in zip(shown, seqs, strict=True):
            assert f.grab_ns == sets.grabs[seq]  # the grab time of the set it shows
            assert f.step == 0 and f.paced
            # inferred at half the working size (the default scale 2), sent at that size
            assert f.disparity.shape == (32, 64) and np.isfinite(f.disparity).all()
            assert set(f.images) == {"left", "center", "right"}
        # each view frame is followed by its metrics, a scalar frame at the same capture time
        assert wait_until(lambda: any("eval/epe" in f.scalars for f in frames))
        first = next(f for f in frames if "eval/epe" in f.scalars)
        assert first.capture_time_s == frames[frames.index(first) - 1].capture_time_s
        # the metrics went back to the loop (the summary's live history)
        assert wait_until(lambda: len(loop.stats.live_history) >= 3)
        assert loop.stats.live_history[0][0] == 0 and loop.stats.live_metrics
        release.set()
        # the trainer publishes its weights after each step; the live view takes them up
        assert wait_until(lambda: live.step >= 1 and views(frames)[-1].step >= 1)
        assert loop.done.wait(120) and loop.failed is None
    finally:
        release.set()
        assert live.stop(timeout_s=60)
        loop.stop(timeout_s=60)
    assert not live.alive and live.failed is None
    assert live.shown == len(views(frames))
    assert loop.summary()["live"]


def views(frames: list) -> list:
    """The view frames among submitted frames (the rest carry the metrics)."""
    return [f for f in frames if f.images]


def live_seq(frame, sets: SimSets) -> int:
    """The seq of the set a frame shows (its center image is that set's)."""
    return next(s for s, im in sets.images.items() if np.array_equal(im, frame.images["center"]))


def test_frames_carry_scene_geometry_and_metrics_against_ground_truth():
    sets = SimSets(seed=11)
    frames: list = []
    metrics: list = []
    live = LiveView(LiveViewConfig(scale=2), sets, _trainer(), rate_hz=0.0,
                    on_frame=frames.append, on_metrics=lambda s, m: metrics.append((s, m)))
    mv = sets()
    live.show(mv)
    f, m = frames  # the view frame first, its metrics after it (off the grab → display path)
    assert f.grab_ns == max(mv.timestamps_ns.values())
    assert f.focal_px == pytest.approx(100.0) and f.baseline_m == pytest.approx(0.04)
    # inferred at half size and sent at that size, in px of the working size
    assert f.disparity.shape == f.log_sigma.shape == (32, 64)
    assert not f.scalars and not m.images and m.capture_time_s == f.capture_time_s
    assert metrics and metrics[0][1]["epe"] == m.scalars["eval/epe"]
    b = batch_of(mv)
    assert b.images["center"].shape == (1, 64, 128, 3) and b.gt_disparity.shape == (1, 64, 128)
    assert float(b.scales["right"][0]) == pytest.approx(1.0)


def test_a_set_that_does_not_fit_is_skipped_and_stop_is_clean():
    sets = SimSets(seed=3, fail_first=2)
    frames: list = []
    live = LiveView(LiveViewConfig(), sets, _trainer(), rate_hz=0.0, on_frame=frames.append).start()
    assert wait_until(lambda: len(frames) >= 1)
    assert live.rejected == 2 and live.failed is None
    assert live.stop(timeout_s=60) and not live.alive
    shown = live.shown
    assert live.shown == shown == len(views(frames))


def test_stop_returns_while_no_set_arrives():
    def never(after_seq=None, timeout_s=0.0, fresh=False):
        threading.Event().wait(timeout_s)
        return None

    live = LiveView(LiveViewConfig(), never, _trainer(), rate_hz=5.0).start()
    assert wait_until(lambda: live.alive)
    assert live.stop(timeout_s=60) and not live.alive and live.shown == 0


def test_only_the_reference_pair_is_matched_and_its_disparity_is_in_working_size_px():
    """The live view shows the center-right disparity only: it matches that pair alone (the
    left pair cost inference time and showed nowhere), and scales the disparity it inferred at
    1/scale back to px of the working size without resizing it."""
    sets = SimSets(seed=13)
    model = _trainer()
    seen: list = []
    real = model.predict

    def predict(images, guides=None, min_width=None):
        out = real(images, guides, min_width)
        seen.append((set(images), out["right"][0][0, 0].numpy().copy()))
        return out

    model.predict = predict
    frames: list = []
    live = LiveView(LiveViewConfig(scale=2), sets, model, rate_hz=0.0, on_frame=frames.append)
    live.show(sets())
    ((views_in, low),) = seen
    assert views_in == {"center", "right"}
    np.testing.assert_allclose(frames[0].disparity, low * 2, rtol=1e-6)


def test_min_width_reaches_the_net_and_the_map_keeps_the_shown_size():
    """``finetune.live.min_width``: the shown pair goes to the net with it (upsampled there,
    online/network.py), and the map comes back at the inference size, in working-size px."""
    sets = SimSets(seed=13)
    model = _trainer()
    calls: list = []
    real = model.predict

    def predict(images, guides=None, **kw):
        calls.append((tuple(images["center"].shape[-2:]), kw))
        return real(images, guides, **kw)

    model.predict = predict
    frames: list = []
    live = LiveView(LiveViewConfig(scale=2, min_width=640), sets, model, rate_hz=0.0,
                    on_frame=frames.append)
    mv = sets()
    live.show(mv)
    ((hw, kw),) = calls
    assert kw == {"min_width": 640}
    h, w = mv.images["center"].shape[:2]
    assert hw == (h // 2, w // 2) and frames[0].disparity.shape == hw
    assert np.isfinite(frames[0].disparity).all()


def test_the_sim_examples_live_scale_keeps_the_default_weights_disparity_usable():
    # at scale 4 the shipped weights were off by ~56 px on the 640×480 sim (its area-downscaled
    # texture is finer per pixel than anything they were trained on): the viewer drew noise
    from dataclasses import replace
    from pathlib import Path

    from online.checkpoint import DEFAULT_WEIGHTS, load_checkpoint
    from rig.app.config import load_rig

    cfg = load_rig(Path(__file__).resolve().parents[1] / "rig" / "examples" / "sim.yaml")
    torch.set_num_threads(1)
    model = Trainer(TrainConfig(preset="small"))
    load_checkpoint(DEFAULT_WEIGHTS, model)
    got = []
    view = LiveView(cfg.finetune.live, lambda **_: None, model,
                    on_metrics=lambda step, m: got.append(m))
    for seed in (3, 4):
        view.show(SimRig(SimConfig(width=640, height=480, focal_px=560.0, seed=seed)).capture())
    assert len(got) == 2
    full = LiveView(LiveViewConfig(scale=1), lambda **_: None, model,
                    on_metrics=lambda step, m: got.append(m))
    for seed in (3, 4):
        full.show(SimRig(SimConfig(width=640, height=480, focal_px=560.0, seed=seed)).capture())
    guided = LiveView(replace(cfg.finetune.live, guided=True), lambda **_: None, model,
                      on_metrics=lambda step, m: got.append(m))
    for seed in (3, 4):
        guided.show(SimRig(SimConfig(width=640, height=480, focal_px=560.0, seed=seed)).capture())
    live_epe, full_epe, guided_epe = (np.mean([m["epe"] for m in got[i:i + 2]]) for i in (0, 2, 4))
    # unguided at the example's scale the net is coarse (3–4 px here against 0.5 at full size:
    # it was trained on nothing as fine per pixel as the area-downscaled sim) but no longer
    # noise; guided by the proxy it is as good as at full size
    assert live_epe < 8.0, (live_epe, full_epe)
    assert guided_epe < 2.0 * full_epe + 0.5, (guided_epe, full_epe)


def _shipped_model(seen: list, key) -> Trainer:
    """The shipped weights in a trainer whose every predict call appends ``key(images,
    guides)`` to ``seen``."""
    from online.checkpoint import DEFAULT_WEIGHTS, load_checkpoint

    torch.set_num_threads(1)
    model = Trainer(TrainConfig(preset="small"))
    load_checkpoint(DEFAULT_WEIGHTS, model)
    real = model.predict

    def predict(images, guides=None, min_width=None):
        seen.append(key(images, guides))
        return real(images, guides, min_width)

    model.predict = predict
    return model


def test_a_guided_live_view_hints_the_shown_pair_from_every_view_and_is_closer_to_the_truth():
    # finetune.live.guided: the multiscopic proxy of all three views (cross-checked) as the
    # hint of the center–right pair, which alone is matched; with the shipped weights the
    # guided frames are closer to the ground truth than the unguided ones on the same sets
    seen: list = []
    model = _shipped_model(seen, lambda images, guides: (set(images),
                                                       None if guides is None else set(guides)))
    got: dict[bool, list] = {False: [], True: []}
    for guided in (False, True):
        view = LiveView(LiveViewConfig(scale=1, guided=guided), lambda **_: None, model,
                        on_metrics=lambda step, m, g=guided: got[g].append(m["epe"]))
        for seed in (3, 4):
            view.show(SimRig(SimConfig(width=640, height=480, focal_px=560.0, seed=seed)).capture())
    assert seen == [({"center", "right"}, None)] * 2 + [({"center", "right"}, {"right"})] * 2
    assert len(got[True]) == len(got[False]) == 2
    # at the sim's 640×480 the hint helps with both recent default weights (seeds 3–6: guided
    # 0.217 px against unguided 0.303 with step 11500, 0.292 with step 12500); at 320×240 it
    # does not (seeds 3–6: guided 0.267 against 0.253 and 0.243: the unguided net is as good
    # there and the small images' hint noisier), so the claim is tested at 640
    assert np.mean(got[True]) < np.mean(got[False]), got


def test_the_live_views_left_right_check_matches_the_pair_both_ways_and_fixes_occlusions():
    # finetune.live.lr_check: the unguided frames with the net's own left–right check (what
    # `rigd infer --no-guide` writes): the shown pair and its reverse are matched, and the
    # background hidden in the right view, where the net bleeds the foreground, comes out
    # closer to the truth than without the check on the same sets
    seen: list = []
    model = _shipped_model(seen, lambda images, guides: tuple(sorted(images)))
    got: dict[float, list] = {0.0: [], 2.0: []}
    for tau in got:
        view = LiveView(LiveViewConfig(scale=1, lr_check=tau), lambda **_: None, model,
                        on_metrics=lambda step, m, t=tau: got[t].append(m))
        for seed in (3, 4):
            view.show(SimRig(SimConfig(width=640, height=480, focal_px=560.0, seed=seed)).capture())
    # unchecked: center→right once a frame; checked: that, then right as the reference
    assert seen == [("center", "right")] * 2 + [("center", "right"), ("center", "left")] * 2
    occ = {t: np.mean([m["bad2_occ"] for m in ms]) for t, ms in got.items()}
    assert occ[2.0] < 0.9 * occ[0.0], occ
    assert np.mean([m["bad2"] for m in got[2.0]]) <= np.mean([m["bad2"] for m in got[0.0]])
    from rig.app.config import parse_rig
    from rig.errors import ConfigError

    assert parse_rig({"finetune": {"live": {"lr_check": 2}}}).finetune.live.lr_check == 2.0
    with pytest.raises(ConfigError, match=r"^finetune.live.lr_check: expected a number ≥ 0, got -1$"):
        parse_rig({"finetune": {"live": {"lr_check": -1}}})

"""The fine-tuning loop in-process with the real trainer: non-finite steps skipped and counted,
the collapse guard rolling back, checkpoints and resume order."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch

from capture.ringbuffer import RingBuffer
from capture.sim import SimConfig, SimRig
from online import finetune
from online.checkpoint import save_checkpoint
from online.finetune import LAST_GOOD, LATEST, FinetuneLoop, LoopConfig, resume
from online.trainer import TrainConfig, Trainer
from rig.errors import DataError

CROP = (32, 64)


@pytest.fixture(scope="module")
def buffer() -> RingBuffer:
    rig = SimRig(SimConfig(width=128, height=64, focal_px=100.0, seed=5, relayout_every=3))
    buf = RingBuffer(8, ("left", "center", "right"), 64, 128, with_gt=True, min_change=0,
                     holdout_every=2, holdout_capacity=2)
    for _ in range(10):
        buf.push(rig.capture())
    return buf


def _trainer() -> Trainer:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    return Trainer(TrainConfig(preset="small", batch=1, crop=CROP))  # the loop's batch and crop


def _loop(tmp_path, buffer, trainer, **kw) -> FinetuneLoop:
    cfg = LoopConfig(checkpoint_dir=str(tmp_path / "ck"),
                     checkpoint_every=kw.pop("checkpoint_every", 100), show_every=100,
                     guard_every=kw.pop("guard_every", 0), n_eval_scenes=2, **kw)
    return FinetuneLoop(cfg, buffer, trainer, make_reference=_trainer)


def _run(loop: FinetuneLoop) -> None:
    loop.start()
    assert loop.done.wait(120), "loop did not finish"
    assert loop.failed is None, loop.failed


def test_nan_weights_skip_steps_and_the_guard_rolls_back(tmp_path, buffer):
    trainer = _trainer()
    calls = {"n": 0}
    real_step = trainer.step

    def step(batch):
        calls["n"] += 1
        if calls["n"] == 4:  # corrupt the weights between guard checks: every step now NaNs
            with torch.no_grad():
                next(trainer.net.parameters()).fill_(float("nan"))
        return real_step(batch)

    trainer.step = step
    # guard checks after runs 3 (accepts step 3) and 6 (held-back loss NaN → roll back)
    loop = _loop(tmp_path, buffer, trainer, guard_every=3, max_steps=8)
    _run(loop)
    st = loop.stats
    assert st.skipped_steps == 3  # runs 4–6 were skipped by the trainer, counted by the loop
    assert st.rollbacks == 1
    assert all(torch.isfinite(p).all() for p in trainer.net.parameters())
    assert trainer.step_count == 3 + 2  # restored to step 3, then runs 7 and 8 applied
    assert math.isfinite(st.last_loss["total"])  # training resumed after the rollback
    assert (tmp_path / "ck" / LAST_GOOD).exists()


def test_clearly_worse_heldback_loss_rolls_back_to_the_last_good_weights(tmp_path, buffer):
    trainer = _trainer()
    loop = _loop(tmp_path, buffer, trainer, guard_every=2, max_steps=4, guard_margin=0.15)
    good = {"state": None}
    real_eval = trainer.evaluate_loss
    checks = {"n": 0}

    def evaluate_loss(batch):
        checks["n"] += 1
        if checks["n"] == 1:
            good["state"] = copy.deepcopy(trainer.net.state_dict())
            return real_eval(batch)
        return real_eval(batch) * 1.5 + 1.0  # "collapsed": 50 % worse than the last good state

    trainer.evaluate_loss = evaluate_loss
    _run(loop)
    assert loop.stats.guard_checks == 2 and loop.stats.rollbacks == 1
    assert trainer.step_count == 2  # back at the step the guard accepted
    for k, v in trainer.net.state_dict().items():
        assert torch.equal(v, good["state"][k]), k


def test_checkpoint_every_n_steps_and_at_stop(tmp_path, buffer):
    trainer = _trainer()
    loop = _loop(tmp_path, buffer, trainer, checkpoint_every=2, max_steps=3)
    _run(loop)
    assert loop.stats.checkpoints == 1  # at step 2
    assert loop.stop()
    assert loop.stats.checkpoints == 2
    t2 = _trainer()
    assert "at step 3" in resume(t2, tmp_path / "ck", None, "small")
    # the optimizer's moments came back too (Adam restarts badly from zero moments)
    a, b = trainer.optimizer.state_dict()["state"], t2.optimizer.state_dict()["state"]
    assert a and a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k]["exp_avg"], b[k]["exp_avg"]) and a[k]["step"] == b[k]["step"]
    s = loop.finish_summary()
    assert s["start"] is not None and s["end"] is not None and s["eval_scenes"] == 2
    assert all(np.isfinite(s["end"][k]) for k in ("epe", "bad2"))


def test_resume_order_and_fallbacks(tmp_path, monkeypatch):
    ck = tmp_path / "ck"
    t = _trainer()
    monkeypatch.setattr(finetune, "DEFAULT_WEIGHTS_DIR", tmp_path / "weights")
    assert "fresh initialisation" in resume(t, ck, None, "small")
    # shipped default weights are used when there is nothing else
    t.step_count = 7
    save_checkpoint(tmp_path / "weights" / "small.pt", t)
    t2 = _trainer()
    assert "default weights" in resume(t2, ck, None, "small") and t2.step_count == 7
    # --checkpoint beats default weights; a broken one is the user's error
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(DataError, match="bad.pt"):
        resume(_trainer(), ck, str(tmp_path / "bad.pt"), "small")
    # the folder's own latest.pt beats --checkpoint; a corrupt one falls back to last_good.pt
    t.step_count = 11
    save_checkpoint(ck / LAST_GOOD, t)
    (ck / LATEST).write_bytes(b"PK\x03\x04 truncated")
    t3 = _trainer()
    msg = resume(t3, ck, str(tmp_path / "bad.pt"), "small")
    assert "last_good.pt" in msg and t3.step_count == 11
    assert "--checkpoint" in msg and "not used" in msg  # and it says why the option was ignored


def test_a_stop_during_the_start_evaluation_waits_for_one_scene_only(tmp_path, buffer, monkeypatch):
    # the start-of-run evaluation at 640×480 outlasted the daemon's 10 s stop bound on a loaded
    # machine; the process then exited with the thread inside torch and aborted (SIGABRT)
    trainer = _trainer()
    loop = _loop(tmp_path, buffer, trainer, max_steps=50)
    loop.cfg.n_eval_scenes = 4
    scored = []
    real = finetune.predict_reference

    def predict_then_stop(tr, batch, device=None, guide=False):
        scored.append(batch.size)
        loop._stop.set()  # SIGTERM arrives while the first scene is being scored
        return real(tr, batch, device, guide)

    monkeypatch.setattr(finetune, "predict_reference", predict_then_stop)
    loop.start()
    assert loop.done.wait(120), "loop did not finish"
    assert loop.failed is None, loop.failed
    assert scored == [1], "the evaluation went on past the stop request"
    assert loop.start_metrics is None and loop.eval_set is None
    assert loop.summary()["eval_interrupted"]
    assert loop.stats.steps_run == 0
    assert loop.stop(timeout_s=5.0)
    assert (tmp_path / "ck" / LATEST).exists()  # the shutdown checkpoint is still written


def test_batch_select_keeps_every_field_of_the_chosen_samples(buffer):
    b = buffer.recent(4)
    one = b.select([2])
    assert one.size == 1 and one.seqs[0] == b.seqs[2]
    np.testing.assert_array_equal(one.images["left"][0], b.images["left"][2])
    np.testing.assert_array_equal(one.gt_disparity[0], b.gt_disparity[2])
    assert one.scales["right"][0] == b.scales["right"][2]


def test_lower_priority_changes_the_calling_thread_only():
    import os
    import threading

    seen = {}

    def worker():
        seen["new"] = finetune.lower_priority(5)
        seen["tid"] = threading.get_native_id()

    before = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    t = threading.Thread(target=worker)
    t.start()
    t.join(30)
    assert seen["new"] == min(19, before + 5)
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == before
    assert finetune.lower_priority(0) is None


def test_a_start_evaluation_without_valid_ground_truth_is_not_called_interrupted(
        tmp_path, buffer, monkeypatch):
    # score() is None when no scene has a valid ground-truth pixel: the summary must then say
    # "no ground truth", not "stopped before the start evaluation ended"
    loop = _loop(tmp_path, buffer, _trainer(), max_steps=1)
    monkeypatch.setattr(finetune, "score", lambda pred, batch: None)
    _run(loop)
    assert loop.start_metrics is None
    assert not loop.summary()["eval_interrupted"]

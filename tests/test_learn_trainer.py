"""Trainer and checkpoints: steps, skipped steps, state round trips, file faults, and a real
self-supervised learning run on tiny simulated scenes (no ground truth in training)."""

from __future__ import annotations

import os

import pytest
import torch

from online.checkpoint import load_checkpoint, load_network, save_checkpoint
from online.data import SceneDataset, collate
from online.metrics import disparity_metrics
from online.multiscopic import LossConfig
from online.trainer import TrainConfig, Trainer, init_distributed
from rig.errors import ConfigError, DataError

torch.set_num_threads(1)


def _batch(b=2, h=32, w=64, seed=0, d=4):
    g = torch.Generator().manual_seed(seed)
    tex = torch.rand(b, 3, h, w + 2 * d, generator=g)
    images = {"center": tex[..., d:d + w], "right": tex[..., 2 * d:2 * d + w], "left": tex[..., :w]}
    return {"images": images, "scales": {"right": torch.ones(b), "left": torch.ones(b)}}


def _trainer(**kw):
    torch.manual_seed(0)
    return Trainer(TrainConfig(max_disp=16, lr=1e-3, **kw), device="cpu")


def _params(t):
    return torch.cat([p.detach().flatten() for p in t.net.parameters()]).clone()


def test_step_updates_weights_and_reports_terms():
    t = _trainer()
    before = _params(t)
    out = t.step(_batch())
    assert set(out) >= {"total", "photo", "unc", "mutual", "smooth", "skipped"}
    assert out["skipped"] == 0.0 and t.step_count == 1
    assert not torch.equal(before, _params(t))
    assert t.device.type == "cpu" and t.model is t.net  # single process: no DDP wrapper


def test_non_finite_loss_is_skipped_without_touching_weights():
    t = _trainer()
    batch = _batch()
    batch["images"]["center"] = batch["images"]["center"].clone()
    batch["images"]["center"][0, 0, 3, 3] = float("nan")
    before = _params(t)
    out = t.step(batch)
    assert out["skipped"] == 1.0 and t.skipped_steps == 1 and t.step_count == 0
    assert torch.equal(before, _params(t))
    assert t.step(_batch())["skipped"] == 0.0  # and training goes on


def test_predict_and_evaluate_loss_do_not_train():
    t = _trainer()
    before = _params(t)
    images = {v: x[:1, :, :30, :45] for v, x in _batch()["images"].items()}  # any size
    out = t.predict(images)
    assert set(out) == {"right", "left"}
    assert out["right"][0].shape == (1, 1, 30, 45)
    loss = t.evaluate_loss(_batch())
    assert loss == pytest.approx(t.evaluate_loss(_batch()))
    assert torch.equal(before, _params(t))


def test_state_dict_round_trip():
    # fp32: bf16 autocast is not bit-reproducible between runs on oneDNN
    t = _trainer(cpu_bf16=False)
    t.step(_batch())
    t2 = _trainer(cpu_bf16=False)
    t2.load_state_dict(t.state_dict())
    assert t2.step_count == 1
    a, b = t.predict(_batch()["images"]), t2.predict(_batch()["images"])
    torch.testing.assert_close(a["right"][0], b["right"][0])
    # the optimizer moments came along: the next steps agree too
    t.step(_batch(seed=1))
    t2.step(_batch(seed=1))
    torch.testing.assert_close(_params(t), _params(t2))


def test_config_validation_and_single_process_distributed(monkeypatch):
    with pytest.raises(ConfigError, match="expected one of"):
        TrainConfig(preset="huge")
    with pytest.raises(ConfigError, match="crop"):
        TrainConfig(crop=(8, 8))
    cfg = TrainConfig.from_dict(TrainConfig(loss=LossConfig(mode="cross")).to_dict())
    assert cfg.loss.mode == "cross" and cfg.crop == (256, 512)
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    assert init_distributed() == (0, 1)
    assert not torch.distributed.is_initialized()


# -- checkpoints -------------------------------------------------------------------------------


def test_checkpoint_round_trip_is_atomic(tmp_path):
    t = _trainer()
    t.step(_batch())
    path = tmp_path / "ck" / "last.pt"
    save_checkpoint(path, t, extra={"epoch": 3})
    assert os.listdir(path.parent) == ["last.pt"]  # no temporary left over
    t2 = _trainer()
    payload = load_checkpoint(path, t2)
    assert payload["extra"] == {"epoch": 3} and payload["preset"] == "small"
    assert t2.step_count == 1
    torch.testing.assert_close(_params(t), _params(t2))
    net = load_network(path)
    assert net.preset.max_disp == 16 and not net.training


def test_failed_save_keeps_the_old_checkpoint(tmp_path, monkeypatch):
    t = _trainer()
    path = tmp_path / "last.pt"
    save_checkpoint(path, t)
    good = path.read_bytes()

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", boom)
    with pytest.raises(OSError):
        save_checkpoint(path, t)
    assert path.read_bytes() == good and os.listdir(tmp_path) == ["last.pt"]


def test_bad_checkpoints_raise_one_line_data_errors(tmp_path):
    t = _trainer()
    path = tmp_path / "last.pt"
    save_checkpoint(path, t)
    data = path.read_bytes()
    trunc = tmp_path / "trunc.pt"
    trunc.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError, match="truncated or corrupt") as e:
        load_checkpoint(trunc, _trainer())
    assert "\n" not in str(e.value)
    with pytest.raises(DataError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")
    with pytest.raises(DataError, match="is a folder"):
        load_checkpoint(tmp_path)
    other = tmp_path / "other.pt"
    torch.save({"state_dict": {}}, other)
    with pytest.raises(DataError, match="not a rigd checkpoint"):
        load_checkpoint(other)
    with pytest.raises(DataError, match="expected network preset 'paper', found 'small'"):
        load_checkpoint(path, preset="paper")


def test_a_checkpoint_of_another_small_architecture_names_the_change_and_carries_over(tmp_path):
    # a checkpoint written by a small preset of another architecture (here: a slimmer
    # full-resolution stage, 8 channels) is refused with the fields that differ and the
    # command that carries the fitting tensors over; that command's output loads
    from dataclasses import asdict, replace

    from benchmarks.change_max_disp import change_max_disp
    from online.network import MultiscopicNet, get_preset

    old = replace(get_preset("small"), max_disp=16, refine=(24, 8))
    torch.manual_seed(0)
    t_old = Trainer(TrainConfig(max_disp=16), net=MultiscopicNet(old), device="cpu")
    path = tmp_path / "old.pt"
    save_checkpoint(path, t_old)
    payload = torch.load(path, weights_only=True)
    payload["preset_fields"] = asdict(old)  # as the older rigd wrote it
    torch.save(payload, path)
    with pytest.raises(DataError, match=r"another architecture: refine \(24, 8\)") as e:
        load_checkpoint(path, _trainer())
    assert "change_max_disp" in str(e.value) and "\n" not in str(e.value)
    new = tmp_path / "new.pt"
    dropped = change_max_disp(path, new, 16)
    # the full-resolution stage and the guided stage (as wide as it) are the ones that differ
    assert dropped and all(k.startswith(("refinement.stages.1.", "guide_stage.")) for k in dropped)
    t = _trainer()
    load_checkpoint(new, t)
    kept = t_old.net.state_dict()["refinement.stages.0.stem.weight"]
    torch.testing.assert_close(t.net.state_dict()["refinement.stages.0.stem.weight"], kept)


# -- the real thing ----------------------------------------------------------------------------


def test_self_supervised_steps_lower_loss_and_epe_on_sim_scenes():
    sim = pytest.importorskip("capture.sim")
    # one thread: with the CPU shared, two OpenMP threads spin-wait each other to a crawl
    torch.manual_seed(0)
    scenes = [sim.SimRig(sim.SimConfig(width=96, height=48, focal_px=84.0, seed=s,
                                       supersample=1)).render() for s in range(4)]
    batch = collate([SceneDataset(scenes=scenes)[i] for i in range(4)])
    gt = batch.pop("disparity")  # ground truth only for the score, never for training
    batch.pop("occlusion", None)
    t = Trainer(TrainConfig(max_disp=16, lr=1e-3), device="cpu")

    def epe():
        d = t.predict(batch["images"])["right"][0]
        return sum(disparity_metrics(d[i, 0], gt[i, 0])["epe"] for i in range(4)) / 4

    epe0, loss0 = epe(), t.evaluate_loss(batch)
    for _ in range(30):
        t.step(batch)
    epe1, loss1 = epe(), t.evaluate_loss(batch)
    assert loss1 < 0.8 * loss0, (loss0, loss1)
    assert epe1 < 0.7 * epe0, (epe0, epe1)
    # and it matches for real: a flat map (the failure mode at full resolution) scores the
    # constant-median guess, which the trained net must clearly beat
    flat = sum(float((gt[i] - gt[i].median()).abs().mean()) for i in range(4)) / 4
    assert epe1 < 0.7 * flat, (epe1, flat)


def test_loading_a_checkpoint_keeps_this_runs_learning_rate():
    a = Trainer(TrainConfig(lr=1e-3), device="cpu")
    b = Trainer(TrainConfig(lr=1e-4, betas=(0.8, 0.99)), device="cpu")
    b.load_state_dict(a.state_dict())
    assert [g["lr"] for g in b.optimizer.param_groups] == [1e-4] * len(b.optimizer.param_groups)
    assert all(g["betas"] == (0.8, 0.99) for g in b.optimizer.param_groups)


def test_freeze_bn_fine_tunes_weights_but_keeps_batchnorm_statistics():
    torch.manual_seed(0)
    images = {v: torch.rand(1, 3, 32, 64) for v in ("left", "center", "right")}
    batch = {"images": images, "scales": {"left": torch.ones(1), "right": torch.ones(1)}}
    t = Trainer(TrainConfig(max_disp=16, lr=1e-3, freeze_bn=True, crop=(32, 64)), device="cpu")
    bn = next(m for m in t.net.modules() if isinstance(m, torch.nn.BatchNorm2d))
    conv = next(m for m in t.net.modules() if isinstance(m, torch.nn.Conv2d))
    mean0, w0 = bn.running_mean.clone(), conv.weight.detach().clone()
    t.step(batch)
    assert torch.equal(bn.running_mean, mean0)  # statistics untouched
    assert not torch.equal(conv.weight, w0)  # but the weights learn
    t2 = Trainer(TrainConfig(max_disp=16, lr=1e-3, crop=(32, 64)), device="cpu")
    bn2 = next(m for m in t2.net.modules() if isinstance(m, torch.nn.BatchNorm2d))
    m2 = bn2.running_mean.clone()
    t2.step(batch)
    assert not torch.equal(bn2.running_mean, m2)  # default training does update them

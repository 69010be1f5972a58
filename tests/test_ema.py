"""Weight averages (online/ema.py): the EMA along a run and the mean of saved checkpoints, the
weights-only files they are written to, and train_default's EMA across a resume."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from benchmarks.average_weights import average_checkpoints
from benchmarks.change_max_disp import change_max_disp
from benchmarks.train_default import save_run, start_ema
from online.checkpoint import load_checkpoint, load_network, save_checkpoint
from online.ema import WeightEma, average_states
from online.trainer import TrainConfig, Trainer
from rig.errors import DataError


def _trainer(seed: int = 0) -> Trainer:
    torch.manual_seed(seed)
    return Trainer(TrainConfig(max_disp=16, lr=1e-3), device="cpu")


def test_the_ema_follows_its_recurrence_and_copies_counters():
    net = nn.Sequential(nn.Linear(3, 2), nn.BatchNorm1d(2))
    ema = WeightEma(net, 0.9)
    w0 = net[0].weight.detach().clone()
    seen = []
    for k in range(5):
        with torch.no_grad():
            net[0].weight.add_(float(k + 1))
        net.train()(torch.randn(4, 3))  # BatchNorm updates its running stats and counter
        seen.append(net[0].weight.detach().clone())
        ema.update(net)
    want = w0
    for w in seen:
        want = 0.9 * want + 0.1 * w
    torch.testing.assert_close(ema.shadow["0.weight"], want)
    assert ema.updates == 5
    # the step counter is a count, not an average
    assert int(ema.shadow["1.num_batches_tracked"]) == 5
    assert not torch.equal(ema.shadow["1.running_mean"], net[1].running_mean)  # averaged
    with pytest.raises(ValueError, match=r"EMA decay 1.0: give a number in \[0, 1\)"):
        WeightEma(net, 1.0)


def test_the_ema_of_noisy_sgd_lands_nearer_the_optimum_than_its_last_iterate():
    # least squares with a known answer, minibatch SGD at a constant rate: the iterates
    # wander around the optimum; their average sits nearer it (what the EMA is kept for)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(4096, 8, generator=g)
    w_true = torch.randn(8, 1, generator=g)
    y = x @ w_true + 0.5 * torch.randn(4096, 1, generator=g)
    w_best = torch.linalg.lstsq(x, y).solution
    torch.manual_seed(0)
    net = nn.Linear(8, 1, bias=False)
    opt = torch.optim.SGD(net.parameters(), lr=0.05)
    ema = WeightEma(net, 0.98)
    last, averaged = [], []
    for k in range(600):
        i = torch.randint(0, 4096, (8,), generator=g)
        opt.zero_grad()
        ((net(x[i]) - y[i]) ** 2).mean().backward()
        opt.step()
        ema.update(net)
        if k >= 300:  # past the EMA's start-up (its horizon is 50 steps)
            last.append(float((net.weight.detach().T - w_best).norm()))
            averaged.append(float((ema.shadow["weight"].T - w_best).norm()))
    # mean distance to the optimum over the last 300 steps (seeds 0-4 give 0.36-0.49)
    assert sum(averaged) < 0.65 * sum(last), (sum(averaged), sum(last))


def test_average_states_is_the_mean_and_refuses_other_networks():
    a = {"w": torch.tensor([1.0, 2.0]), "n": torch.tensor(3)}
    b = {"w": torch.tensor([3.0, 6.0]), "n": torch.tensor(7)}
    out = average_states([a, b])
    torch.testing.assert_close(out["w"], torch.tensor([2.0, 4.0]))
    assert int(out["n"]) == 7
    with pytest.raises(ValueError, match="other tensors"):
        average_states([a, {"w": a["w"]}])
    with pytest.raises(ValueError, match="shape"):
        average_states([a, {"w": torch.zeros(3), "n": a["n"]}])


def test_averaged_checkpoints_load_as_the_mean_without_an_optimizer(tmp_path):
    paths = []
    for seed in (1, 2, 3):
        t = _trainer(seed)
        t.step_count = 100 * seed
        paths.append(tmp_path / f"step_{seed}.pt")
        save_checkpoint(paths[-1], t)
    extra = average_checkpoints(tmp_path / "avg.pt", paths)
    assert [e["step"] for e in extra["averaged"]] == [100, 200, 300]
    payload = torch.load(tmp_path / "avg.pt", weights_only=True)
    assert "optimizer" not in payload["trainer"] and payload["trainer"]["step"] == 300
    states = [torch.load(p, weights_only=True)["trainer"]["model"] for p in paths]
    name = "refinement.stages.0.stem.weight"
    net = load_network(tmp_path / "avg.pt")
    torch.testing.assert_close(net.state_dict()[name], sum(s[name] for s in states) / 3)
    # a trainer loads it and keeps its own (fresh) optimizer
    t = _trainer()
    load_checkpoint(tmp_path / "avg.pt", t)
    assert t.step_count == 300
    with pytest.raises(ValueError, match="at least two"):
        average_checkpoints(tmp_path / "one.pt", paths[:1])


def test_change_max_disp_without_optimizer_writes_one_atomic_weights_only_file(tmp_path):
    t = _trainer()
    save_checkpoint(tmp_path / "a.pt", t)
    change_max_disp(tmp_path / "a.pt", tmp_path / "b.pt", 16, optimizer=False)
    payload = torch.load(tmp_path / "b.pt", weights_only=True)
    assert "optimizer" not in payload["trainer"]
    assert payload["extra"]["note"].startswith("no optimizer state")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.pt", "b.pt"]  # no temporary left
    assert "optimizer" in torch.load(tmp_path / "a.pt", weights_only=True)["trainer"]


def _steps(t: Trainer, ema: WeightEma, n: int, seed: int) -> None:
    """n fake optimizer steps: the weights move deterministically (the EMA is what is tested)."""
    g = torch.Generator().manual_seed(seed)
    for _ in range(n):
        with torch.no_grad():
            for p in t.net.parameters():
                p.add_(0.01 * torch.randn(p.shape, generator=g))
        t.step_count += 1
        ema.update(t.net)


def test_train_default_resumes_its_ema_where_it_was_saved(tmp_path):
    out = tmp_path / "run"
    name = "refinement.stages.0.stem.weight"
    # uninterrupted: 6 steps
    ref = _trainer()
    ema_ref = start_ema(ref, out / "ref", 0.9, resume=False)
    _steps(ref, ema_ref, 3, seed=1)
    _steps(ref, ema_ref, 3, seed=2)
    # interrupted after 3 steps, resumed from the files
    t = _trainer()
    start = t.net.state_dict()[name].clone()
    ema = start_ema(t, out, 0.9, resume=False)
    torch.testing.assert_close(ema.shadow[name], start)  # begins at the --init weights
    _steps(t, ema, 3, seed=1)
    save_run(out, t, ema)
    assert {p.name for p in out.iterdir()} == {"last.pt", "ema_last.pt"}
    t2 = _trainer(seed=9)
    load_checkpoint(out / "last.pt", t2)
    ema2 = start_ema(t2, out, 0.9, resume=True)
    assert ema2.updates == 3
    _steps(t2, ema2, 3, seed=2)
    torch.testing.assert_close(ema2.shadow[name], ema_ref.shadow[name])
    # the averaged file is a network of its own, not the raw weights
    save_run(out, t2, ema2, "step_6.pt")
    assert not torch.equal(load_network(out / "ema_step_6.pt").state_dict()[name],
                           t2.net.state_dict()[name])
    # an EMA from another step than last.pt is refused by name, with what to do
    t2.step_count += 25
    with pytest.raises(DataError, match=r"ema_last.pt: EMA at step 3 but last.pt at 31: move"):
        start_ema(t2, out, 0.9, resume=True)

"""The CPU bf16 numerics guard (online/numerics.py) and the trainer's precision path.

Run here at the machine's own ISA, and again under every CPU class oneDNN can emulate
(``test_under_cpu_class``: the same tests in a child with ``ONEDNN_MAX_CPU_ISA`` capped, and with
``ATEN_CPU_CAPABILITY=avx2``) — oneDNN's AVX-512 bf16 kernels gave garbage gradients for a
dilated convolution on NHWC input that AMX and AVX2 compute right, so a test at one ISA
proves nothing about another."""

from __future__ import annotations

import logging
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from online import numerics
from online import trainer as trainer_mod
from online.network import get_preset
from online.refine import _DilatedBlock
from online.trainer import TrainConfig, Trainer
from rig.errors import ConfigError
from tests.daemon_util import REPO

CROP = (32, 64)
# (variable, value) of each CPU class the suite is run under; None = this machine's own
CPU_CLASSES = [("ONEDNN_MAX_CPU_ISA", "AVX2"), ("ONEDNN_MAX_CPU_ISA", "AVX512_CORE"),
               ("ONEDNN_MAX_CPU_ISA", "AVX512_CORE_BF16"), ("ATEN_CPU_CAPABILITY", "avx2")]


@pytest.fixture(autouse=True)
def _own_cache(tmp_path, monkeypatch):
    """Each test decides afresh (its own cache folder, no plan remembered in-process)."""
    monkeypatch.setenv("RIGD_CACHE", str(tmp_path / "cache"))
    numerics.clear_cache()
    monkeypatch.setattr(trainer_mod, "_announced", [])
    torch.set_num_threads(1)
    yield
    numerics.clear_cache()


def _batch(seed: int = 0) -> dict:
    """A 32×64 triplet 3 px apart (center → right −3, → left +3), batch 2."""
    im = numerics.check_images((CROP[0], CROP[1]))
    g = torch.Generator().manual_seed(seed)
    jitter = 0.02 * torch.rand(2, 1, 1, 1, generator=g)
    return {"images": {v: (t.expand(2, -1, -1, -1) + jitter).clamp(0, 1) for v, t in im.items()},
            "scales": {"right": torch.ones(2), "left": torch.ones(2)}}


def _trainer(cpu_bf16) -> Trainer:
    torch.manual_seed(0)
    t = Trainer(TrainConfig(batch=2, crop=CROP, cpu_bf16=cpu_bf16), device="cpu")
    numerics_net = numerics.check_net(t.net.preset)  # the shipped weights: a trained net
    t.net.load_state_dict(numerics_net.state_dict())
    return t


def test_the_dilated_blocks_nchw_path_is_the_same_function():
    """The workaround changes the layout, not the maths: output and gradients agree with the
    channels_last path in float32, and its bf16 weight gradient agrees with float32's."""
    torch.manual_seed(0)
    block = _DilatedBlock(24, 4)
    x = torch.randn(2, 24, 16, 32).contiguous(memory_format=torch.channels_last)
    outs, grads = [], []
    for nchw in (False, True):
        block.nchw = nchw
        block.zero_grad()
        y = block(x.clone())
        y.square().mean().backward()
        outs.append(y.detach())
        grads.append(block.a.weight.grad.clone())
    torch.testing.assert_close(outs[1], outs[0], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(grads[1], grads[0], rtol=1e-4, atol=1e-6)
    block.nchw = True
    block.zero_grad()
    with torch.autocast("cpu", torch.bfloat16):
        y = block(x.clone())
    y.float().square().mean().backward()
    g = block.a.weight.grad
    assert torch.isfinite(g).all()
    assert float((g - grads[0]).norm() / grads[0].norm()) < 0.05


def test_the_plan_trains_right_on_this_cpu():
    """Whatever the guard chose here, a step on it is finite and its gradient is close to the
    float32 step's from the same weights; where it kept bf16 the check's own figures hold."""
    plan = numerics.cpu_bf16_plan("small")
    assert plan.reason
    if plan.bf16:
        assert plan.worst_rel <= numerics.GRAD_TOL_PARAM
        assert plan.disp_err_px <= numerics.DISP_TOL_PX
        assert numerics.native_bf16()
        assert plan.bf16_s <= numerics.SPEED_BAR * plan.fp32_s
    grads = {}
    for mode in ("auto", False):
        t = _trainer(mode)
        t.optimizer.step = lambda: None  # keep the weights: compare the gradients themselves
        out = t.step(_batch())
        assert out["skipped"] == 0.0, f"{mode}: step skipped ({t.precision})"
        grads[mode] = torch.cat([p.grad.flatten() for p in t.net.parameters()
                                 if p.grad is not None])
        assert torch.isfinite(grads[mode]).all()
    if plan.bf16:
        rel = float((grads["auto"] - grads[False]).norm() / grads[False].norm())
        assert rel < numerics.GRAD_TOL, f"bf16 step off float32's by {rel:.3f}"
    else:
        torch.testing.assert_close(grads["auto"], grads[False])


def test_a_failing_bf16_check_trains_in_float32_with_one_log_line(monkeypatch, caplog):
    """The real check with its bar forced below bf16's rounding: the trainer runs float32 and
    says so once, naming the setting that forces either path."""
    monkeypatch.setattr(numerics, "GRAD_TOL", 1e-9)
    monkeypatch.setattr(numerics, "native_bf16", lambda: True)
    with caplog.at_level(logging.INFO, logger="rigd.online"):
        a, b = _trainer("auto"), _trainer("auto")
        assert a.precision == "fp32" and b.precision == "fp32"
        assert a.step(_batch())["skipped"] == 0.0
    lines = [r for r in caplog.records if "CPU bf16 off" in r.getMessage()]
    assert len(lines) == 1, [r.getMessage() for r in caplog.records]
    assert "train.cpu_bf16" in lines[0].getMessage() and "disagrees" in lines[0].getMessage()
    assert not a.bf16_plan.bf16
    assert not any(m.nchw for m in a.net.modules() if isinstance(m, _DilatedBlock))


def test_the_layout_workaround_follows_the_probe_on_the_bf16_path_only(monkeypatch):
    """A probe that finds the kernel broken sets the dilated blocks to NCHW for bf16, and
    leaves float32's (right) NHWC path alone."""
    monkeypatch.setattr(numerics, "dilated_nhwc_bf16_ok", lambda: False)
    forced = _trainer(True)
    assert forced.precision == "bf16"
    blocks = [m for m in forced.net.modules() if isinstance(m, _DilatedBlock)]
    dilated = [m for m in blocks if m.a.dilation[0] > 1]
    assert dilated and all(m.nchw for m in dilated)
    assert not any(m.nchw for m in blocks if m.a.dilation[0] == 1)
    assert forced.step(_batch())["skipped"] == 0.0


def test_bf16_that_is_right_but_slower_trains_in_float32(monkeypatch):
    """The correctness check passes, the timing says bf16 does not pay: float32."""
    monkeypatch.setattr(numerics, "native_bf16", lambda: True)
    monkeypatch.setattr(numerics, "time_steps", lambda net, images: (0.30, 0.31))
    plan = numerics.cpu_bf16_plan("small")
    if plan.worst_rel > numerics.GRAD_TOL_PARAM:  # bf16 wrong on this CPU: nothing to time
        pytest.skip(plan.reason)
    assert not plan.bf16 and "does not pay" in plan.reason
    assert (plan.bf16_s, plan.fp32_s) == (0.30, 0.31)
    assert _trainer("auto").precision == "fp32"


def test_forced_bf16_skips_the_check_and_false_never_runs_it(monkeypatch):
    calls = []
    real = numerics.check_bf16_step
    monkeypatch.setattr(numerics, "check_bf16_step", lambda *a, **k: calls.append(1) or real(*a, **k))
    assert _trainer(True).precision == "bf16"
    assert _trainer(False).precision == "fp32"
    assert calls == []


def test_the_plan_is_cached_per_machine(tmp_path, monkeypatch):
    """The second decision reads the first's file (no check run); another ISA cap is another
    machine class, another key."""
    first = numerics.cpu_bf16_plan("small")
    files = list((tmp_path / "cache").glob("numerics-*.json"))
    assert len(files) == 1 and not first.cached
    numerics.clear_cache()
    monkeypatch.setattr(numerics, "check_bf16_step", lambda *a, **k: pytest.fail("re-checked"))
    monkeypatch.setattr(numerics, "dilated_nhwc_bf16_ok", lambda: pytest.fail("re-probed"))
    again = numerics.cpu_bf16_plan("small")
    assert again.cached and again.bf16 == first.bf16 and again.reason == first.reason
    key = numerics.cache_key(get_preset("small"))
    other = "AVX512_CORE" if os.environ.get("ONEDNN_MAX_CPU_ISA") == "AVX2" else "AVX2"
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", other)
    assert numerics.cache_key(get_preset("small")) != key


def test_a_run_of_non_finite_steps_falls_back_to_float32_once(caplog):
    t = _trainer(True)
    assert t.precision == "bf16"
    bad = _batch()
    bad["images"]["center"] = bad["images"]["center"] * float("nan")
    with caplog.at_level(logging.WARNING, logger="rigd.online.trainer"):
        for _ in range(trainer_mod.BF16_FALLBACK_AFTER + 2):
            assert t.step(bad)["skipped"] == 1.0
    assert t.precision == "fp32"
    lines = [r for r in caplog.records if "non-finite steps in a row" in r.getMessage()]
    assert len(lines) == 1
    assert t.step(_batch())["skipped"] == 0.0


def test_cpu_bf16_setting_takes_true_false_auto():
    assert TrainConfig(cpu_bf16="true").cpu_bf16 is True
    assert TrainConfig(cpu_bf16="FALSE").cpu_bf16 is False
    assert TrainConfig().cpu_bf16 == "auto"
    with pytest.raises(ConfigError, match="cpu_bf16: expected true, false or auto"):
        TrainConfig(cpu_bf16="maybe")


def test_check_input_is_a_real_match():
    """The check's triplet is the scene it claims: the right view is the center shifted by
    CHECK_SHIFT_PX (so the net has a disparity to find, not noise)."""
    im = numerics.check_images((48, 96))
    d = numerics.CHECK_SHIFT_PX
    c, r, left = (im[v][0].numpy() for v in ("center", "right", "left"))
    np.testing.assert_allclose(c[:, :, d:], r[:, :, :-d])
    np.testing.assert_allclose(c[:, :, :-d], left[:, :, d:])


def test_readme_demo_first_steps_train(tmp_path):
    """The README's main job, shrunk (the tiny sim rig), trains its first steps without a
    skipped step or a crash, on whatever path the guard picks here."""
    from tests.daemon_util import tiny_rig

    rig = tiny_rig(tmp_path)
    res = subprocess.run([sys.executable, "-m", "rig.app.cli", "finetune", "--live", "--rig",
                          str(rig), "--steps", "3", "--rerun", "none"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=600, env=os.environ.copy())
    assert res.returncode == 0, res.stderr[-2000:]
    assert "(0 skipped" in res.stdout + res.stderr, (res.stdout + res.stderr)[-2000:]


@pytest.mark.slow
@pytest.mark.parametrize("var,value", CPU_CLASSES, ids=[v for _, v in CPU_CLASSES])
def test_under_cpu_class(var, value, tmp_path):
    """This file's tests in a child whose oneDNN / ATen kernels are capped to another CPU
    class (a cap above this machine's ISA changes nothing and still passes)."""
    env = os.environ | {var: value}
    res = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider",
                          "-k", "not under_cpu_class", __file__], cwd=REPO, env=env,
                         capture_output=True, text=True, timeout=1200)
    assert res.returncode == 0, res.stdout[-3000:]
    assert " passed" in res.stdout


def test_worst_parameter_judges_a_tiny_gradient_by_the_floor_and_catches_faults():
    big, tiny = torch.ones(100), torch.full((100,), 1e-4)  # tiny: 0.01 % of the largest norm
    g_f = {"big": big, "tiny": tiny}
    # the tiny gradient's bf16 value is all noise (100 % off its own norm), but the noise is
    # 0.01 % of the largest gradient: judged against the 1 % floor, 1 % off
    name, rel = numerics.worst_parameter({"big": big, "tiny": -tiny}, g_f)
    assert rel < 0.05 and name == "tiny"
    # a wrong gradient of a parameter above the floor counts at its own norm
    name, rel = numerics.worst_parameter({"big": -big, "tiny": tiny}, g_f)
    assert (name, rel) == ("big", pytest.approx(2.0))
    # the faults the check is for: NaN and ~1e33, in the tiny one too
    assert numerics.worst_parameter({"big": big, "tiny": tiny * float("nan")}, g_f) == (
        "tiny", float("inf"))
    assert numerics.worst_parameter({"big": big, "tiny": tiny * 1e37}, g_f)[1] > 1e20
    assert numerics.worst_parameter({"big": big}, g_f) == ("", 0.0)  # "tiny" missing: skipped


def test_new_default_weights_are_a_new_check(tmp_path, monkeypatch):
    """check_net runs the shipped weights: other weights, another cache key."""
    import online.checkpoint

    a, b = tmp_path / "a.pt", tmp_path / "b.pt"
    a.write_bytes(b"x" * 10)
    b.write_bytes(b"x" * 11)
    monkeypatch.setattr(online.checkpoint, "DEFAULT_WEIGHTS", a)
    key_a = numerics.cache_key(get_preset("small"))
    assert numerics.cache_key(get_preset("small")) == key_a
    monkeypatch.setattr(online.checkpoint, "DEFAULT_WEIGHTS", b)
    assert numerics.cache_key(get_preset("small")) != key_a
    monkeypatch.setattr(online.checkpoint, "DEFAULT_WEIGHTS", tmp_path / "none.pt")
    assert numerics.cache_key(get_preset("small")) != key_a

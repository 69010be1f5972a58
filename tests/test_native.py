"""online/native: the compiled photometric kernel against the PyTorch loss it replaces, its
build cache, and the fallback where it cannot be built."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pytest
import torch

from online import native
from online.losses import SSIM_C1, SSIM_C2, photometric_loss, ssim

needs_cc = pytest.mark.skipif(shutil.which("cc") is None and shutil.which("gcc") is None,
                              reason="no C compiler")


@pytest.fixture
def pytorch_only(monkeypatch):
    """The loss as if the kernel had not been built."""
    def use(flag: bool):
        if flag:
            monkeypatch.setattr(native, "_lib", None)
            monkeypatch.setattr(native, "_tried", True)
        else:
            monkeypatch.undo()
    return use


def _pair(shape, k, seed=0, noise=0.1):
    g = torch.Generator().manual_seed(seed)
    y = torch.rand(*shape, generator=g)
    x = (y.repeat(k, 1, 1, 1) + noise * torch.randn(k * shape[0], *shape[1:], generator=g))
    return x.clamp(0, 1).requires_grad_(), y


def _value_and_grad(x, y, window):
    x.grad = None
    loss = photometric_loss(x, y, window)
    loss.backward()
    return loss.detach(), x.grad.clone()


@needs_cc
def test_the_kernel_builds_here():
    assert native.photometric_kernel() is not None


@needs_cc
@pytest.mark.parametrize("shape,k", [((1, 3, 37, 53), 1), ((2, 3, 24, 40), 3), ((1, 1, 8, 9), 2)])
@pytest.mark.parametrize("window", [1, 3, 5])
def test_native_loss_and_gradient_equal_pytorch(pytorch_only, shape, k, window):
    x, y = _pair(shape, k)
    v_native, g_native = _value_and_grad(x, y, window)
    pytorch_only(True)
    v_torch, g_torch = _value_and_grad(x, y, window)
    assert v_native.dtype == torch.float32 and v_native.shape == ()
    torch.testing.assert_close(v_native, v_torch, rtol=1e-5, atol=1e-7)
    # to float32 rounding, relative to the gradient's scale (with a 1×1 window σx² is a
    # difference of equal numbers, so both paths' gradients carry rounding noise)
    torch.testing.assert_close(g_native, g_torch, rtol=0, atol=1e-4 * float(g_torch.abs().max()))


@needs_cc
def test_native_gradient_matches_float64_autograd():
    """The closed form against autograd through the plain SSIM arithmetic in float64."""
    x, y = _pair((1, 3, 20, 30), 2, seed=3, noise=0.3)
    _, g = _value_and_grad(x, y, 5)
    x64 = x.detach().double().requires_grad_()
    s = ssim(x64, y.double(), 5, SSIM_C1, SSIM_C2)
    ((1.0 - s) / 2.0).clamp(0.0, 1.0).mean().backward()
    torch.testing.assert_close(g.double(), x64.grad, rtol=2e-3, atol=1e-6 / x.numel())


@needs_cc
def test_identical_images_cost_nothing_and_pull_nowhere():
    """S = 1 everywhere: the loss sits at the clamp's lower end, where PyTorch's clamp still
    passes the gradient (ends included), and that gradient is zero up to rounding."""
    y = torch.rand(1, 3, 16, 16)
    x = y.clone().requires_grad_()
    v, g = _value_and_grad(x, y, 5)
    assert float(v) == pytest.approx(0.0, abs=1e-6)
    assert float(g.abs().max()) < 1e-5 / x.numel()


@needs_cc
def test_thread_count_does_not_change_the_result():
    x, y = _pair((2, 3, 33, 47), 3, seed=5)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        v1, g1 = _value_and_grad(x, y, 5)
        torch.set_num_threads(2)
        v2, g2 = _value_and_grad(x, y, 5)
    finally:
        torch.set_num_threads(before)
    assert torch.equal(v1, v2) and torch.equal(g1, g2)


@needs_cc
def test_two_threads_calling_at_once_get_their_own_results():
    """The daemon's learner and its collapse guard / live view may evaluate the loss from two
    threads at once: they share the kernel's worker pool and neither sees the other's data."""
    from concurrent.futures import ThreadPoolExecutor

    pairs = [_pair((1, 3, 40, 56), 2, seed=s) for s in range(2)]
    want = [_value_and_grad(x, y, 5) for x, y in pairs]

    def run(k: int):
        x, y = pairs[k]
        return [native.photometric(x, y, 5, SSIM_C1, SSIM_C2, want_grad=True) for _ in range(20)]

    with ThreadPoolExecutor(2) as pool:
        results = list(pool.map(run, range(2)))
    for k, res in enumerate(results):
        for value, grad in res:
            assert torch.equal(value, want[k][0]) and torch.equal(grad, want[k][1])


def _loss_in_child(q):
    x, y = _pair((1, 3, 24, 32), 2, seed=7)
    q.put(float(native.photometric(x, y, 5, SSIM_C1, SSIM_C2, want_grad=True)[0]))


@needs_cc
def test_a_forked_child_gets_its_own_worker_pool():
    """The pool's threads do not survive fork(): a child that computes the loss (a DataLoader
    worker could) must not wait on the parent's dead threads."""
    import multiprocessing as mp

    x, y = _pair((1, 3, 24, 32), 2, seed=7)
    want = float(native.photometric(x, y, 5, SSIM_C1, SSIM_C2, want_grad=True)[0])
    assert native._pool is not None or torch.get_num_threads() == 1
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    child = ctx.Process(target=_loss_in_child, args=(q,))
    child.start()
    child.join(timeout=120)
    assert child.exitcode == 0
    assert q.get(timeout=10) == pytest.approx(want, rel=1e-6)


def test_masked_loss_bf16_and_target_gradients_keep_the_pytorch_path(monkeypatch):
    """Cases the kernel does not take are answered by the PyTorch code, not refused."""
    calls = []
    monkeypatch.setattr(native, "photometric", lambda *a, **k: calls.append(1))
    x, y = _pair((1, 3, 12, 12), 1)
    mask = torch.ones(1, 1, 12, 12, dtype=torch.bool)
    photometric_loss(x, y, 5, mask).backward()
    photometric_loss(x.bfloat16(), y.bfloat16(), 5)
    photometric_loss(x, y.clone().requires_grad_(), 5).backward()
    assert calls == []


CHILD = """
import torch
from online import native
from online.losses import photometric_loss
x = torch.rand(2, 3, 16, 16, requires_grad=True)
photometric_loss(x, torch.rand(1, 3, 16, 16), 5).backward()
print("kernel", native.photometric_kernel() is not None, "grad", bool(torch.isfinite(x.grad).all()))
"""


def _child(**env) -> str:
    res = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True,
                         timeout=300, env={**os.environ, **env})
    assert res.returncode == 0, res.stderr
    return res.stdout.strip()


@needs_cc
def test_the_build_is_cached_and_a_missing_compiler_falls_back(tmp_path):
    cache = tmp_path / "cache"
    assert _child(RIGD_CACHE=str(cache)) == "kernel True grad True"
    built = sorted(p.name for p in cache.iterdir())
    assert len(built) == 1 and built[0].endswith(".so")
    # a later process loads the cached library: no compiler needed
    assert _child(RIGD_CACHE=str(cache), CC="/bin/false") == "kernel True grad True"
    # nothing cached and no working compiler: the PyTorch loss, same gradient shape, no error
    assert _child(RIGD_CACHE=str(tmp_path / "empty"), CC="/bin/false") == "kernel False grad True"
    assert not list((tmp_path / "empty").glob("*.so"))
    # switched off
    assert _child(RIGD_CACHE=str(cache), RIGD_NATIVE="0") == "kernel False grad True"
    # a cache folder that cannot be created (a service's read-only home): the PyTorch loss
    (tmp_path / "a-file").write_text("")
    assert _child(RIGD_CACHE=str(tmp_path / "a-file" / "rigd")) == "kernel False grad True"


@needs_cc
def test_a_retained_graph_gives_the_same_gradient_twice():
    x, y = _pair((1, 3, 20, 24), 2, seed=9)
    loss = 3.0 * photometric_loss(x, y, 5)
    (g1,) = torch.autograd.grad(loss, x, retain_graph=True)
    (g2,) = torch.autograd.grad(loss, x)
    assert torch.equal(g1, g2) and float(g1.abs().max()) > 0

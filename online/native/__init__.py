"""Native (C) CPU kernels for the loss, compiled on first use, with the PyTorch code as the
fallback.

The photometric loss at full resolution is two dozen memory-bound passes over (k·B, 3, H, W)
maps when PyTorch runs it one op at a time; ``photometric.c`` does the same arithmetic (SSIM
from box moments, the clamp, the mean, and the gradient in closed form) plane by plane in
scratch buffers that stay in cache. Measured on this 2-core machine, the loss of four warps at
256×512 (3 channels) forward + backward: see benchmarks/bench_network.py and docs/RESULTS.md.

The kernel is built with the system C compiler (``cc``, or ``$CC``) into a cache folder
(``$RIGD_CACHE``, else ``$XDG_CACHE_HOME/rigd``, else ``~/.cache/rigd``), keyed by the source,
the flags and the CPU, and loaded with ctypes; the calls release the GIL, so the planes are
split over ``torch.get_num_threads()`` Python threads. Where there is no compiler, the build
fails, or ``RIGD_NATIVE=0``, :func:`photometric_kernel` returns None and the callers keep the
PyTorch path (online/losses.py), which the tests hold equal to this one.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch
from torch import Tensor

log = logging.getLogger("rigd.native")

SOURCE = Path(__file__).with_name("photometric.c")
FLAGS = ("-O3", "-march=native", "-fPIC", "-shared")
FLAGS_PORTABLE = ("-O3", "-fPIC", "-shared")

_lock = threading.Lock()
_kernel: ctypes._CFuncPtr | None = None
_tried = False
_pool: ThreadPoolExecutor | None = None
_pool_size = 0


def cache_dir() -> Path:
    if os.environ.get("RIGD_CACHE"):
        return Path(os.environ["RIGD_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "rigd"


def _cpu_key() -> str:
    """What -march=native depends on: the CPU's model and flags (a cache folder shared by
    machines of different CPUs must not hand one the other's instructions)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
        lines = [ln for ln in text.splitlines() if ln.startswith(("model name", "flags"))][:2]
    except OSError:
        lines = []
    return "\n".join([platform.machine(), platform.processor(), *lines])


def _build(cc: str, flags: tuple[str, ...], out: Path) -> bool:
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out.parent, suffix=".so.tmp")
    os.close(fd)
    try:
        res = subprocess.run([cc, *flags, "-o", tmp, str(SOURCE)], capture_output=True,
                             text=True, timeout=120)
        if res.returncode != 0:
            log.debug("native kernel build with %s failed: %s", " ".join(flags),
                      res.stderr.strip()[-500:])
            return False
        os.replace(tmp, out)  # atomic: a concurrent process sees no half-written library
        return True
    except (OSError, subprocess.SubprocessError) as e:
        log.debug("native kernel build failed: %s", e)
        return False
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _load() -> ctypes._CFuncPtr | None:
    if os.environ.get("RIGD_NATIVE", "1") == "0":
        return None
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not cc:
        log.info("no C compiler: the photometric loss runs in PyTorch (slower on CPU)")
        return None
    src = SOURCE.read_bytes()
    for flags in (FLAGS, FLAGS_PORTABLE):
        # not keyed by the compiler: a cached build serves a machine that has lost its compiler
        key = hashlib.sha1(b"\0".join([src, " ".join(flags).encode(),
                                       _cpu_key().encode()])).hexdigest()[:16]
        lib = cache_dir() / f"photometric-{key}.so"
        if lib.exists() or _build(cc, flags, lib):
            try:
                fn = ctypes.CDLL(str(lib)).rigd_photometric
            except OSError as e:
                log.debug("native kernel %s did not load: %s", lib, e)
                continue
            fn.restype = ctypes.c_int
            fn.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_int] * 6 + [ctypes.c_float] * 3
            return fn
    log.info("the native photometric kernel did not build: the loss runs in PyTorch")
    return None


def photometric_kernel() -> ctypes._CFuncPtr | None:
    """The compiled ``rigd_photometric`` (built once per process, cached on disk), or None."""
    global _kernel, _tried
    with _lock:
        if not _tried:
            _kernel = _load()
            _tried = True
        return _kernel


def _workers(n: int) -> ThreadPoolExecutor:
    global _pool, _pool_size
    with _lock:
        if _pool is None or _pool_size != n:
            if _pool is not None:
                _pool.shutdown(wait=False)
            _pool = ThreadPoolExecutor(max_workers=n, thread_name_prefix="rigd-native")
            _pool_size = n
        return _pool


def photometric(x: Tensor, y: Tensor, window: int, c1: float, c2: float,
                want_grad: bool) -> tuple[Tensor, Tensor | None]:
    """mean(clamp((1 − SSIM(x, y)) / 2, 0, 1)) as a 0-d float32 tensor and its gradient with
    respect to x (x's shape) or None. x: (k·B, C, H, W), y: (B, C, H, W), both float32 on the
    CPU (made contiguous here); every block of B images of x is compared with y. Raises
    RuntimeError when the kernel is not available (check :func:`photometric_kernel` first)."""
    fn = photometric_kernel()
    if fn is None:
        raise RuntimeError("the native photometric kernel is not available")
    x = x.detach().contiguous()
    y = y.detach().contiguous()
    planes, q = x.shape[0] * x.shape[1], y.shape[0] * y.shape[1]
    h, w = x.shape[-2:]
    gx = torch.empty_like(x) if want_grad else None
    sums = torch.zeros(planes, dtype=torch.float64)
    scale = 1.0 / x.numel()
    args = (x.data_ptr(), y.data_ptr(), gx.data_ptr() if gx is not None else None,
            sums.data_ptr())
    n = max(1, min(torch.get_num_threads(), planes))
    bounds = [planes * i // n for i in range(n + 1)]

    def run(i: int) -> int:
        return fn(*args, bounds[i], bounds[i + 1], q, h, w, window, c1, c2, scale)

    codes = [run(0)] if n == 1 else list(_workers(n).map(run, range(n)))
    if any(codes):
        raise MemoryError(f"native photometric kernel: no scratch memory for {h}×{w} planes")
    return (sums.sum() * scale).to(torch.float32), gx

"""Native (C) CPU kernels, compiled on first use, with the PyTorch code as the fallback: the
photometric loss (``photometric.c``) and the 3D part's training-mode batch norm
(``batchnorm.c``, used by online/batchnorm.py).

PyTorch runs the photometric loss at full resolution as two dozen memory-bound passes over
(k·B, 3, H, W) maps, one op at a time; ``photometric.c`` does the same arithmetic (SSIM from box
moments, the clamp, the mean, and the gradient in closed form) row by row in buffers that stay
in cache. The batch norm of a (M, C) voxel matrix is two passes each way over its bf16 values.
Measured on this 2-core machine (docs/RESULTS.md §1): the loss of four warps over the pyramid
forward + backward 76 → 16 ms; one 8-channel volume's BN forward + backward 8–10 → 3.5–4.5 ms;
the 256×512 training step 0.555 → 0.494 s.

The kernels are built with the system C compiler (``cc``, or ``$CC``) into one library in a
cache folder (``$RIGD_CACHE``, else ``$XDG_CACHE_HOME/rigd``, else ``~/.cache/rigd``), keyed by
the sources, the flags and the CPU, and loaded with ctypes; the calls release the GIL, so the
work is split over ``torch.get_num_threads()`` Python threads. Where there is no compiler, the
build fails, or ``RIGD_NATIVE=0``, :func:`kernel` returns None and the callers keep the PyTorch
path (online/losses.py, online/batchnorm.py), which the tests hold equal to this one.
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

SOURCES = tuple(sorted(Path(__file__).parent.glob("*.c")))
FLAGS = ("-O3", "-march=native", "-fPIC", "-shared")
FLAGS_PORTABLE = ("-O3", "-fPIC", "-shared")

_vp, _int, _long, _float = ctypes.c_void_p, ctypes.c_int, ctypes.c_long, ctypes.c_float
# exported function → (restype, argtypes)
SIGNATURES = {
    "rigd_photometric": (_int, [_vp] * 4 + [_int] * 6 + [_float] * 3),
    "rigd_bn_stats": (None, [_vp, _int, _long, _long, _vp, _vp]),
    "rigd_bn_forward": (None, [_vp, _vp, _int, _long, _long, _vp, _vp, _int]),
    "rigd_bn_backward_sums": (None, [_vp, _vp, _vp, _int, _long, _long, _vp, _vp, _vp]),
    "rigd_bn_backward_dx": (None, [_vp, _vp, _vp, _vp, _int, _long, _long] + [_vp] * 4),
}
LANES = 128  # batchnorm.c's lane width
MAX_WINDOW = 31  # photometric.c's row-pointer arrays hold 2r + 1 ≤ 32 rows

_lock = threading.Lock()
_lib: ctypes.CDLL | None = None
_tried = False
_pool: ThreadPoolExecutor | None = None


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
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=out.parent, suffix=".so.tmp")
        os.close(fd)
    except OSError as e:  # a read-only or missing cache folder: no build, the PyTorch path
        log.info("native kernels: cache folder %s not writable (%s); set RIGD_CACHE",
                 out.parent, e)
        return False
    try:
        res = subprocess.run([cc, *flags, "-o", tmp, *map(str, SOURCES)],
                             capture_output=True, text=True, timeout=120)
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


def _load() -> ctypes.CDLL | None:
    if os.environ.get("RIGD_NATIVE", "1") == "0":
        return None
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    src = b"\0".join(p.read_bytes() for p in SOURCES)
    for flags in (FLAGS, FLAGS_PORTABLE):
        # not keyed by the compiler: a cached build serves a machine that has lost its compiler
        key = hashlib.sha1(b"\0".join([src, " ".join(flags).encode(),
                                       _cpu_key().encode()])).hexdigest()[:16]
        path = cache_dir() / f"rigd-native-{key}.so"
        if path.exists() or (cc and _build(cc, flags, path)):
            try:
                lib = ctypes.CDLL(str(path))
                for name, (res, args) in SIGNATURES.items():
                    fn = getattr(lib, name)
                    fn.restype, fn.argtypes = res, args
            except (OSError, AttributeError) as e:
                log.debug("native kernels %s did not load: %s", path, e)
                continue
            return lib
    log.info("the native kernels did not build (%s): the loss and the 3D batch norm run in "
             "PyTorch (slower on CPU)", "no C compiler" if not cc else "compiler failed")
    return None


def kernel(name: str) -> ctypes._CFuncPtr | None:
    """The compiled function ``name`` (the library is built once, cached on disk), or None."""
    global _lib, _tried
    with _lock:
        if not _tried:
            _lib = _load()
            _tried = True
        return getattr(_lib, name) if _lib is not None else None


def photometric_kernel() -> ctypes._CFuncPtr | None:
    return kernel("rigd_photometric")


def _threads(n_items: int) -> int:
    return max(1, min(torch.get_num_threads(), n_items))


def parallel(fn, bounds: list[int]) -> list:
    """fn(k, i0, i1) for the k-th of the consecutive ranges of ``bounds``, one per thread
    (ctypes calls release the GIL)."""
    if len(bounds) == 2:
        return [fn(0, bounds[0], bounds[1])]
    pool = _workers()
    return list(pool.map(lambda k: fn(k, bounds[k], bounds[k + 1]), range(len(bounds) - 1)))


def split(n: int, parts: int, align: int = 1) -> list[int]:
    """[0, …, n] cut into ``parts`` ranges whose inner bounds are multiples of ``align``."""
    cuts = sorted({min(n, (n * i // parts) // align * align) for i in range(1, parts)} - {0, n})
    return [0, *cuts, n]


def _after_fork_in_child() -> None:
    """A forked child (a DataLoader worker, a capture process) inherits the pool object but not
    its threads, and possibly a held lock: it starts its own."""
    global _pool, _lock
    _pool = None
    _lock = threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)


def _workers() -> ThreadPoolExecutor:
    """One pool for the process, never replaced (a thread may be submitting to it while
    another asks for it); it starts a thread per concurrent task, up to the CPU count."""
    global _pool
    with _lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(max_workers=max(2, os.cpu_count() or 2),
                                       thread_name_prefix="rigd-native")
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
    codes = parallel(lambda _, p0, p1: fn(*args, p0, p1, q, h, w, window, c1, c2, scale),
                     split(planes, _threads(planes)))
    if any(codes):
        raise MemoryError(f"native photometric kernel: no scratch memory for {h}×{w} planes")
    return (sums.sum() * scale).to(torch.float32), gx


# ---------------------------------------------------------------------------------------------
# batch norm of (M, C) voxel rows (batchnorm.c)


def batchnorm_applies(x: Tensor) -> bool:
    """Whether the native batch norm takes these rows: (M, C) contiguous bf16 / float32 CPU,
    C dividing the kernel's lane width, and the library built."""
    return (x.device.type == "cpu" and x.dim() == 2 and x.is_contiguous()
            and x.dtype in (torch.bfloat16, torch.float32) and LANES % x.shape[1] == 0
            and x.shape[0] > 1 and kernel("rigd_bn_stats") is not None)


def _lane_ranges(n: int) -> list[int]:
    """[0, …, n] cut into one range per thread at multiples of LANES (each range's lanes then
    start at lane 0, as batchnorm.c requires)."""
    return split(n, _threads(n // LANES), LANES)


def _is_bf16(x: Tensor) -> int:
    return int(x.dtype == torch.bfloat16)


def _lanes(v: Tensor) -> Tensor:
    """A per-channel (C,) vector as the kernel's per-lane float32 (LANES,) vector."""
    return v.detach().float().repeat(LANES // v.shape[0]).contiguous()


def _lane_sums(fn, arrays: int, n: int) -> list[Tensor]:
    """Run a per-lane reduction fn(k, i0, i1, *out_ptrs) over [0, n) on the threads; the
    per-thread (LANES,) float64 partial sums, added."""
    bounds = _lane_ranges(n)
    outs = [torch.zeros(len(bounds) - 1, LANES, dtype=torch.float64) for _ in range(arrays)]
    parallel(lambda k, i0, i1: fn(i0, i1, *(o[k].data_ptr() for o in outs)), bounds)
    return [o.sum(0) for o in outs]


def _fold(lanes: Tensor, c: int) -> Tensor:
    return lanes.view(LANES // c, c).sum(0)


def batchnorm_forward(x: Tensor, weight: Tensor, bias: Tensor, eps: float,
                      relu: bool) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Training-mode batch norm (+ ReLU) of rows x (M, C) over M: y (M, C) in x's dtype, and
    the batch mean, 1/√(var + eps) and unbiased variance (C,) float32."""
    m, c = x.shape
    n, bf = m * c, _is_bf16(x)
    stats = kernel("rigd_bn_stats")
    s, q = _lane_sums(lambda i0, i1, ps, pq: stats(x.data_ptr(), bf, i0, i1, ps, pq), 2, n)
    mean = _fold(s, c) / m
    var = (_fold(q, c) / m - mean * mean).clamp_min(0.0)
    invstd = torch.rsqrt(var + eps).float()
    # PyTorch's own form of the transform: y = x·alpha + beta
    alpha = weight.detach().float() * invstd
    beta = bias.detach().float() - mean.float() * alpha
    y = affine_forward(x, alpha, beta, relu)
    return y, mean.float(), invstd, (var * (m / (m - 1))).float()


def affine_forward(x: Tensor, scale: Tensor, shift: Tensor, relu: bool) -> Tensor:
    """y = x·scale + shift per channel (+ ReLU), rows x (M, C), y in x's dtype."""
    n, bf = x.numel(), _is_bf16(x)
    y = torch.empty_like(x)
    fwd = kernel("rigd_bn_forward")
    sc, sh = _lanes(scale), _lanes(shift)
    parallel(lambda _, i0, i1: fwd(x.data_ptr(), y.data_ptr(), bf, i0, i1, sc.data_ptr(),
                                   sh.data_ptr(), int(relu)),
             _lane_ranges(n))
    return y


def _grad_sums(x: Tensor, gy: Tensor, y: Tensor | None, mean: Tensor) -> tuple[Tensor, Tensor]:
    """Σg and Σg·(x − mean) per channel (C,) float32, g = gy masked by y > 0 (y given)."""
    m, c = x.shape
    bf = _is_bf16(x)
    mean_l = _lanes(mean)
    yp = y.data_ptr() if y is not None else None
    sums = kernel("rigd_bn_backward_sums")
    sg, sgx = _lane_sums(lambda i0, i1, pg, pgx: sums(x.data_ptr(), gy.data_ptr(), yp, bf, i0,
                                                      i1, mean_l.data_ptr(), pg, pgx), 2, m * c)
    return _fold(sg, c).float(), _fold(sgx, c).float()


def _grad_input(x: Tensor, gy: Tensor, y: Tensor | None, mean: Tensor, a: Tensor,
                shift: Tensor, slope: Tensor) -> Tensor:
    """a·g − shift − (x − mean)·slope per channel, g as in :func:`_grad_sums`."""
    n, bf = x.numel(), _is_bf16(x)
    mean_l, a_l, shift_l, slope_l = (_lanes(v) for v in (mean, a, shift, slope))
    yp = y.data_ptr() if y is not None else None
    gx = torch.empty_like(x)
    dx = kernel("rigd_bn_backward_dx")
    parallel(lambda _, i0, i1: dx(x.data_ptr(), gy.data_ptr(), yp, gx.data_ptr(), bf, i0, i1,
                                  mean_l.data_ptr(), a_l.data_ptr(), shift_l.data_ptr(),
                                  slope_l.data_ptr()),
             _lane_ranges(n))
    return gx


def batchnorm_backward(x: Tensor, gy: Tensor, y: Tensor | None, weight: Tensor, mean: Tensor,
                       invstd: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The input gradient (M, C) and the weight and bias gradients (C,) of
    :func:`batchnorm_forward`; y: its output where a ReLU followed (the mask), else None."""
    m = x.shape[0]
    gy = gy.to(x.dtype).contiguous()
    sum_g, sum_gx = _grad_sums(x, gy, y, mean)
    a = invstd * weight.detach().float()
    # dx = a·(g − Σg/M) − a·invstd²·(x − mean)·Σg(x − mean)/M
    gx = _grad_input(x, gy, y, mean, a, a * sum_g / m, a * invstd * invstd * sum_gx / m)
    return gx, sum_gx * invstd, sum_g


def affine_backward(x: Tensor, gy: Tensor, y: Tensor | None, mean: Tensor, invstd: Tensor,
                    scale: Tensor, want_input: bool) -> tuple[Tensor | None, Tensor, Tensor]:
    """The gradients of y = (x − mean)·invstd·weight + bias (+ ReLU; y its output, else None)
    with respect to x (None unless ``want_input``), weight and bias: batch norm on fixed
    (running) statistics, ``scale`` = invstd·weight."""
    gy = gy.to(x.dtype).contiguous()
    sum_g, sum_gx = _grad_sums(x, gy, y, mean)
    zero = torch.zeros_like(scale)
    gx = _grad_input(x, gy, y, mean, scale, zero, zero) if want_input else None
    return gx, sum_gx * invstd, sum_g

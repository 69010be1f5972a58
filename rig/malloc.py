"""Keep the memory a training step frees for the next step, instead of handing it back to the
kernel and faulting it in again.

A training step allocates and frees the same few hundred MiB every time (activations, their
gradients, the loss's full-resolution maps). PyTorch's CPU tensors come from glibc's malloc,
which serves blocks above its mmap threshold with fresh ``mmap`` pages and returns freed heap
tops beyond its trim threshold to the kernel: each step then touches its working set as new
pages, every 4 KiB a page fault and a page of zeros written by the kernel. Measured on this
2-core machine, a 256×512 three-view step of the small preset: ~50 000 minor faults and ~0.09 s
of system CPU per step; with the thresholds below ~200 faults, and the step 0.64 → 0.58 s
(same process kind, alternating runs).

The price: the process keeps up to ``trim_bytes`` of freed heap resident (it is reused by the
next step). Blocks above ``mmap_bytes`` (a full-size image batch) still come and go by mmap, so
one large request does not pin its size for good.

``RIGD_MALLOC=default`` in the environment leaves malloc as it is.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform

# mallopt(3) parameter numbers (glibc malloc.h)
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3

# glibc's ceiling for the mmap threshold on 64-bit (DEFAULT_MMAP_THRESHOLD_MAX); a larger value
# is refused by mallopt
MMAP_THRESHOLD_MAX = 32 * 1024 * 1024


def keep_freed_memory(mmap_bytes: int = MMAP_THRESHOLD_MAX, trim_bytes: int = 1 << 30) -> bool:
    """Raise glibc malloc's mmap threshold to ``mmap_bytes`` and its trim threshold to
    ``trim_bytes`` for this process (see the module docstring). Returns whether both were set:
    False on a C library other than glibc, or with ``RIGD_MALLOC=default``. Affects allocations
    made after the call; safe to call more than once."""
    if os.environ.get("RIGD_MALLOC", "").lower() == "default":
        return False
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    ok = mallopt(M_MMAP_THRESHOLD, min(int(mmap_bytes), MMAP_THRESHOLD_MAX)) == 1
    return bool(mallopt(M_TRIM_THRESHOLD, min(int(trim_bytes), 2**31 - 1)) == 1 and ok)

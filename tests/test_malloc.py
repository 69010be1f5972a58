"""rig/malloc.py: freed memory stays in the process (page faults counted, not timed)."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc malloc only")

# A step's pattern: allocate eight 16 MiB blocks (below the 32 MiB ceiling, above glibc's initial
# mmap threshold), touch every page, free them all; 20 rounds. Plain glibc adapts its mmap
# threshold to such blocks but then trims the 128 MiB freed at the top of its heap (more than its
# adapted trim threshold) back to the kernel every round. Prints the minor page faults of the last
# 19 rounds.
CHILD = """
import resource, sys
from rig.malloc import keep_freed_memory
if sys.argv[1] == "keep":
    print("applied", keep_freed_memory())
def rounds(n):
    for _ in range(n):
        blocks = [bytearray(16 << 20) for _ in range(8)]  # zero-filled: every page written
        del blocks
rounds(1)
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
rounds(19)
print("faults", resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
"""
ROUND_BYTES = 8 * (16 << 20)


def _run(mode: str, **env: str) -> dict[str, str]:
    out = subprocess.run([sys.executable, "-c", CHILD, mode], capture_output=True, text=True,
                         env={**os.environ, **env}, check=True, timeout=120).stdout
    return dict(line.split(" ", 1) for line in out.splitlines())


def test_keep_freed_memory_stops_the_page_faults_of_each_round():
    pages = ROUND_BYTES // os.sysconf("SC_PAGE_SIZE")
    plain = _run("plain")
    kept = _run("keep")
    assert kept["applied"] == "True"
    # without it every round maps fresh pages (one fault per page); with it the block is reused
    assert int(plain["faults"]) > 10 * pages
    assert int(kept["faults"]) < pages


def test_rigd_malloc_default_leaves_malloc_alone():
    kept = _run("keep", RIGD_MALLOC="default")
    assert kept["applied"] == "False"
    assert int(kept["faults"]) > 10 * ROUND_BYTES // os.sysconf("SC_PAGE_SIZE")

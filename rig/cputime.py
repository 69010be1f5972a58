"""Where the process's CPU time went, by thread: so that a starved trainer shows in the status.

Linux keeps each thread's user + system time in ``/proc/self/task/<tid>/stat``; a thread is
named by its Python ``threading`` name (the daemon's threads: ``finetune``, ``pipeline-capture``
…), and grouped by the longest name prefix listed in ``groups``. Threads that Python did not
start — the worker pools of torch (intra-op), OpenCV and BLAS — carry no name; they are counted
in ``pool_group``. A thread's last sampled time is kept after it ends, so a total is complete
to within one sampling period of a thread that ended between two samples.

Elsewhere (no ``/proc``) :meth:`CpuLedger.sample` returns None and nothing is reported.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

TASKS = Path("/proc/self/task")


def thread_cpu_s() -> dict[int, float] | None:
    """CPU seconds (user + system) of each live thread of this process by native id, or None
    where the platform does not expose them."""
    if not TASKS.is_dir():
        return None
    tick = os.sysconf("SC_CLK_TCK")
    out: dict[int, float] = {}
    for entry in TASKS.iterdir():
        try:
            stat = (entry / "stat").read_text()
        except OSError:  # the thread ended while we looked
            continue
        # "tid (comm) state ppid …": comm may hold spaces and parentheses, so split after the
        # last ')'; utime and stime are the 12th and 13th fields after it
        fields = stat[stat.rindex(")") + 2:].split()
        out[int(entry.name)] = (int(fields[11]) + int(fields[12])) / tick
    return out


class CpuLedger:
    """Cumulative CPU seconds per group of threads since the ledger was made.

    groups: Python thread-name prefix → group (the longest matching prefix wins; a thread
        matching none goes to ``other``).
    pool_group: the group of threads Python did not start (the worker pools).
    """

    def __init__(self, groups: dict[str, str], pool_group: str = "pools"):
        self.groups = dict(groups)
        self.pool_group = pool_group
        self._start = thread_cpu_s() or {}
        self._seen: dict[int, tuple[str, float]] = {}  # tid → (group, last CPU s minus start)
        self._lock = threading.Lock()  # a thread about to end samples itself (see the daemon)

    def names(self) -> list[str]:
        """Every group this ledger reports, in a stable order."""
        return list(dict.fromkeys([*self.groups.values(), self.pool_group, "other"]))

    def _group(self, name: str | None) -> str:
        if name is None:
            return self.pool_group
        best = ""
        for prefix in self.groups:
            if name.startswith(prefix) and len(prefix) > len(best):
                best = prefix
        return self.groups[best] if best else "other"

    def sample(self) -> dict[str, float] | None:
        """CPU seconds per group (every group of :meth:`names`, 0 if idle), or None where
        per-thread times are not available."""
        now = thread_cpu_s()
        if now is None:
            return None
        named = {t.native_id: t.name for t in threading.enumerate() if t.native_id is not None}
        with self._lock:
            for tid, cpu in now.items():
                # a thread keeps the group it was first seen in: one that Python has joined
                # can still be listed by /proc for a moment, nameless, and went to the pools
                # group with all its time (seen on a loaded machine)
                seen = self._seen.get(tid)
                group = seen[0] if seen and tid not in named else self._group(named.get(tid))
                self._seen[tid] = (group, cpu - self._start.get(tid, 0.0))
            out = dict.fromkeys(self.names(), 0.0)
            for group, cpu in self._seen.values():
                out[group] += max(0.0, cpu)
        return out


def shares(now: dict[str, float], before: dict[str, float] | None = None) -> dict[str, float]:
    """Each group's fraction (0–1) of the CPU time spent between two samples (``before``
    None: since the start); all 0 when no time was spent."""
    spent = {k: v - (before or {}).get(k, 0.0) for k, v in now.items()}
    total = sum(max(0.0, v) for v in spent.values())
    return {k: (max(0.0, v) / total if total > 0 else 0.0) for k, v in spent.items()}

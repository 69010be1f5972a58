"""Waiting in tests for what another thread does: a condition, not a sleep.

The timeout only bounds a hang (a broken build must not wait forever); it is generous, so that
a loaded machine is slower, never failing."""

from __future__ import annotations

import time
from collections.abc import Callable

HANG_S = 120.0


def wait_until(condition: Callable[[], object], timeout_s: float = HANG_S,
               poll_s: float = 0.01) -> bool:
    """Poll ``condition`` until it is true (returns True) or ``timeout_s`` passed (False)."""
    end = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() >= end:
            return False
        time.sleep(poll_s)
    return True

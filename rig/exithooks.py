"""Work that must run even when the process exits at once (a second SIGINT/SIGTERM): e.g. flush
and close a Rerun recording so that the file keeps its footer and stays readable.

Components register a bounded callable here (foundation layer, so any layer may); the app's
signal handler (:mod:`rig.app.signals`) runs them, each guarded, just before ``os._exit``.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

log = logging.getLogger("rigd.exithooks")

_HOOKS: list[Callable[[], None]] = []
_LOCK = threading.Lock()


def on_exit_now(fn: Callable[[], None]) -> Callable[[], None]:
    """Run ``fn()`` before an exit-now; it must finish within about a second. Returns ``fn``."""
    with _LOCK:
        _HOOKS.append(fn)
    return fn


def forget_exit_now(fn: Callable[[], None]) -> None:
    with _LOCK:
        if fn in _HOOKS:
            _HOOKS.remove(fn)


def run_exit_hooks() -> None:
    """Run every registered hook (newest first); a failing one is logged, never raised."""
    with _LOCK:
        hooks = list(reversed(_HOOKS))
    for fn in hooks:
        try:
            fn()
        except Exception as e:  # exiting anyway: say what was lost
            log.warning("on exit: %s failed: %s", getattr(fn, "__qualname__", fn), e)

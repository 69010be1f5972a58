"""Graceful stop on SIGTERM/SIGINT: the first signal asks the work to finish, a second exits now.

Used by every long-running command (capture, finetune, the daemon) so that systemd's stop, a
Ctrl-C and a second impatient Ctrl-C behave the same everywhere.
"""

from __future__ import annotations

import logging
import os
import signal
import threading

from rig.exithooks import run_exit_hooks

log = logging.getLogger("rigd.app.signals")

HANDLED = (signal.SIGTERM, signal.SIGINT)


class GracefulStop:
    """Context manager installing the handlers (main thread only); ``event`` is set on the first
    signal, the second one calls ``os._exit(exit_code_second)``."""

    def __init__(self, exit_code_second: int = 130):
        self.event = threading.Event()
        self.signal_name: str | None = None
        self._exit_code_second = exit_code_second
        self._previous: dict[int, object] = {}

    @property
    def requested(self) -> bool:
        return self.event.is_set()

    def _handle(self, signum, _frame) -> None:
        name = signal.Signals(signum).name
        if self.event.is_set():
            log.warning("second %s: exiting now", name)
            run_exit_hooks()  # e.g. close the Rerun recording (rig.exithooks)
            os._exit(self._exit_code_second)
        self.signal_name = name
        log.info("%s received: finishing the current step, then stopping (send again to exit now)", name)
        self.event.set()

    def __enter__(self) -> GracefulStop:
        if threading.current_thread() is threading.main_thread():
            for s in HANDLED:
                self._previous[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for s, h in self._previous.items():
            signal.signal(s, h)
        self._previous.clear()

"""systemd notification protocol (sd_notify) without a dependency.

Under ``Type=notify`` systemd passes ``$NOTIFY_SOCKET``: an AF_UNIX datagram socket path, or an
abstract-namespace name when it starts with ``@``. Each message is one datagram of
``KEY=value`` lines. ``$WATCHDOG_USEC`` (with ``WatchdogSec=``) asks for ``WATCHDOG=1`` at least
that often; we ping at half of it, as sd_watchdog_enabled(3) recommends. ``$WATCHDOG_PID``, when
set, names the process the watchdog is meant for: another process ignores it.
"""

from __future__ import annotations

import logging
import os
import socket

log = logging.getLogger("rigd.app.sdnotify")


class Notifier:
    """Sends sd_notify messages; does nothing when not run under systemd (no socket)."""

    def __init__(self, socket_path: str | None, watchdog_usec: int | None = None):
        self.socket_path = socket_path or None
        self.watchdog_usec = watchdog_usec if watchdog_usec and watchdog_usec > 0 else None
        self.sent = 0
        self.errors = 0
        self._sock: socket.socket | None = None

    @classmethod
    def from_env(cls, env: dict[str, str] | None = None) -> Notifier:
        env = os.environ if env is None else env
        wd = env.get("WATCHDOG_USEC")
        wd_pid = env.get("WATCHDOG_PID")
        usec = None
        if wd and (not wd_pid or wd_pid == str(os.getpid())):
            try:
                usec = int(wd)
            except ValueError:
                log.warning("WATCHDOG_USEC=%r is not an integer; watchdog pings disabled", wd)
        return cls(env.get("NOTIFY_SOCKET"), usec)

    @property
    def enabled(self) -> bool:
        return self.socket_path is not None

    @property
    def watchdog_interval_s(self) -> float | None:
        """Seconds between WATCHDOG=1 pings (half the systemd timeout), or None."""
        return self.watchdog_usec / 2e6 if self.watchdog_usec else None

    def _address(self) -> str | bytes:
        p = self.socket_path
        return b"\0" + p[1:].encode() if p.startswith("@") else p

    def notify(self, **fields: str | int | float) -> bool:
        """Send ``KEY=value`` lines in one datagram; False when disabled or the send failed.

        A failing socket must never take the daemon down: it is logged once per failure."""
        if not self.enabled:
            return False
        msg = "\n".join(f"{k}={v}" for k, v in fields.items()).encode()
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.sendto(msg, self._address())
        except OSError as e:
            self.errors += 1
            log.warning("sd_notify to %s failed: %s", self.socket_path, e)
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        return self.notify(READY=1, **({"STATUS": status} if status else {}))

    def status(self, text: str) -> bool:
        return self.notify(STATUS=text.replace("\n", " "))

    def watchdog(self) -> bool:
        return self.notify(WATCHDOG=1) if self.watchdog_usec else False

    def stopping(self, status: str | None = None) -> bool:
        return self.notify(STOPPING=1, **({"STATUS": status} if status else {}))

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

"""A GRBL 1.1 simulator that pyserial opens at ``sim.port`` like a real board.

Two transports. By default ``sim.port`` is a pyserial URL, ``grblsim://<n>``, served in process
by :mod:`tests.mocks.protocol_grblsim` (registered in ``serial.protocol_handler_packages``): the
client's open, reads and writes call straight into the simulator, so an open is seen the moment
it happens and a test does not depend on thread scheduling. With ``pty=True`` the simulator sits
on the master of a real pseudo-terminal (``sim.port`` is ``/dev/pts/N``) in its own thread, for the
real-port path (exclusive locks, termios).

It answers every line with ``ok``/``error:N``, real-time bytes (``?``, ``!``, ``~``, Ctrl-X) at
once, and moves one X axis at the commanded feed in real time, so a move takes as long as it
would. Faults on demand (attributes):

- ``banner_on_open``: print the banner when a client opens the port (an Arduino's DTR reset);
  otherwise only after a soft reset (a board without auto-reset);
- ``alarm_on_boot``: start in ALARM with ``[MSG:'$H'|'$X' to unlock]`` (homing enabled);
- ``silent``: say nothing at all; ``garbage_replies``: answer lines with noise instead of ``ok``;
- ``stall_at_mm``: the carriage stops there but the state stays ``Run`` (a jam);
- ``alarm_mid_move``: raise ALARM:N half-way through the next move;
- ``disconnect_mid_move``: close the pty half-way through the next move (cable pulled);
- ``frozen``: the firmware hangs: no answers, no motion (the port stays open);
  ``freeze_mid_move``: become frozen half-way through the next move;
- ``not_grbl``: bytes (no end of line) sent in answer to whatever arrives, and nothing else:
  a peer that is not GRBL (another device on the port, a wrong baud rate);
- ``inject(data)``: write raw bytes to the client.

On the pty, while nobody has the slave side open, reading the master fails with EIO; the thread
uses that to notice opens and closes.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import re
import select
import threading
import time
import tty

import serial

BANNER = b"\r\nGrbl 1.1h ['$' for help]\r\n"
SCHEME = "grblsim"
_REGISTRY: dict[str, GrblSim] = {}  # grblsim://<name> → simulator
_names = itertools.count()

if "tests.mocks" not in serial.protocol_handler_packages:
    serial.protocol_handler_packages.append("tests.mocks")  # → tests/mocks/protocol_grblsim.py


def lookup(url: str) -> GrblSim:
    """The simulator behind ``grblsim://<name>``; SerialException(ENOENT) when there is none."""
    import errno

    name = url.split("://", 1)[-1]
    sim = _REGISTRY.get(name)
    if sim is None or sim._closed:
        raise serial.SerialException(errno.ENOENT, f"could not open port {url}: No such file or directory")
    return sim


class GrblSim:
    def __init__(self, *, banner_on_open: bool = False, alarm_on_boot: bool = False,
                 homing_enabled: bool = False, steps_per_mm: float = 80.0, max_travel: float = 300.0,
                 home_time_s: float = 0.05, report_wpos: bool = False, wco_x: float = 0.0,
                 boot_noise: bytes = b"", pty: bool = False):
        self.pty = pty
        self._out = bytearray()  # in process: bytes for the client
        self._out_cv = threading.Condition()
        self.banner_on_open = banner_on_open
        self.boot_noise = boot_noise  # bytes a booting board emits before its banner
        self.homing_enabled = homing_enabled
        self.home_time_s = home_time_s
        self.report_wpos = report_wpos
        self.wco_x = wco_x
        self.settings = {100: steps_per_mm, 110: 5000.0, 120: 100.0, 130: max_travel,
                         20: 0.0, 21: 0.0, 22: 1.0 if homing_enabled else 0.0}
        self.state = "Alarm" if alarm_on_boot else "Idle"
        self.alarm_on_boot = alarm_on_boot
        self.x = 0.0  # machine position (mm)
        self.target = 0.0
        self.feed = 0.0  # mm/min, modal
        self.absolute = True
        self.hold = False
        self.received: list[str] = []
        self.realtime: list[bytes] = []
        self.silent = False
        self.garbage_replies = False
        self.stall_at_mm: float | None = None
        self.alarm_mid_move: int | None = None
        self.disconnect_mid_move = False
        self.frozen = False
        self.freeze_mid_move = False
        self.not_grbl: bytes | None = None
        self.client_open = False
        self.opens = 0
        self.resets = 0
        self._move_start = 0.0
        self._buf = b""
        self._lock = threading.Lock()
        self._running = True
        self._closed = False
        self._homing_until: float | None = None
        self._last_tick = time.monotonic()
        self._thread: threading.Thread | None = None
        if pty:
            self.master, slave = os.openpty()
            tty.setraw(slave)
            self.port = os.ttyname(slave)
            os.close(slave)
            self._thread = threading.Thread(target=self._loop, name="grbl-sim", daemon=True)
            self._thread.start()
        else:
            name = str(next(_names))
            _REGISTRY[name] = self
            self.port = f"{SCHEME}://{name}"

    # ---- test controls ---------------------------------------------------------------
    def inject(self, data: bytes) -> None:
        self._send(data)

    def close(self) -> None:
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._close_master()
        _REGISTRY.pop(self.port.split("://", 1)[-1], None)

    def __enter__(self) -> GrblSim:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def moves(self) -> list[str]:
        return [line for line in self.received if line.startswith(("G0", "G1"))]

    # ---- plumbing --------------------------------------------------------------------
    def _close_master(self) -> None:
        """Hang up (the cable pulled, or the test's end)."""
        if not self._closed:
            self._closed = True
            if self.pty:
                with contextlib.suppress(OSError):
                    os.close(self.master)
            with self._out_cv:
                self._out_cv.notify_all()

    def _send(self, data: bytes) -> None:
        if not (self.silent or self.frozen):
            self._send_raw(data)

    # ---- the in-process client side (tests.mocks.protocol_grblsim) --------------------
    def attach(self) -> None:
        """A client opened the port: like an Arduino's DTR reset, boot (banner) if so set."""
        if self._closed:
            raise serial.SerialException("the simulator is closed")
        with self._out_cv:
            self._out.clear()
        self.client_open = True
        self.opens += 1
        self._last_tick = time.monotonic()
        if self.banner_on_open:
            self._boot()

    def detach(self) -> None:
        self.client_open = False

    def receive(self, data: bytes) -> None:
        if self._closed:
            raise serial.SerialException("write failed: device disconnected")
        self._tick()
        self._receive(data)

    def _receive(self, data: bytes) -> None:
        if self.not_grbl is not None:
            self._send_raw(self.not_grbl)
            return
        for b in data:
            self._byte(bytes([b]))

    def _send_raw(self, data: bytes) -> None:
        """Bytes for the client whatever the protocol state (the not-GRBL peer)."""
        if self._closed:
            return
        if self.pty:
            with contextlib.suppress(OSError):
                os.write(self.master, data)
            return
        with self._out_cv:
            self._out += data
            self._out_cv.notify_all()

    def take(self, size: int, timeout: float | None) -> bytes:
        """Up to ``size`` bytes, waiting at most ``timeout`` s; the carriage moves meanwhile."""
        end = None if timeout is None else time.monotonic() + timeout
        while True:
            self._tick()
            with self._out_cv:
                if self._out:
                    data = bytes(self._out[:size])
                    del self._out[:size]
                    return data
                if self._closed:
                    raise serial.SerialException("read failed: device disconnected")
                left = None if end is None else end - time.monotonic()
                if left is not None and left <= 0:
                    return b""
                self._out_cv.wait(0.005 if left is None else min(0.005, left))

    def waiting(self) -> int:
        self._tick()
        return len(self._out)

    def drop_input(self) -> None:
        with self._out_cv:
            self._out.clear()

    def _line(self, text: str) -> None:
        self._send(text.encode() + b"\r\n")

    def _loop(self) -> None:
        while self._running and not self._closed:
            try:
                r, _, _ = select.select([self.master], [], [], 0.005)
            except (OSError, ValueError):
                return
            if r:
                try:
                    data = os.read(self.master, 1024)
                except OSError:  # EIO: no client has the port open
                    if self.client_open:
                        self.client_open = False
                    time.sleep(0.01)
                    self._tick()
                    continue
                self._on_open_if_new()
                self._receive(data)
            else:
                self._on_open_if_new()
            self._tick()

    def _on_open_if_new(self) -> None:
        if self.client_open:
            return
        self.client_open = True
        self.opens += 1
        if self.banner_on_open:
            # The bootloader delay of a real board (0.5–2 s on an Arduino). It must also outlast
            # pyserial's open, which flushes the input buffer at its end: with 0.1 s a loaded
            # machine flushed the banner away now and then.
            time.sleep(0.5)
            if not self._client_still_there():
                return  # a false start: nobody holds the port after all, say nothing
            self._boot()

    def _client_still_there(self) -> bool:
        """After the boot delay: is a client really holding the slave side? (A read of the
        master fails with EIO when nobody is; bytes the client sent meanwhile are processed.)"""
        try:
            r, _, _ = select.select([self.master], [], [], 0)
            if r:
                data = os.read(self.master, 1024)
                self._receive(data)
        except OSError:
            self.client_open = False
            return False
        return True

    def _boot(self) -> None:
        self._send(self.boot_noise + BANNER)
        if self.state == "Alarm":
            self._line("[MSG:'$H'|'$X' to unlock]")

    # ---- motion ----------------------------------------------------------------------
    def _moving(self) -> bool:
        return self.state in ("Run", "Hold:1") or (self.state == "Hold:0" and self.x != self.target)

    def _tick(self) -> None:
        now = time.monotonic()
        dt, self._last_tick = now - self._last_tick, now
        with self._lock:
            if self.frozen:
                return
            if self._homing_until is not None and now >= self._homing_until:
                self._homing_until = None
                self.x = self.target = 0.0
                self.state = "Idle"
                self._line("ok")
            if self.state == "Hold:1":
                self.state = "Hold:0"  # decelerated (instantly, in this sim)
            if self.state != "Run":
                return
            total = abs(self.target - self._move_start) or 1.0
            done = abs(self.x - self._move_start) / total
            if done >= 0.5 and self.freeze_mid_move:
                self.freeze_mid_move = False
                self.frozen = True
                return
            if done >= 0.5 and self.disconnect_mid_move:
                self.disconnect_mid_move = False
                self._close_master()
                return
            if done >= 0.5 and self.alarm_mid_move is not None:
                code, self.alarm_mid_move = self.alarm_mid_move, None
                self.state = "Alarm"
                self.target = self.x
                self._line(f"ALARM:{code}")
                return
            step = self.feed / 60.0 * dt
            d = self.target - self.x
            nxt = self.target if abs(d) <= step else self.x + step * (1 if d > 0 else -1)
            if self.stall_at_mm is not None:
                lo, hi = sorted((self.x, nxt))
                if lo <= self.stall_at_mm <= hi:
                    nxt = self.stall_at_mm
                    self.x = nxt
                    return  # jammed: stays "Run" forever
            self.x = nxt
            if self.x == self.target:
                self.state = "Idle"

    def _report(self) -> str:
        if self.report_wpos:
            pos = f"WPos:{self.x - self.wco_x:.3f},0.000,0.000"
        else:
            pos = f"MPos:{self.x:.3f},0.000,0.000"
        wco = f"|WCO:{self.wco_x:.3f},0.000,0.000" if not self.report_wpos and self.wco_x else ""
        return f"<{self.state}|{pos}|FS:{self.feed if self.state == 'Run' else 0:.0f},0{wco}>"

    # ---- input -----------------------------------------------------------------------
    def _byte(self, b: bytes) -> None:
        if self.frozen:
            return
        if b in (b"?", b"!", b"~", b"\x18", b"\x85", b"\x84"):
            self.realtime.append(b)
            if self.silent:
                return
            with self._lock:
                if b == b"?":
                    if self.garbage_replies:
                        self._send(b"\xfe\xff<Id\x00le|MPo\r\n")
                    else:
                        self._line(self._report())
                elif b == b"!":
                    if self.state == "Run":
                        self.state = "Hold:1"
                elif b == b"~":
                    if self.state.startswith("Hold"):
                        self.state = "Run" if self.x != self.target else "Idle"
                elif b == b"\x18":
                    self._reset()
            return
        if b == b"\n":
            line, self._buf = self._buf.decode("ascii", "replace").strip(), b""
            if self.silent:
                return
            with self._lock:
                self.received.append(line)
                self._command(line)
        elif b != b"\r":
            self._buf += b

    def _reset(self) -> None:
        self.resets += 1
        lost = self.state in ("Run", "Hold:1", "Home")
        self.target = self.x
        self._homing_until = None
        self._buf = b""
        self.feed = 0.0
        self.absolute = True
        if lost:
            self._line("ALARM:3")
            self.state = "Alarm"
        elif self.state != "Alarm":
            self.state = "Idle"
        self._boot()

    def _reply(self, text: str) -> None:
        if self.garbage_replies:
            self._send(b"\x80\x81ok?\x00garb\r\n")
        else:
            self._line(text)

    def _command(self, line: str) -> None:
        cmd = line.upper().replace(" ", "")
        if len(line) > 80:
            return self._reply("error:11")
        if not cmd:
            return self._reply("ok")
        if cmd == "$X":
            if self.state == "Alarm":
                self.state = "Idle"
                self._line("[MSG:Caution: Unlocked]")
            return self._reply("ok")
        if cmd == "$H":
            if not self.settings.get(22):
                return self._reply("error:5")
            self.state = "Home"
            self._homing_until = time.monotonic() + self.home_time_s  # 'ok' when it finishes
            return None
        if cmd == "$$":
            for k in sorted(self.settings):
                self._line(f"${k}={self.settings[k]:.3f}")
            return self._reply("ok")
        if cmd == "$I":
            self._line("[VER:1.1h.20190825:]")
            self._line("[OPT:V,15,128]")
            return self._reply("ok")
        m = re.fullmatch(r"\$(\d+)=([-\d.]+)", cmd)
        if m:
            self.settings[int(m.group(1))] = float(m.group(2))
            return self._reply("ok")
        if cmd.startswith("$"):
            return self._reply("error:3")
        if self.state == "Alarm":
            return self._reply("error:9")
        words = re.findall(r"([A-Z])([-+]?\d*\.?\d+)", cmd)
        if not words or "".join(f"{a}{b}" for a, b in words) != cmd:
            return self._reply("error:1")
        motion = None
        x = None
        for letter, value in words:
            v = float(value)
            if letter == "G":
                if v in (0, 1):
                    motion = int(v)
                elif v == 90:
                    self.absolute = True
                elif v == 91:
                    self.absolute = False
                elif v in (21, 4):
                    pass
                else:
                    return self._reply("error:20")
            elif letter == "X":
                x = v
            elif letter == "F":
                self.feed = v
            elif letter == "P":
                pass
            else:
                return self._reply("error:20")
        if motion is not None and x is not None:
            if motion == 1 and self.feed <= 0:
                return self._reply("error:22")
            if motion == 0:
                self.feed = self.settings[110]
            target = x + self.wco_x if self.absolute else self.x + x
            if self.state not in ("Idle", "Run"):
                return self._reply("error:8")
            self._move_start = self.x
            self.target = target
            self.state = "Run" if target != self.x else "Idle"
        return self._reply("ok")

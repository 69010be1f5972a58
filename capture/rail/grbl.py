"""GRBL 1.1 rail backend over pyserial.

The port is opened with ``serial.serial_for_url`` so it may be a device path or any pyserial URL
(``loop://``, ``socket://``, a pty of a simulator). A reader thread splits the byte stream into
lines and routes them: ``ok``/``error:N``/``ALARM:N`` to the one command in flight, ``<...>``
status reports to whoever asked with ``?``, banners and messages to state. Commands go out one
at a time behind a lock, each with a timeout (the at_protocol pattern), so the 128-byte receive
buffer can never overflow and every answer belongs to exactly one line.
"""

from __future__ import annotations

import errno as errno_mod
import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

import serial

from capture.rail.base import LOCKED_FIX, Rail, RailConfig, RailError, RailLocked, RailState
from rig.errors import ConfigError

log = logging.getLogger("rigd.capture.rail.grbl")

SOFT_RESET = b"\x18"
FEED_HOLD = b"!"
STATUS = b"?"

# error:N → (meaning, what to do)
GRBL_ERRORS: dict[int, tuple[str, str]] = {
    1: ("G-code words consist of a letter and a value; letter was not found", "report a rigd bug"),
    2: ("bad number format", "report a rigd bug"),
    3: ("'$' system command not recognised", "check the firmware is GRBL 1.1"),
    5: ("homing is not enabled ($22=0)", "enable homing ($22=1) with switches fitted, or set rail.home_on_start: false"),
    8: ("command needs the controller Idle", "wait for the motion to finish"),
    9: ("G-code locked out during alarm or jog", "run `rigd rail home` (or unlock) first"),
    10: ("soft limits need homing enabled", "enable homing ($22=1) or disable soft limits ($20=0)"),
    11: ("line too long (80 characters max)", "report a rigd bug"),
    15: ("jog target exceeds machine travel", "move inside the travel ($130)"),
    20: ("unsupported or invalid G-code command", "report a rigd bug"),
    22: ("feed rate not set", "report a rigd bug"),
}

# ALARM:N → (meaning, what to do)
GRBL_ALARMS: dict[int, tuple[str, str]] = {
    1: ("hard limit triggered; position lost", "clear the limit switch, then `rigd rail home`"),
    2: ("soft limit: target beyond machine travel; position kept", "unlock and check rail.soft_limits_mm against $130"),
    3: ("reset while in motion; position lost", "`rigd rail home` (or unlock and re-zero by hand)"),
    4: ("probe fail", "check the probe"),
    5: ("probe fail", "check the probe"),
    6: ("homing fail: reset during homing cycle", "`rigd rail home` again"),
    7: ("homing fail: safety door opened during homing", "close the door, `rigd rail home`"),
    8: ("homing fail: pull-off did not clear the limit switch", "raise $27 pull-off, check the switch"),
    9: ("homing fail: limit switch not found", "check the switch wiring and $130 travel, then `rigd rail home`"),
}

# Alarms after which the controller's position no longer matches the carriage.
_POSITION_LOST_ALARMS = {1, 3, 6, 7, 8, 9}


_GRBL_STARTS = (b"ok", b"error:", b"ALARM:", b"<", b"[", b"$", b"Grbl", b"\r")


def _looks_like_grbl(data: bytes) -> bool:
    """Whether ``data`` (an unrecognised line or an unfinished one) could be GRBL's own text cut
    short: printable ASCII starting the way GRBL's lines do."""
    text = data.lstrip(b"\r\n")
    return bool(text) and text.startswith(_GRBL_STARTS) and all(32 <= b < 127 or b in b"\r\n" for b in text)


def _preview(data: bytes, n: int = 8) -> str:
    """``b'\\x8f\\x13…'``: the first ``n`` bytes as Python writes them, ``…`` if there is more."""
    shown = repr(data[:n])
    return shown[:-1] + "…" + shown[-1] if len(data) > n else shown


def describe_error(code: int) -> str:
    meaning, fix = GRBL_ERRORS.get(code, ("unknown error", "see the GRBL 1.1 error table"))
    return f"error:{code} ({meaning}); {fix}"


def describe_alarm(code: int) -> str:
    meaning, fix = GRBL_ALARMS.get(code, ("unknown alarm", "see the GRBL 1.1 alarm table"))
    return f"ALARM:{code} ({meaning}); {fix}"


def parse_status(line: str) -> dict[str, Any]:
    """``<Idle|MPos:1.000,0.000,0.000|FS:0,0|WCO:...>`` → {'state', 'mpos', 'wpos', 'wco', …}.

    Positions are lists of floats; missing fields are absent. Raises ValueError on junk.
    """
    if not (line.startswith("<") and line.endswith(">")):
        raise ValueError(f"not a status report: {line!r}")
    parts = line[1:-1].split("|")
    out: dict[str, Any] = {"state": parts[0]}
    for part in parts[1:]:
        key, _, value = part.partition(":")
        if key in ("MPos", "WPos", "WCO"):
            out[key.lower()] = [float(v) for v in value.split(",")]
        else:
            out[key] = value
    if not out["state"]:
        raise ValueError(f"status report without a state: {line!r}")
    return out


def _open_error(port: str, e: Exception) -> RailError:
    """Turn a pyserial open failure into advice."""
    text = str(e)
    code = getattr(e, "errno", None)
    if code == errno_mod.ENOENT or "No such file" in text:
        return RailError(
            f"rail port {port} not found; is the controller plugged in and powered? "
            "`rigd devices` lists the serial ports present"
        )
    if code == errno_mod.EACCES or "Permission denied" in text:
        return RailError(
            f"rail port {port}: permission denied; add the user to the dialout group "
            "(sudo usermod -aG dialout $USER, then log in again) or install systemd/99-rigd.rules"
        )
    if code in (errno_mod.EAGAIN, errno_mod.EBUSY) or "exclusively lock" in text or "busy" in text:
        return RailError(
            f"rail port {port} is busy: another program has it open (another rigd, a serial "
            "monitor, ModemManager); close it (`fuser` shows who)"
        )
    return RailError(f"rail port {port} could not be opened: {text}")


class GrblRail(Rail):
    """A GRBL 1.1 controller driving the X axis.

    Args:
        cfg: rail config (port/URL, baudrate, speed, soft limits, timeout_s, home_on_start).
        serial_factory: seam for opening the port (default ``serial.serial_for_url``).
        banner_timeout_s: how long to wait for ``Grbl 1.1…`` after open and after a soft reset.
        reply_timeout_s: how long one line may wait for its ``ok``/``error`` (not moves).
        poll_s: status polling interval while waiting for a move.
        passive: open only to look (``rigd rail status``): no unlock, homing or modal setup,
            so an alarm stays visible instead of being cleared.
    """

    backend = "grbl"

    def __init__(
        self,
        cfg: RailConfig,
        *,
        serial_factory: Callable[..., Any] = serial.serial_for_url,
        banner_timeout_s: float = 2.5,
        reply_timeout_s: float = 2.0,
        poll_s: float = 0.02,
        passive: bool = False,
    ):
        super().__init__(cfg)
        self.passive = passive
        if not cfg.port:
            raise ConfigError("rail.port: the grbl backend needs a serial port or pyserial URL, got nothing")
        self._factory = serial_factory
        self._banner_timeout = banner_timeout_s
        self._reply_timeout = reply_timeout_s
        self._poll = poll_s
        self._ser: Any = None
        self._reader: threading.Thread | None = None
        self._running = False
        self._cmd_lock = threading.Lock()
        self._status_lock = threading.Lock()
        self._write_lock = threading.Lock()
        self._replies: queue.Queue[tuple[str, Any]] = queue.Queue()
        self._status_event = threading.Event()
        self._banner_event = threading.Event()
        self._last_status: dict[str, Any] | None = None
        self._wco = [0.0, 0.0, 0.0]
        self._alarm: int | None = None
        self._locked = False  # booted in alarm and left so (moves refuse): see open()
        self._dead: str | None = None
        self._known = False
        self._expect_reset = False
        self._modal_sent = False
        self._target: float | None = None
        self.settings: dict[int, float] = {}
        self.garbage_lines = 0
        self._junk = b""  # the last unrecognised line since the current command went out
        self._raw_line = b""  # the line being routed, as received
        self._partial = b""  # bytes after the last end of line (a peer that never sends one)
        self._oks = 0  # answers heard since open: a silent controller from a frozen one
        self._reports = 0
        self._last_heard: float | None = None  # monotonic s of the last byte received
        self.banner = ""

    # ---- properties ------------------------------------------------------------------
    @property
    def position_known(self) -> bool:
        return self._known

    @property
    def position_mm(self) -> float | None:
        st = self._last_status
        return None if st is None else self._x_of(st)

    def _x_of(self, st: dict[str, Any]) -> float | None:
        # Moves are in work coordinates: WPos = MPos − WCO.
        if "wpos" in st:
            return st["wpos"][0]
        if "mpos" in st:
            return st["mpos"][0] - self._wco[0]
        return None

    # ---- the reader thread -----------------------------------------------------------
    def _reader_loop(self) -> None:
        buf = b""
        while self._running:
            try:
                chunk = self._ser.read(max(1, self._ser.in_waiting))
            except Exception as e:  # SerialException/OSError: unplugged, port closed under us
                if self._running:
                    self._die(f"serial connection lost ({e})")
                return
            if not chunk:
                continue
            self._last_heard = time.monotonic()
            buf += chunk
            while b"\n" in buf:
                raw, buf = buf.split(b"\n", 1)
                self._raw_line = raw
                self._route(raw.decode("ascii", "replace").strip("\r\x00 "))
            self._partial = buf[-64:]

    def _die(self, why: str) -> None:
        self._dead = why
        self._known = False
        self._replies.put(("dead", why))
        self._status_event.set()
        self._banner_event.set()

    def _route(self, line: str) -> None:
        if not line:
            return
        if line == "ok":
            self._oks += 1
            self._replies.put(("ok", None))
        elif line.startswith("error:"):
            try:
                self._replies.put(("error", int(line[6:])))
            except ValueError:
                self._garbage(line)
        elif line.startswith("ALARM:"):
            try:
                code = int(line[6:])
            except ValueError:
                self._garbage(line)
                return
            # Queue first: whoever sees ``_alarm`` set must also find the alarm in the reply
            # queue, so that the next command's drain discards it instead of a late put landing
            # after the drain and failing that command (seen under load: '$H' "ended in ALARM").
            self._replies.put(("alarm", code))
            self._alarm = code
            if code in _POSITION_LOST_ALARMS:
                self._known = False
            self._status_event.set()
            log.warning("rail %s: %s", self.cfg.port, describe_alarm(code))
        elif line.startswith("<") and line.endswith(">"):
            try:
                st = parse_status(line)
            except ValueError:
                self._garbage(line)
                return
            self._reports += 1
            if "wco" in st:
                self._wco = st["wco"]
            self._last_status = st
            self._status_event.set()
        elif line.startswith("Grbl "):
            self.banner = line
            if not self._expect_reset:
                # A reset we did not ask for (power glitch, DTR, someone else): position is gone.
                self._known = False
                log.warning("rail %s: controller reset unexpectedly (%s)", self.cfg.port, line)
            self._modal_sent = False
            self._banner_event.set()
        elif line.startswith("[") and line.endswith("]"):
            log.debug("rail %s: %s", self.cfg.port, line)
        elif line.startswith("$") and "=" in line:
            key, _, value = line[1:].partition("=")
            try:
                self.settings[int(key)] = float(value)
            except ValueError:
                self._garbage(line)
        else:
            self._garbage(line)

    def _garbage(self, line: str) -> None:
        self.garbage_lines += 1
        self._junk = self._raw_line[:64]
        log.debug("rail %s: ignoring unrecognised line %r", self.cfg.port, line[:80])

    # ---- low-level I/O ---------------------------------------------------------------
    def _check_alive(self) -> None:
        if self._dead is not None:
            raise RailError(
                f"rail {self.cfg.port}: {self._dead}; position is now unknown: check the cable "
                "and power, then reopen and home the rail"
            )
        if self._ser is None:
            raise RailError(f"rail {self.cfg.port}: not open; call open() first")

    def _write(self, data: bytes) -> None:
        self._check_alive()
        try:
            with self._write_lock:
                self._ser.write(data)
        except Exception as e:
            if self._dead is None:
                self._die(f"serial connection lost (write failed: {e})")
            self._check_alive()

    def _expect_answer(self) -> None:
        """A line or ``?`` goes out: forget the junk of earlier exchanges."""
        self._junk = b""

    def _no_reply(self, what: str) -> RailError:
        """The error for ``what`` (e.g. "no reply to '?' for 2.0 s") saying what was seen: noise
        (not GRBL), nothing ever (silent), or a controller that answered before and stopped
        (frozen: the position is then unknown)."""
        head = f"rail {self.cfg.port}: {what}"
        junk = self._junk or self._partial
        if junk and not _looks_like_grbl(junk):
            return RailError(f"{head}: got {_preview(junk)} (not GRBL: wrong baud rate, or "
                             "another device on this port?)")
        if self._oks or self._reports or self.banner:
            self._known = False
            ago = "" if self._last_heard is None else \
                f", the last {time.monotonic() - self._last_heard:.1f} s ago"
            return RailError(
                f"{head} after {self._oks} ok's and {self._reports} status report(s){ago}: the "
                "controller froze (firmware hung, power or USB lost?); the rail position is now "
                "unknown: home it (`rigd rail home`) before the next move")
        return RailError(f"{head}: the controller is silent (powered? right port and baud rate?)")

    def command(self, line: str, timeout_s: float | None = None) -> None:
        """Send one line and wait for its ``ok``; RailError on ``error:N``/alarm/timeout/link loss."""
        timeout = self._reply_timeout if timeout_s is None else timeout_s
        with self._cmd_lock:
            self._check_alive()
            while True:  # answers to lines that timed out earlier must not be taken for ours
                try:
                    self._replies.get_nowait()
                except queue.Empty:
                    break
            self._expect_answer()
            self._write(line.encode("ascii") + b"\n")
            deadline = time.monotonic() + timeout
            while True:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise self._no_reply(f"no reply to {line!r} for {timeout:.1f} s")
                try:
                    kind, value = self._replies.get(timeout=remaining)
                except queue.Empty:
                    continue
                if kind == "ok":
                    return
                if kind == "error":
                    raise RailError(f"rail {self.cfg.port}: {line!r} refused: {describe_error(value)}")
                if kind == "alarm":
                    raise RailError(f"rail {self.cfg.port}: {line!r} ended in {describe_alarm(value)}")
                self._check_alive()

    def query_status(self, timeout_s: float | None = None) -> dict[str, Any]:
        """Send ``?`` and return the parsed status report."""
        timeout = self._reply_timeout if timeout_s is None else timeout_s
        with self._status_lock:
            self._check_alive()
            self._status_event.clear()
            self._expect_answer()
            self._write(STATUS)
            if not self._status_event.wait(timeout):
                raise self._no_reply(f"no reply to '?' for {timeout:.1f} s")
            self._check_alive()
            if self._last_status is None:  # woken by an alarm before any report
                return {"state": "Alarm"}
            return dict(self._last_status)

    def _soft_reset(self, wait_s: float) -> bool:
        """Send Ctrl-X and wait for the banner; True when it came."""
        self._expect_reset = True
        try:
            self._banner_event.clear()
            self._write(SOFT_RESET)
            return self._banner_event.wait(wait_s) and self._dead is None
        finally:
            self._expect_reset = False

    # ---- Rail interface --------------------------------------------------------------
    def open(self) -> None:
        if self._ser is not None:
            return
        port = self.cfg.port
        try:
            ser = self._factory(port, baudrate=self.cfg.baudrate, timeout=0.05,
                                write_timeout=self._reply_timeout, exclusive=True)
        except serial.SerialException as e:
            raise _open_error(port, e) from None
        except OSError as e:
            raise _open_error(port, e) from None
        except ValueError as e:
            raise ConfigError(f"rail.port {port!r}: not a usable port or URL ({e})") from None
        self._ser = ser
        self._dead = None
        self._locked = False
        self._oks = self._reports = 0
        self._junk = self._partial = b""
        self._last_heard = None
        self.banner = ""
        self._running = True
        # An Arduino resets when the port opens (DTR) and prints the banner; that reset is ours.
        self._expect_reset = True
        self._banner_event.clear()
        self._reader = threading.Thread(target=self._reader_loop, name="grbl-reader", daemon=True)
        self._reader.start()
        try:
            got = self._banner_event.wait(self._banner_timeout) and self._dead is None
            self._expect_reset = False
            if not got:
                # Boards without auto-reset (or a controller that was already up) say nothing.
                got = self._soft_reset(self._banner_timeout)
            if not got:
                self._check_alive()
                raise self._no_reply(f"no GRBL banner for {2 * self._banner_timeout:.1f} s "
                                     "after open and a soft reset")
            self._known = False  # a fresh controller does not know where the carriage is
            st = self.query_status()
            try:
                self.command("$$")
            except RailError as e:
                log.warning("rail %s: could not read settings: %s", port, e)
            self._check_settings()
            if self.passive:
                return
            if self.cfg.home_on_start:
                self.home()
            elif st["state"].startswith("Alarm") or self._alarm is not None:
                if not self.cfg.unlock_on_start:
                    # Never unlocked behind the user's back: on a real rail a move from an
                    # unknown position can run into an end stop. Moves refuse until then.
                    self._locked = True
                    log.debug("rail %s: controller in alarm, position unknown; %s", port, LOCKED_FIX)
                    return
                log.warning("rail %s: controller in alarm; unlocking without homing "
                            "(rail.unlock_on_start), position unknown", port)
                self.unlock()
            self._send_modal()
        except BaseException:
            self.close()
            raise

    def _check_settings(self) -> None:
        s = self.settings
        spm = s.get(100)
        if spm is not None and abs(spm - self.cfg.steps_per_mm) > 1e-6 * max(1.0, spm):
            log.warning(
                "rail %s: controller $100=%g steps/mm but rail.steps_per_mm is %g: positions "
                "are in the controller's units; fix one of them", self.cfg.port, spm, self.cfg.steps_per_mm,
            )
        travel = s.get(130)
        if travel is not None and self.cfg.soft_limits_mm[1] > travel:
            log.warning("rail %s: rail.soft_limits_mm max %g exceeds the controller travel $130=%g",
                        self.cfg.port, self.cfg.soft_limits_mm[1], travel)

    def _send_modal(self) -> None:
        self.command("G21 G90")  # millimetres, absolute
        self._modal_sent = True

    @property
    def locked(self) -> bool:
        """In alarm since power-up and left so: moves refuse until homed or unlocked."""
        return self._locked

    def unlock(self) -> None:
        """``$X``: clear the alarm lock without homing; the position stays unknown."""
        self.command("$X")
        self._alarm = None
        self._locked = False

    def home(self) -> None:
        # GRBL answers $H only when the cycle is over, so it gets the move timeout.
        self.command("$H", timeout_s=self.cfg.timeout_s)
        self._alarm = None
        self._locked = False
        self._known = True
        self._modal_sent = False
        self.query_status()

    def move_to(self, mm: float, timeout_s: float | None = None) -> float:
        self.check_target(mm)
        self._check_alive()
        if self._locked:
            raise RailLocked(f"rail {self.cfg.port}: controller in alarm since power-up, position "
                             f"unknown; {LOCKED_FIX}, then move again")
        if self._alarm is not None:
            raise RailError(
                f"rail {self.cfg.port}: controller in {describe_alarm(self._alarm)}; "
                "then move again"
            )
        if not self._modal_sent:
            self._send_modal()
        timeout = self.cfg.timeout_s if timeout_s is None else timeout_s
        feed = self.cfg.speed_mm_s * 60.0
        self._target = float(mm)
        self.command(f"G1 X{mm:.3f} F{feed:.1f}")
        # 'ok' only means queued: done is Idle at the target.
        tol = self.tolerance_mm()
        idle_elsewhere_since: float | None = None
        last: dict[str, Any] = {"state": "?", "x": None}

        def step() -> float | None:
            nonlocal idle_elsewhere_since
            st = self.query_status()
            state = st["state"]
            x = self._x_of(st)
            last.update(state=state, x=x)
            if state.startswith("Alarm") or self._alarm is not None:
                code = self._alarm if self._alarm is not None else -1
                raise RailError(f"rail {self.cfg.port}: move to {mm:g} mm stopped by {describe_alarm(code)}")
            if state.startswith("Door"):
                self.stop()
                raise RailError(f"rail {self.cfg.port}: safety door open during the move; close it and move again")
            if state == "Idle" and x is not None and abs(x - mm) <= tol:
                return x
            if state == "Idle":
                # A report taken before the planner started can say Idle; persisting means stuck.
                idle_elsewhere_since = idle_elsewhere_since or time.monotonic()
                if time.monotonic() - idle_elsewhere_since > 0.5:
                    raise RailError(
                        f"rail {self.cfg.port}: stopped at {x} mm instead of {mm:g} mm; check "
                        "$100 steps/mm and the work offset"
                    )
            else:
                idle_elsewhere_since = None
            return None

        def timed_out() -> str:
            return (f"rail {self.cfg.port}: did not reach {mm:g} mm within {timeout:.1f} s "
                    f"(last state {last['state']} at {last['x']} mm); the rail was halted; check "
                    "for a jam, rail.speed_mm_s and rail.timeout_s")

        return self.wait_for(step, timeout, timed_out, self._poll)

    def stop(self) -> None:
        """Feed hold, wait for the hold to complete, then soft reset (flushes the planner)."""
        if self._ser is None or self._dead is not None:
            return
        held = False
        try:
            self._write(FEED_HOLD)
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                state = self.query_status(timeout_s=0.5)["state"]
                if state in ("Hold:0", "Idle") or state.startswith("Alarm"):
                    held = state != "Alarm"
                    break
                time.sleep(self._poll)
        except RailError as e:
            log.warning("rail %s: feed hold not confirmed: %s", self.cfg.port, e)
        try:
            if not self._soft_reset(self._banner_timeout):
                log.warning("rail %s: no banner after soft reset", self.cfg.port)
        except RailError as e:
            log.warning("rail %s: soft reset failed: %s", self.cfg.port, e)
        if not held:
            self._known = False  # reset while moving: GRBL loses position (ALARM:3)
        self._modal_sent = False

    def close(self) -> None:
        self._running = False
        if self._ser is not None and self._dead is None:
            # Wake a move or command waiting in another thread (the pipeline closes the source
            # to unblock capture()): it fails at once instead of after its timeout.
            self._dead = "rail closed"
            self._replies.put(("dead", self._dead))
            self._status_event.set()
            self._banner_event.set()
        ser, self._ser = self._ser, None
        if self._reader is not None:
            self._reader.join(timeout=1.0)
            self._reader = None
        if ser is not None:
            try:
                ser.close()
            except Exception as e:  # closing a vanished port must not mask the real error
                log.debug("rail: close failed: %s", e)

    def status(self) -> RailState:
        st = self.query_status()
        alarm = describe_alarm(self._alarm) if self._alarm is not None else ""
        return RailState(
            backend=self.backend, device=str(self.cfg.port), state=st["state"],
            position_mm=self._x_of(st), position_known=self._known, target_mm=self._target,
            alarm=alarm, extra={"banner": self.banner, "garbage_lines": self.garbage_lines},
        )

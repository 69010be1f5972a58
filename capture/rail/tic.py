"""Pololu Tic stepper-controller rail backend over native USB (pyusb).

The Tic speaks vendor control transfers on endpoint 0: commands with bmRequestType 0x40 (a
32-bit argument split as wValue = low 16 bits, wIndex = high 16 bits) and variable reads with
0xC0/0xA1. It stops the motor by itself when it hears nothing for its command timeout (1 s by
default), so while a move is in progress every poll also sends "reset command timeout" — a
crashed rigd therefore cannot leave the carriage running. Positions are microsteps; the config's
``steps_per_mm`` converts them.
"""

from __future__ import annotations

import errno as errno_mod
import logging
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from capture.rail.base import Rail, RailConfig, RailError, RailState

log = logging.getLogger("rigd.capture.rail.tic")

TIC_VENDOR = 0x1FFB
TIC_PRODUCTS = {0x00B3: "T825", 0x00B5: "T834", 0x00BD: "T500", 0x00C3: "N825",
                0x00C9: "T249", 0x00CB: "36v4"}

CMD_SET_TARGET_POSITION = 0xE0
CMD_SET_TARGET_VELOCITY = 0xE3
CMD_HALT_AND_SET_POSITION = 0xEC
CMD_HALT_AND_HOLD = 0x89
CMD_GO_HOME = 0x97
CMD_RESET_COMMAND_TIMEOUT = 0x8C
CMD_DEENERGIZE = 0x86
CMD_ENERGIZE = 0x85
CMD_EXIT_SAFE_START = 0x83
CMD_ENTER_SAFE_START = 0x8F
CMD_RESET = 0xB0
CMD_CLEAR_DRIVER_ERROR = 0x8A
CMD_SET_MAX_SPEED = 0xE6  # microsteps per 10 000 s (RAM only: no EEPROM wear)
CMD_SET_MAX_ACCEL = 0xEA  # microsteps per 100 s²
CMD_SET_MAX_DECEL = 0xE9
CMD_GET_VARIABLE = 0xA1

VARIABLES_SIZE = 0x55

OPERATION_STATES = {0: "reset", 2: "de-energized", 4: "soft error", 6: "waiting for ERR line",
                    8: "starting up", 10: "normal"}

# error status bit → (meaning, what to do)
ERROR_BITS = {
    0: ("intentionally de-energized", "it energizes again on the next move"),
    1: ("motor driver error", "check the motor wiring and current limit, then power-cycle"),
    2: ("low VIN", "check the motor power supply"),
    3: ("kill switch active", "release the kill switch"),
    4: ("required input invalid", "check the Tic's control-mode settings"),
    5: ("serial error", "check the Tic's serial settings"),
    6: ("command timeout", "the host stopped talking; move again"),
    7: ("safe start violation", "rigd exits safe start on open; check the Tic's safe-start settings"),
    8: ("ERR line high", "something pulls the ERR pin high"),
}
# Errors that stop the motor (bit 0 is our own de-energize, not a fault).
_FAULT_MASK = sum(1 << b for b in ERROR_BITS if b != 0)


def describe_errors(status: int) -> str:
    parts = [f"{ERROR_BITS[b][0]} ({ERROR_BITS[b][1]})" for b in sorted(ERROR_BITS) if status >> b & 1]
    unknown = status & ~sum(1 << b for b in ERROR_BITS)
    if unknown:
        parts.append(f"unknown error bits 0x{unknown:x}")
    return "; ".join(parts) or "none"


@dataclass
class TicVariables:
    """The Tic's variable block (little-endian), the fields a rail needs."""

    operation_state: int
    energized: bool
    position_uncertain: bool
    forward_limit: bool
    reverse_limit: bool
    homing_active: bool
    error_status: int
    errors_occurred: int
    target_position: int
    target_velocity: int
    current_position: int
    current_velocity: int

    @property
    def state_name(self) -> str:
        return OPERATION_STATES.get(self.operation_state, f"state {self.operation_state}")


def parse_variables(data: bytes) -> TicVariables:
    """Decode a variable block read from offset 0 (at least 0x2A bytes)."""
    if len(data) < 0x2A:
        raise RailError(f"Tic variable block too short: expected ≥ 42 bytes, got {len(data)}")
    op, flags = data[0], data[1]
    (err,) = struct.unpack_from("<H", data, 0x02)
    (occ,) = struct.unpack_from("<I", data, 0x04)
    tpos, tvel = struct.unpack_from("<ii", data, 0x0A)
    cpos, cvel = struct.unpack_from("<ii", data, 0x22)
    return TicVariables(op, bool(flags & 1), bool(flags & 2), bool(flags & 4), bool(flags & 8),
                        bool(flags & 16), err, occ, tpos, tvel, cpos, cvel)


def split32(value: int) -> tuple[int, int]:
    """A signed or unsigned 32-bit value → (wValue, wIndex) (two's complement)."""
    v = value & 0xFFFFFFFF
    return v & 0xFFFF, v >> 16


def _usb_advice(e: Exception) -> str:
    code = getattr(e, "errno", None)
    text = str(e)
    # pyusb hides EACCES on string reads behind "The device has no langid (permission issue, …)".
    if code == errno_mod.EACCES or "Access denied" in text or "permission" in text.lower():
        return ("permission denied: install systemd/99-rigd.rules (Tic rule: vendor 1ffb, group "
                "dialout), add the user to dialout, and re-plug the Tic")
    if code == errno_mod.ENODEV or "No such device" in text:
        return "the Tic disconnected (cable, power); position is unknown: reopen and home"
    if code == errno_mod.ETIMEDOUT or "timed out" in text.lower():
        return "the Tic did not answer in time (USB trouble?)"
    return text


class TicRail(Rail):
    """A Pololu Tic driving the rail's stepper.

    Args:
        cfg: rail config (serial_number, steps_per_mm = microsteps per mm, speed, accel, limits).
        backend: a pyusb backend (tests hand in a fake ``usb.backend.IBackend``); None = libusb.
        find: seam for ``usb.core.find``.
        poll_s: variable polling interval while moving (also the command-timeout keep-alive).
        passive: open only to look (``rigd rail status``): no speed settings, no energizing,
            and close() leaves the motor as it was.
    """

    backend = "tic"

    def __init__(self, cfg: RailConfig, *, backend: Any = None, find: Callable[..., Any] | None = None,
                 poll_s: float = 0.02, usb_timeout_ms: int = 500, passive: bool = False):
        super().__init__(cfg)
        self.passive = passive
        self._usb_backend = backend
        self._find = find
        self._poll = poll_s
        self._timeout_ms = usb_timeout_ms
        self._dev: Any = None
        self._vars: TicVariables | None = None
        self._target: float | None = None
        self._lost = False
        self.product = ""
        self.serial = ""

    @property
    def position_known(self) -> bool:
        v = self._vars
        return v is not None and not v.position_uncertain and not self._lost

    @property
    def position_mm(self) -> float | None:
        return None if self._vars is None else self._vars.current_position / self.cfg.steps_per_mm

    @property
    def _name(self) -> str:
        return f"Tic {self.product} {self.serial}".strip() if self._dev is not None else "Tic"

    # ---- USB ---------------------------------------------------------------------------
    def _locate(self) -> Any:
        import usb.core

        find = self._find or usb.core.find
        try:
            devices = list(find(find_all=True, idVendor=TIC_VENDOR, backend=self._usb_backend))
        except usb.core.NoBackendError:
            raise RailError(
                "pyusb has no USB backend: install libusb-1.0 (apt install libusb-1.0-0) to use a Tic rail"
            ) from None
        tics = [d for d in devices if d.idProduct in TIC_PRODUCTS]
        if not tics:
            raise RailError(
                "no Pololu Tic found on USB (vendor 1ffb); check the cable and power, and "
                "`rigd devices` for what is connected"
            )
        serials: dict[str, Any] = {}
        for d in tics:
            try:
                serials[str(d.serial_number)] = d
            except (usb.core.USBError, ValueError) as e:
                raise RailError(f"Tic {TIC_PRODUCTS[d.idProduct]}: cannot read its serial number: "
                                f"{_usb_advice(e)}") from None
        want = self.cfg.serial_number
        if want:
            if want not in serials:
                raise RailError(
                    f"Tic with serial number {want!r} not found; found {sorted(serials)}: fix "
                    "rail.serial_number (`rigd devices` lists them)"
                )
            return serials[want]
        if len(serials) > 1:
            raise RailError(f"several Tics found {sorted(serials)}: set rail.serial_number to pick one")
        return next(iter(serials.values()))

    def _command(self, code: int, value: int = 0) -> None:
        import usb.core

        if self._dev is None:
            raise RailError("Tic rail: not open; call open() first")
        lo, hi = split32(value)
        try:
            self._dev.ctrl_transfer(0x40, code, lo, hi, None, self._timeout_ms)
        except usb.core.USBError as e:
            self._on_usb_error(e)

    def _on_usb_error(self, e: Exception) -> None:
        if getattr(e, "errno", None) == errno_mod.ENODEV or "No such device" in str(e):
            self._lost = True
        raise RailError(f"{self._name}: {_usb_advice(e)}") from None

    def read_variables(self) -> TicVariables:
        import usb.core

        if self._dev is None:
            raise RailError("Tic rail: not open; call open() first")
        try:
            data = self._dev.ctrl_transfer(0xC0, CMD_GET_VARIABLE, 0, 0, VARIABLES_SIZE, self._timeout_ms)
        except usb.core.USBError as e:
            self._on_usb_error(e)
        self._vars = parse_variables(bytes(data))
        return self._vars

    # ---- Rail interface --------------------------------------------------------------
    def open(self) -> None:
        import usb.core

        if self._dev is not None:
            return
        dev = self._locate()
        self.product = TIC_PRODUCTS[dev.idProduct]
        self.serial = str(dev.serial_number)
        self._dev = dev
        self._lost = False
        if self.passive:
            self.read_variables()
            return
        try:
            spm = self.cfg.steps_per_mm
            self._command(CMD_SET_MAX_SPEED, int(round(self.cfg.speed_mm_s * spm * 10_000)))
            accel = int(round(self.cfg.accel_mm_s2 * spm * 100))
            self._command(CMD_SET_MAX_ACCEL, accel)
            self._command(CMD_SET_MAX_DECEL, accel)
            self._energize()
            v = self.read_variables()
            if v.error_status & _FAULT_MASK:
                raise RailError(f"{self._name}: controller reports {describe_errors(v.error_status)}")
            if self.cfg.home_on_start:
                self.home()
        except BaseException:
            try:
                self.close()
            except (RailError, usb.core.USBError):
                pass
            raise

    def _energize(self) -> None:
        self._command(CMD_ENERGIZE)
        self._command(CMD_EXIT_SAFE_START)

    def _wait(self, done: Callable[[TicVariables], bool], what: str, timeout: float) -> TicVariables:
        last: list[TicVariables] = []

        def step() -> TicVariables | None:
            # The keep-alive: the Tic halts by itself if this stops arriving.
            self._command(CMD_RESET_COMMAND_TIMEOUT)
            v = self.read_variables()
            last[:] = [v]
            if v.error_status & _FAULT_MASK:
                self.stop()
                raise RailError(f"{self._name}: {what} stopped: {describe_errors(v.error_status)}")
            return v if done(v) else None

        def timed_out() -> str:
            v = last[0]
            return (f"{self._name}: {what} not finished within {timeout:.1f} s (at "
                    f"{v.current_position / self.cfg.steps_per_mm:.3f} mm, {v.state_name}); the rail "
                    "was halted and de-energized; check for a jam, rail.speed_mm_s and rail.timeout_s")

        return self.wait_for(step, timeout, timed_out, self._poll)

    def home(self) -> None:
        v = self.read_variables()
        if not v.energized:
            self._energize()
        self._command(CMD_GO_HOME, 0)  # 0 = towards the reverse limit
        time.sleep(self._poll)
        self._wait(lambda s: not s.homing_active and not s.position_uncertain, "homing", self.cfg.timeout_s)
        self._lost = False

    def move_to(self, mm: float, timeout_s: float | None = None) -> float:
        self.check_target(mm)
        v = self.read_variables()
        if not v.energized or v.operation_state != 10:
            self._energize()
        steps = int(round(mm * self.cfg.steps_per_mm))
        self._target = float(mm)
        self._command(CMD_SET_TARGET_POSITION, steps)
        timeout = self.cfg.timeout_s if timeout_s is None else timeout_s
        v = self._wait(lambda s: s.current_position == steps and s.current_velocity == 0,
                       f"move to {mm:g} mm", timeout)
        return v.current_position / self.cfg.steps_per_mm

    def stop(self) -> None:
        import usb.core

        if self._dev is None:
            return
        for code in (CMD_HALT_AND_HOLD, CMD_DEENERGIZE):
            try:
                self._dev.ctrl_transfer(0x40, code, 0, 0, None, self._timeout_ms)
            except usb.core.USBError as e:
                log.warning("%s: stop command 0x%02x failed: %s", self._name, code, _usb_advice(e))
                return

    def close(self) -> None:
        if self._dev is None:
            return
        try:
            if not self.passive:
                self.stop()
        finally:
            import usb.util

            try:
                usb.util.dispose_resources(self._dev)
            except Exception as e:  # a vanished device must not mask the real error
                log.debug("tic: dispose failed: %s", e)
            self._dev = None

    def status(self) -> RailState:
        v = self.read_variables()
        return RailState(
            backend=self.backend, device=self._name, state=v.state_name,
            position_mm=v.current_position / self.cfg.steps_per_mm, position_known=self.position_known,
            target_mm=self._target,
            alarm="" if not v.error_status & _FAULT_MASK else describe_errors(v.error_status),
            extra={"energized": v.energized, "velocity_steps_s": v.current_velocity / 10_000},
        )

"""A fake pyusb backend with simulated Pololu Tic controllers.

``FakeUsbBackend`` subclasses ``usb.backend.IBackend`` and is handed to
``usb.core.find(backend=...)``, so pyusb's real Device, descriptor and control-transfer code runs
on top of it. Each ``FakeTic`` implements the vendor requests a rail uses (commands 0x40, get
variables 0xC0/0xA1) plus the standard string-descriptor reads behind ``dev.serial_number``, and
moves its motor in real time at the commanded max speed.

Faults (attributes): ``stall_at`` (position where the motor stops short, a jam), ``fault_at``
(error-status bits raised when the position passes a value), ``unplug_at`` (position at which
every later transfer fails with ENODEV), ``open_errno`` (open fails, e.g. EACCES).
"""

from __future__ import annotations

import errno
import struct
import time

import usb.backend
import usb.core

from capture.rail import tic as T


class _Descriptor:
    def __init__(self, product: int, address: int):
        self.bLength, self.bDescriptorType, self.bcdUSB = 18, 1, 0x0200
        self.bDeviceClass = self.bDeviceSubClass = self.bDeviceProtocol = 0xEF
        self.bMaxPacketSize0 = 64
        self.idVendor, self.idProduct, self.bcdDevice = T.TIC_VENDOR, product, 0x0100
        self.iManufacturer, self.iProduct, self.iSerialNumber = 1, 2, 3
        self.bNumConfigurations = 1
        self.address, self.bus, self.port_number, self.port_numbers, self.speed = address, 1, address, None, None


class FakeTic:
    def __init__(self, serial: str = "00123456", product: int = 0x00B5, address: int = 5,
                 command_timeout_s: float = 1.0, homing_time_s: float = 0.05):
        self.desc = _Descriptor(product, address)
        self.strings = {1: "Pololu Corporation", 2: f"Tic {T.TIC_PRODUCTS.get(product, '?')}", 3: serial}
        self.position = 0
        self.target = 0
        self.max_speed = 2_000_000  # microsteps per 10 000 s
        self.energized = False
        self.safe_start = True
        self.uncertain = True
        self.errors = 1  # bit 0: intentionally de-energized (power-up)
        self.errors_occurred = 0
        self.command_timeout_s = command_timeout_s
        self.homing_time_s = homing_time_s
        self.homing_until: float | None = None
        self.commands: list[tuple[int, int]] = []
        self.stall_at: int | None = None
        self.fault_at: tuple[int, int] | None = None  # (position, error bits)
        self.unplug_at: int | None = None
        self.unplugged = False
        self.open_errno: int | None = None
        self._last_keepalive = time.monotonic()
        self._last = time.monotonic()

    # ---- physics ---------------------------------------------------------------------
    @property
    def velocity(self) -> int:
        return 0 if self.position == self.target or not self._can_move() else self.max_speed

    def _can_move(self) -> bool:
        return self.energized and not self.safe_start and not (self.errors & ~1) and self.homing_until is None

    def advance(self) -> None:
        now = time.monotonic()
        dt, self._last = now - self._last, now
        if self.homing_until is not None and now >= self.homing_until:
            self.homing_until = None
            self.position = self.target = 0
            self.uncertain = False
        moving = self.position != self.target and self._can_move()
        if moving and now - self._last_keepalive > self.command_timeout_s:
            self.errors |= 1 << 6  # command timeout: the Tic stops by itself
            self.errors_occurred |= 1 << 6
            return
        if not moving:
            return
        step = max(1, int(self.max_speed / 10_000 * dt))
        d = self.target - self.position
        new = self.target if abs(d) <= step else self.position + (step if d > 0 else -step)
        lo, hi = sorted((self.position, new))
        if self.unplug_at is not None and lo <= self.unplug_at <= hi:
            self.unplugged = True
            return
        if self.fault_at is not None and lo <= self.fault_at[0] <= hi:
            self.position = self.fault_at[0]
            self.errors |= self.fault_at[1]
            self.errors_occurred |= self.fault_at[1]
            self.fault_at = None
            return
        if self.stall_at is not None and lo <= self.stall_at <= hi:
            new = self.stall_at
        self.position = new

    def variables(self) -> bytes:
        op = 10 if self.energized and not (self.errors & ~1) else (2 if not self.energized else 4)
        flags = (1 if self.energized else 0) | (2 if self.uncertain else 0) | (16 if self.homing_until else 0)
        vel = self.velocity
        buf = bytearray(T.VARIABLES_SIZE)
        buf[0], buf[1] = op, flags
        struct.pack_into("<H", buf, 0x02, self.errors)
        struct.pack_into("<I", buf, 0x04, self.errors_occurred)
        struct.pack_into("<ii", buf, 0x0A, self.target, 0)
        struct.pack_into("<ii", buf, 0x22, self.position, vel)
        return bytes(buf)

    def command(self, code: int, value: int) -> None:
        self.commands.append((code, value))
        signed = value - (1 << 32) if value & 0x80000000 else value
        if code == T.CMD_SET_TARGET_POSITION:
            if self.safe_start:
                self.errors |= 1 << 7
            self.target = signed
        elif code == T.CMD_ENERGIZE:
            self.energized = True
            self.errors &= ~1
        elif code == T.CMD_DEENERGIZE:
            self.energized = False
            self.uncertain = True  # a de-energized motor can be pushed: position no longer trusted
            self.errors |= 1
            self.target = self.position
        elif code == T.CMD_EXIT_SAFE_START:
            self.safe_start = False
            self.errors &= ~(1 << 7)
        elif code == T.CMD_HALT_AND_HOLD:
            self.target = self.position
        elif code == T.CMD_HALT_AND_SET_POSITION:
            self.position = self.target = signed
            self.uncertain = False
        elif code == T.CMD_RESET_COMMAND_TIMEOUT:
            self._last_keepalive = time.monotonic()
            self.errors &= ~(1 << 6)
        elif code == T.CMD_GO_HOME:
            self.homing_until = time.monotonic() + self.homing_time_s
        elif code == T.CMD_SET_MAX_SPEED:
            self.max_speed = value
        elif code in (T.CMD_SET_MAX_ACCEL, T.CMD_SET_MAX_DECEL):
            pass
        else:
            raise usb.core.USBError("Pipe error", errno=errno.EPIPE)


class FakeUsbBackend(usb.backend.IBackend):
    """pyusb backend over a list of FakeTic devices."""

    def __init__(self, devices: list[FakeTic]):
        super().__init__()
        self.devices = devices

    def enumerate_devices(self):
        return iter([d for d in self.devices if not d.unplugged])

    def get_device_descriptor(self, dev):
        return dev.desc

    def open_device(self, dev):
        if dev.open_errno is not None:
            raise usb.core.USBError("Access denied (insufficient permissions)", errno=dev.open_errno)
        return dev

    def close_device(self, dev_handle):
        pass

    def ctrl_transfer(self, dev_handle, bmRequestType, bRequest, wValue, wIndex, data, timeout):
        dev: FakeTic = dev_handle
        dev.advance()
        if dev.unplugged:
            raise usb.core.USBError("No such device (it may have been disconnected)", errno=errno.ENODEV)
        if bmRequestType == 0x80 and bRequest == 6 and wValue >> 8 == 3:  # GET_DESCRIPTOR string
            index = wValue & 0xFF
            if index == 0:
                payload = bytes([4, 3, 0x09, 0x04])  # LANGID en-US
            else:
                text = dev.strings[index].encode("utf-16-le")
                payload = bytes([2 + len(text), 3]) + text
            n = min(len(data), len(payload))
            data[:n] = type(data)("B", payload[:n])
            return n
        if bmRequestType == 0x40:
            dev.command(bRequest, wValue | (wIndex << 16))
            return 0
        if bmRequestType == 0xC0 and bRequest == T.CMD_GET_VARIABLE:
            block = dev.variables()[wIndex:]
            n = min(len(data), len(block))
            data[:n] = type(data)("B", block[:n])
            return n
        raise usb.core.USBError("Pipe error", errno=errno.EPIPE)

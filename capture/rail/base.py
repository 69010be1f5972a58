"""The linear-rail interface shared by the GRBL and Tic backends.

Positions are in millimetres along the rail axis in the controller's work coordinates. A rail
knows whether its position is trustworthy: after power-up, an alarm, a reset while moving or a
lost connection it is *unknown* until the rail is homed (``position_known`` False). Moves are
still allowed then (a moving-eye rig needs only the distances between stops), but status says so.
"""

from __future__ import annotations

import abc
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, TypeVar

from rig.configfile import NON_NEGATIVE, POSITIVE, setting
from rig.errors import ConfigError, DeviceError

T = TypeVar("T")


@dataclass
class RailConfig:
    """The linear rail of a moving-eye rig (the rig file's ``rail:``). Units: mm, s."""

    backend: Literal["grbl", "tic"] = "grbl"
    port: str | None = None  # serial device or a pyserial URL (grbl)
    serial_number: str | None = None  # USB serial number (tic)
    baudrate: int = setting(115200, POSITIVE)
    steps_per_mm: float = setting(80.0, POSITIVE)
    stops_mm: list[float] = setting(
        check=(lambda v: len(v) >= 2, "a list of at least two stop positions"),
        factory=lambda: [0.0, 40.0, 80.0])
    speed_mm_s: float = setting(20.0, POSITIVE)
    accel_mm_s2: float = setting(100.0, POSITIVE)
    settle_s: float = setting(0.3, NON_NEGATIVE)
    soft_limits_mm: list[float] = setting(
        check=(lambda v: len(v) == 2 and v[0] < v[1], "[min, max] with min < max"),
        factory=lambda: [0.0, 300.0])
    home_on_start: bool = False
    # A controller that boots in alarm is left locked (moves refuse: home or unlock first)
    # unless this says the carriage is known to be where GRBL thinks: then `$X` at start-up.
    unlock_on_start: bool = False
    timeout_s: float = setting(30.0, POSITIVE)


class RailError(DeviceError):
    """The rail controller refused, faulted, timed out or vanished; the message says what to do."""


class RailLocked(RailError):
    """The controller is in alarm with the position unknown: a person must home or unlock it.
    Retrying (reopening) does not help, so the daemon does not."""

    retryable = False


LOCKED_FIX = ("home the rail (`rigd rail home`) or unlock it (`rigd rail unlock`) if you know "
              "where it is")


@dataclass
class RailState:
    """A snapshot of the rail.

    state: controller state in its own words (GRBL: Idle, Run, Hold:0, Alarm …; Tic: normal,
        de-energized …); position_mm: where it is (None when it cannot be read);
    position_known: False until homed after power-up/alarm/reset-while-moving;
    target_mm: the last commanded target; alarm: the active alarm/error, in words ('' if none).
    """

    backend: str
    device: str
    state: str
    position_mm: float | None
    position_known: bool
    target_mm: float | None = None
    alarm: str = ""
    extra: dict = field(default_factory=dict)

    def describe(self) -> str:
        pos = "?" if self.position_mm is None else f"{self.position_mm:.3f} mm"
        known = "known" if self.position_known else "UNKNOWN (home the rail)"
        s = f"{self.backend} rail on {self.device}: {self.state}, position {pos} ({known})"
        if self.target_mm is not None:
            s += f", target {self.target_mm:.3f} mm"
        if self.alarm:
            s += f", alarm: {self.alarm}"
        return s


class Rail(abc.ABC):
    """One linear axis. Use as a context manager or call open()/close()."""

    backend = "abstract"

    def __init__(self, cfg: RailConfig):
        self.cfg = cfg

    @abc.abstractmethod
    def open(self) -> None:
        """Connect, bring the controller to a ready state (unlock or home per config)."""

    @abc.abstractmethod
    def home(self) -> None:
        """Run the homing cycle; afterwards the position is known."""

    @abc.abstractmethod
    def move_to(self, mm: float, timeout_s: float | None = None) -> float:
        """Move to ``mm`` (absolute) and block until the rail reports it is there and still.
        Returns the position it reports. On timeout the rail is halted and RailError raised."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Halt now (decelerate, then make the controller safe). Never raises for a dead link."""

    def wait_for(self, step: Callable[[], T | None], timeout_s: float, timed_out: Callable[[], str],
                 poll_s: float) -> T:
        """The wait of a motion: call ``step()`` every ``poll_s`` s until it returns a result (it
        raises itself for a fault); past ``timeout_s`` halt the rail and raise RailError with
        the text ``timed_out()`` (which may name the last state ``step`` saw)."""
        start = time.monotonic()
        while True:
            result = step()
            if result is not None:
                return result
            if time.monotonic() - start > timeout_s:
                self.stop()
                raise RailError(timed_out())
            time.sleep(poll_s)

    @abc.abstractmethod
    def close(self) -> None:
        """Release the controller. Safe to call twice."""

    @abc.abstractmethod
    def status(self) -> RailState:
        """Ask the controller for its state and position."""

    @property
    @abc.abstractmethod
    def position_mm(self) -> float | None:
        """Last reported position (mm), None before the first report."""

    @property
    @abc.abstractmethod
    def position_known(self) -> bool:
        """Whether the position is referenced (homed) and was not lost since."""

    def check_target(self, mm: float) -> None:
        """Soft limits from the config, checked before anything is sent."""
        lo, hi = self.cfg.soft_limits_mm
        if not isinstance(mm, (int, float)) or mm != mm:
            raise ConfigError(f"rail target: expected a number of mm, got {mm!r}")
        if not lo <= mm <= hi:
            raise ConfigError(
                f"rail target {mm:g} mm: outside rail.soft_limits_mm [{lo:g}, {hi:g}]; "
                "pick a position inside them or widen the limits in the rig file"
            )

    def tolerance_mm(self) -> float:
        """How close counts as 'at the target': half a step, at least 1 µm."""
        return max(0.5 / self.cfg.steps_per_mm, 0.001)

    def __enter__(self) -> Rail:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

"""The linear-rail interface shared by the GRBL and Tic backends.

Positions are in millimetres along the rail axis in the controller's work coordinates. A rail
knows whether its position is trustworthy: after power-up, an alarm, a reset while moving or a
lost connection it is *unknown* until the rail is homed (``position_known`` False). Moves are
still allowed then (a moving-eye rig needs only the distances between stops), but status says so.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field

from rig.config import RailConfig
from rig.errors import ConfigError, DeviceError


class RailError(DeviceError):
    """The rail controller refused, faulted, timed out or vanished; the message says what to do."""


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

"""The rig-source interface: anything that yields Multiviews (sim, multi-eye, moving-eye, replay).

Each rig kind implements :class:`RigSource`; :func:`capture.factory.make_source` builds the one
a rig file describes (:class:`RigSpec`). Device I/O stays behind this seam: the rest of the
program only ever sees Multiviews.
"""

from __future__ import annotations

import abc
from typing import Protocol

from capture.camera import CameraConfig
from capture.multiview import Multiview
from capture.rail.base import RailConfig
from capture.sim.config import SimConfig


class WorkingSize(Protocol):
    """The rectified working size (px) — the rig file's ``rectify`` section."""

    width: int
    height: int


class RigSpec(Protocol):
    """What capture reads of a rig file (:class:`rig.app.config.RigConfig` has these fields):
    the kind, the cameras, the rail, the sim and the working size."""

    kind: str
    name: str
    cameras: dict[str, CameraConfig]
    rail: RailConfig | None
    sim: SimConfig
    baseline_m: float
    max_skew_s: float | None
    rectify: WorkingSize


class GrabbedSet(Protocol):
    """A synchronized set grabbed but not decoded yet (:meth:`RigSource.grab_set`)."""

    seq: int
    timestamps_ns: dict[str, int]

    @property
    def skew_ns(self) -> int: ...


class RigSource(abc.ABC):
    """A source of synchronized view sets. Use as a context manager or call open()/close()."""

    kind: str = "abstract"

    @abc.abstractmethod
    def open(self) -> None:
        """Open devices; raise DeviceError with advice when one is missing or refuses."""

    @abc.abstractmethod
    def capture(self) -> Multiview:
        """Block until the next complete view set and return it (raw unless the source is ideal)."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release devices. Safe to call twice."""

    def grab_set(self) -> GrabbedSet | Multiview:
        """Block until the next complete view set, leaving it undecoded where the source can
        (the multi-eye rig keeps the cameras' JPEG bytes); :meth:`decode_set` turns it into a
        Multiview. A set nobody decodes costs no decode. Default: :meth:`capture`."""
        return self.capture()

    def decode_set(self, grabbed: GrabbedSet | Multiview, scale: int = 1) -> Multiview:
        """The Multiview of a :meth:`grab_set` result, decoded at 1/``scale`` (1, 2 or 4) of the
        raw size where the source decodes (a decoded set is returned as it is)."""
        return grabbed  # type: ignore[return-value]

    def stats(self) -> dict[str, float]:
        """Counters for logs and the viewer (grabbed, dropped, reconnects, skew …)."""
        return {}

    @property
    def rectified(self) -> bool:
        """True when capture() already returns rectified views (the ideal sim)."""
        return False

    def __enter__(self) -> RigSource:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

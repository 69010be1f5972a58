"""The rig-source interface: anything that yields Multiviews (sim, multi-eye, moving-eye).

Each rig kind implements :class:`RigSource`; :func:`make_source` builds the one a
:class:`rig.config.RigConfig` describes. Device I/O stays behind this seam: the rest of the
program only ever sees Multiviews.
"""

from __future__ import annotations

import abc
from typing import TYPE_CHECKING

from capture.multiview import Multiview

if TYPE_CHECKING:
    from rig.config import RigConfig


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


def sim_config(cfg: RigConfig, **overrides):
    """The sim rig's SimConfig for a rig file (``overrides`` replace fields, e.g. output="raw")."""
    from capture.sim import SimConfig

    s = cfg.sim
    fields = dict(
        width=cfg.rectify.width,
        height=cfg.rectify.height,
        views=tuple(s.views),
        baseline_m=s.baseline_m,
        focal_px=s.focal_px,
        fps=s.fps,
        output=s.output,
        seed=s.seed,
        min_depth_m=s.min_depth_m,
        max_depth_m=s.max_depth_m,
        n_surfaces=s.n_surfaces,
        drift_m_per_s=s.drift_m_per_s,
        relayout_every=s.relayout_every,
        raw_width=s.raw_width,
        raw_height=s.raw_height,
        supersample=s.supersample,
    )
    fields.update(overrides)
    return SimConfig(**fields)


class SimSource(RigSource):
    """The built-in simulated rig behind the RigSource interface."""

    kind = "sim"

    def __init__(self, cfg: RigConfig, **overrides):
        """``overrides`` replace SimConfig fields of the rig file (see :func:`sim_config`)."""
        from capture.sim import SimRig

        self._sim_cfg = sim_config(cfg, **overrides)
        self._rig_cls = SimRig
        self.rig = None
        self.captured = 0

    def open(self) -> None:
        self.rig = self._rig_cls(self._sim_cfg)

    def capture(self) -> Multiview:
        if self.rig is None:
            self.open()
        mv = self.rig.capture()
        mv.seq = self.captured
        self.captured += 1
        return mv

    def close(self) -> None:
        self.rig = None

    def stats(self) -> dict[str, float]:
        return {"captured": float(self.captured)}

    @property
    def rectified(self) -> bool:
        return self._sim_cfg.output == "ideal"


def make_source(cfg: RigConfig) -> RigSource:
    """Build the source for ``cfg.kind`` (imports device code only when it is needed)."""
    if cfg.kind == "sim":
        return SimSource(cfg)
    if cfg.kind == "multi-eye":
        from capture.multieye import MultiEyeRig

        return MultiEyeRig.from_config(cfg)
    if cfg.kind == "moving-eye":
        from capture.movingeye import MovingEyeRig

        return MovingEyeRig.from_config(cfg)
    raise ValueError(f"unknown rig kind {cfg.kind!r}")  # config validation makes this unreachable

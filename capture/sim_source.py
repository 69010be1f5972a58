"""The built-in simulated rig (:class:`capture.sim.SimRig`) behind the RigSource interface."""

from __future__ import annotations

import dataclasses

from capture.multiview import Multiview
from capture.sim.config import SimConfig
from capture.source import RigSource


class SimSource(RigSource):
    """The sim rig as a source; ``overrides`` replace fields of ``cfg`` (e.g. ``output="raw"``)."""

    kind = "sim"

    def __init__(self, cfg: SimConfig, **overrides):
        self.sim_cfg = dataclasses.replace(cfg, **overrides) if overrides else cfg
        self.rig = None
        self.captured = 0

    def open(self) -> None:
        from capture.sim import SimRig

        self.rig = SimRig(self.sim_cfg)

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
        return self.sim_cfg.output == "ideal"

"""Build the source a rig file describes (apart from the interface, so that the backends may
import :mod:`capture.source` without a circle)."""

from __future__ import annotations

import dataclasses

from capture.pacing import PacedSource
from capture.sim_source import SimSource
from capture.source import RigSource, RigSpec


def sim_config(spec: RigSpec, **overrides):
    """The rig's SimConfig, rendering ideal views straight at the working size
    (``rectify.width × rectify.height``); ``overrides`` replace fields (e.g. ``output="raw"``)."""
    return dataclasses.replace(spec.sim, width=spec.rectify.width, height=spec.rectify.height,
                               **overrides)


def make_source(spec: RigSpec, *, paced: bool = True) -> RigSource:
    """The source for ``spec.kind`` (device code is imported only when it is needed). The sim
    is paced at ``sim.fps`` unless ``paced`` is False (then it renders as fast as asked)."""
    if spec.kind == "sim":
        src = SimSource(sim_config(spec))
        return PacedSource(src, spec.sim.fps) if paced else src
    if spec.kind == "multi-eye":
        from capture.multieye import MultiEyeRig

        return MultiEyeRig.from_config(spec)
    if spec.kind == "moving-eye":
        from capture.movingeye import MovingEyeRig

        return MovingEyeRig.from_config(spec)
    raise ValueError(f"unknown rig kind {spec.kind!r}")  # config validation makes this unreachable

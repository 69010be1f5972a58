"""Build the rail backend a rig file's ``rail:`` section names."""

from __future__ import annotations

from capture.rail.base import Rail, RailConfig
from rig.errors import ConfigError


def make_rail(cfg: RailConfig, **kwargs) -> Rail:
    """Build the backend ``cfg.backend`` names (not opened). ``kwargs`` go to the backend
    (test seams: ``serial_factory`` for grbl, ``backend``/``find`` for tic)."""
    if cfg.backend == "grbl":
        from capture.rail.grbl import GrblRail

        return GrblRail(cfg, **kwargs)
    if cfg.backend == "tic":
        from capture.rail.tic import TicRail

        return TicRail(cfg, **kwargs)
    raise ConfigError(f"rail.backend: expected 'grbl' or 'tic', got {cfg.backend!r}")

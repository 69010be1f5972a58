"""Typed configuration of the simulated multiscopic rig, validated on construction."""

from __future__ import annotations

import math
from dataclasses import dataclass

from rig.errors import ConfigError

#: Unit offset of each view's camera centre from the center camera, in baselines
#: (world = ideal center camera: x right, y down, z forward).
VIEW_OFFSETS: dict[str, tuple[float, float]] = {
    "left": (-1.0, 0.0),
    "center": (0.0, 0.0),
    "right": (1.0, 0.0),
    "top": (0.0, -1.0),
    "bottom": (0.0, 1.0),
}

OUTPUTS = ("ideal", "raw")


@dataclass
class SimConfig:
    """Simulated rig.

    width, height: ideal (rectified working) image size, px.
    views: camera names; ``("left", "center", "right", "top", "bottom")`` is a cross.
    baseline_m: spacing between neighbouring cameras (m), equal for all.
    focal_px: ideal (rectified) focal length at ``width``×``height`` (px).
    min_depth_m, max_depth_m: depth range of the scene (m); the background sits near max_depth,
        so the default disparity range is about ``f·b/Z`` ≈ 45 … 3 px.
    n_surfaces: textured planar surfaces in front of the background plane.
    fps: live rate; ``capture()`` advances scene time by ``1/fps`` s.
    drift_m_per_s: peak speed of each surface's (oscillating) drift, m/s.
    output: ``"ideal"`` (rectified, exact ground truth) or ``"raw"`` (through the raw cameras).
    raw_width, raw_height: raw sensor size (px).
    seed: everything random (layouts, textures, raw camera errors) derives from it.
    relayout_every: ``capture()`` draws a fresh layout after this many captures (0 = never).
    supersample: anti-aliasing factor per axis (colour is rendered at this scale, box-filtered).
    """

    width: int = 640
    height: int = 480
    views: tuple[str, ...] = ("left", "center", "right")
    baseline_m: float = 0.04
    focal_px: float = 560.0
    min_depth_m: float = 0.5
    max_depth_m: float = 8.0
    n_surfaces: int = 6
    fps: float = 10.0
    drift_m_per_s: float = 0.05
    output: str = "ideal"
    raw_width: int = 960
    raw_height: int = 540
    seed: int = 0
    relayout_every: int = 50
    supersample: int = 2

    def __post_init__(self) -> None:
        self.views = tuple(self.views)
        validate(self)


def _positive_int(cfg: SimConfig, name: str, lo: int = 1, hi: int = 16384) -> None:
    value = getattr(cfg, name)
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ConfigError(f"sim.{name}: expected an integer in [{lo}, {hi}], got {value!r}")


def _positive_float(cfg: SimConfig, name: str, allow_zero: bool = False) -> None:
    value = getattr(cfg, name)
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value < 0 or (value == 0 and not allow_zero):
        kind = "a non-negative" if allow_zero else "a positive"
        raise ConfigError(f"sim.{name}: expected {kind} number, got {value!r}")


def validate(cfg: SimConfig) -> None:
    """Raise ConfigError (one line, naming the field) for any out-of-range value."""
    for name in ("width", "height", "raw_width", "raw_height"):
        _positive_int(cfg, name, lo=16)
    _positive_int(cfg, "n_surfaces", lo=0, hi=64)
    _positive_int(cfg, "relayout_every", lo=0, hi=10**9)
    _positive_int(cfg, "supersample", lo=1, hi=4)
    if isinstance(cfg.seed, bool) or not isinstance(cfg.seed, int) or cfg.seed < 0:
        raise ConfigError(f"sim.seed: expected a non-negative integer, got {cfg.seed!r}")
    for name in ("baseline_m", "focal_px", "min_depth_m", "max_depth_m", "fps"):
        _positive_float(cfg, name)
    _positive_float(cfg, "drift_m_per_s", allow_zero=True)
    if cfg.min_depth_m >= cfg.max_depth_m:
        raise ConfigError(
            f"sim.min_depth_m: expected less than max_depth_m={cfg.max_depth_m}, "
            f"got {cfg.min_depth_m}; lower min_depth_m or raise max_depth_m"
        )
    unknown = [v for v in cfg.views if v not in VIEW_OFFSETS]
    if unknown:
        raise ConfigError(
            f"sim.views: expected names from {list(VIEW_OFFSETS)}, got unknown {unknown}"
        )
    if len(set(cfg.views)) != len(cfg.views):
        raise ConfigError(f"sim.views: expected each view once, got {list(cfg.views)}")
    if "center" not in cfg.views or len(cfg.views) < 2:
        raise ConfigError(
            f"sim.views: expected 'center' and at least one side view, got {list(cfg.views)}"
        )
    if cfg.output not in OUTPUTS:
        raise ConfigError(f"sim.output: expected one of {list(OUTPUTS)}, got {cfg.output!r}")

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

#: Layout styles: "planes" (scene.py: a few drifting textured rectangles, the live sim) and
#: "things" (things.py: FlyingThings3D-style stills of many objects, photo textures).
STYLES = ("planes", "things")

#: Surface kinds of a layout; "natural" (dead leaves on 1/f noise) takes whatever probability
#: the others leave. See textures.surface_texture.
SURFACE_KINDS = ("natural", "low_texture", "textureless", "gradient", "repeated")

#: Value of each realism knob at ``realism = 1`` (a knob left at None is ``realism × this``).
REALISM_FULL: dict[str, float] = {
    "p_low_texture": 0.12,
    "p_textureless": 0.06,
    "p_gradient": 0.10,
    "p_repeated": 0.14,
    "thin_structures": 6,
    "exposure_jitter": 0.10,
    "white_balance_jitter": 0.06,
    "vignetting": 0.4,
    "read_noise": 1.0,
    "shot_noise": 2.0,
    "blur_sigma_px": 1.0,
}

#: Upper bound of each knob (validation).
_KNOB_MAX: dict[str, float] = {
    "p_low_texture": 1.0, "p_textureless": 1.0, "p_gradient": 1.0, "p_repeated": 1.0,
    "thin_structures": 64, "exposure_jitter": 0.5, "white_balance_jitter": 0.5,
    "vignetting": 1.0, "read_noise": 50.0, "shot_noise": 50.0, "blur_sigma_px": 5.0,
}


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

    What StereoSGBM cannot do (ground truth stays exact: surfaces are still planes, and the
    photometric effects are applied to each camera's image after the ideal render):

    realism: the one switch, in [0, 1]. Every knob below left at None takes
        ``realism × REALISM_FULL[knob]``; 0 (the default) is the ideal sim of old, bit for bit,
        1 turns everything on. A knob set explicitly wins (0 disables that effect).
    p_low_texture, p_textureless, p_gradient, p_repeated: probability of each surface kind
        (very low contrast noise; flat colour; linear/radial colour ramps; stripes, checkers,
        grids and dots with a period of 3–20 texels ≈ px where the surface is nearest); each
        surface of a layout draws its kind, "natural" takes the rest (the background never
        draws "textureless": it becomes "low_texture").
    thin_structures: a layout gets 0 … this many thin strips (poles, wires: 2–6 px wide),
        fronto-parallel, in front of the background.
    exposure_jitter: per-camera exposure × gain factor ``1 ± exposure_jitter``.
    white_balance_jitter: per-camera, per-channel gain ``1 ± white_balance_jitter``.
    vignetting: strength of a cos⁴ falloff, ``gain = 1 − s·(1 − cos⁴θ)``, per camera
        ``s ∈ [0.6, 1]·vignetting``.
    read_noise, shot_noise: sensor noise std in grey levels, ``σ² = read² + shot²·I/255``
        (per camera ×0.8 … 1.2); fresh at every render, a function of (seed, scene, time).
    blur_sigma_px: mild defocus, Gaussian σ per camera in ``[0.5, 1]·blur_sigma_px`` px.
    Per-camera values are drawn once per rig from the seed (real cameras keep their
    differences); ``SimRig.photometry`` holds them.

    style: "planes" (the live sim, scene.py) or "things" (FlyingThings3D-style stills: many
        rectangles, boxes and strips, ``n_surfaces`` of them, at depths uniform in disparity
        between ``max_depth_m`` and ``min_depth_m``; capture/sim/things.py).
    photo_dir: folder of photographs for the things style's natural textures (None: the
        ``RIGD_PHOTOS`` environment variable, else procedural textures).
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
    realism: float = 0.0
    p_low_texture: float | None = None
    p_textureless: float | None = None
    p_gradient: float | None = None
    p_repeated: float | None = None
    thin_structures: int | None = None
    exposure_jitter: float | None = None
    white_balance_jitter: float | None = None
    vignetting: float | None = None
    read_noise: float | None = None
    shot_noise: float | None = None
    blur_sigma_px: float | None = None
    style: str = "planes"
    photo_dir: str | None = None

    def __post_init__(self) -> None:
        self.views = tuple(self.views)
        validate(self)

    def knob(self, name: str) -> float:
        """The effective value of a realism knob: its own if set, else ``realism × full``."""
        value = getattr(self, name)
        if value is None:
            value = self.realism * REALISM_FULL[name]
            if name == "thin_structures":
                value = int(round(value))
        return value

    def surface_mix(self) -> dict[str, float]:
        """kind → probability (the effective mix, summing to 1)."""
        mix = {k: float(self.knob(f"p_{k}")) for k in SURFACE_KINDS[1:]}
        return {"natural": max(0.0, 1.0 - sum(mix.values())), **mix}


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
    _positive_float(cfg, "realism", allow_zero=True)
    if cfg.realism > 1:
        raise ConfigError(f"sim.realism: expected a number in [0, 1], got {cfg.realism!r}")
    for name, hi in _KNOB_MAX.items():
        value = getattr(cfg, name)
        if value is None:
            continue
        if name == "thin_structures":
            _positive_int(cfg, name, lo=0, hi=int(hi))
            continue
        _positive_float(cfg, name, allow_zero=True)
        if value > hi:
            raise ConfigError(f"sim.{name}: expected a number in [0, {hi}], got {value!r}")
    total = sum(cfg.knob(f"p_{k}") for k in SURFACE_KINDS[1:])
    if total > 1 + 1e-9:
        raise ConfigError(
            f"sim.p_low_texture + p_textureless + p_gradient + p_repeated: expected at most 1, "
            f"got {total:.3g}; lower some of them"
        )
    if cfg.style not in STYLES:
        raise ConfigError(f"sim.style: expected one of {list(STYLES)}, got {cfg.style!r}")
    if cfg.output not in OUTPUTS:
        raise ConfigError(f"sim.output: expected one of {list(OUTPUTS)}, got {cfg.output!r}")

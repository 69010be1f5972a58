"""Scenes for supervised synthetic pretraining (benchmarks/pretrain.py): random scene specs and
their renders at several image sizes, with exact ground truth. Numpy only (no torch), so that a
pool of worker processes renders them beside the training process.

A spec draws, per scene: the style (FlyingThings3D-style "things" with photo textures, or a few
"planes" of the live sim), a rendered size (320×240 … 1280×720, focal 0.875·width: the rig
cameras' field of view), the disparity range at that size (near objects at 12–62 px: below the
net's 64; the background at 0.5 … 0.35× that), the number of objects, and the realism knob
(hard surface kinds, per-camera exposure / white balance / vignetting / blur / noise); each
render also gives its area-downscaled copies (capture/sim/multiscale.py), so that one render
teaches the net at 2–3 image sizes.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np

#: (width, height, downscale factors): the rendered sizes and the copies made of each.
SIZES: tuple[tuple[int, int, tuple[int, ...]], ...] = (
    (640, 480, (1, 2, 4)),
    (960, 544, (1, 2)),
    (1280, 720, (1, 2, 4)),
    (320, 240, (1,)),
)
SIZE_WEIGHTS = (0.4, 0.2, 0.25, 0.15)
BASELINE_M = 0.04


@dataclass(frozen=True)
class SceneSpec:
    """Everything a render needs: a picklable description (see the module docstring)."""

    seed: int
    style: str
    width: int
    height: int
    factors: tuple[int, ...]
    focal_px: float
    d_max: float  # px at the rendered size: the nearest objects
    d_min: float  # px: the background
    n_surfaces: int
    realism: float
    photo_dir: str | None

    @property
    def name(self) -> str:
        return f"{self.style}{self.width}-{self.seed}"


def ideal_spec(seed: int) -> SceneSpec:
    """The live sim's defaults exactly (SimConfig(): 640×480, focal 560 px, depths 0.5–8 m,
    6 planes, realism 0): the distribution of the ideal-sim bar (EPE ≤ 0.5 px), rehearsed so
    that pretraining on other scenes does not forget it."""
    from capture.sim import SimConfig

    c = SimConfig()
    fb = c.focal_px * c.baseline_m
    return SceneSpec(seed, "planes", c.width, c.height, (1,), c.focal_px,
                     d_max=fb / c.min_depth_m, d_min=fb / c.max_depth_m,
                     n_surfaces=c.n_surfaces, realism=0.0, photo_dir=None)


def draw_spec(rng: np.random.Generator, seed: int, photo_dir: str | None,
              p_things: float = 0.85, max_width: int | None = None,
              p_ideal: float = 0.0) -> SceneSpec:
    """A random SceneSpec (module docstring); ``seed`` seeds its render; max_width: draw
    only from the SIZES up to that width (the weights renormalised); p_ideal: share of
    :func:`ideal_spec` scenes (drawn first; the rest as above)."""
    if p_ideal > 0 and rng.random() < p_ideal:
        return ideal_spec(seed)
    ok = [i for i, s in enumerate(SIZES) if max_width is None or s[0] <= max_width]
    if not ok:
        raise ValueError(f"max_width: expected ≥ {min(s[0] for s in SIZES)}, got {max_width}")
    p = np.array([SIZE_WEIGHTS[i] for i in ok])
    i = ok[int(rng.choice(len(ok), p=p / p.sum()))]
    w, h, factors = SIZES[i]
    style = "things" if rng.random() < p_things else "planes"
    d_max = float(rng.uniform(12.0, 62.0))
    d_min = float(d_max * rng.uniform(0.02, 0.35))
    n = int(rng.integers(8, 31)) if style == "things" else int(rng.integers(4, 9))
    realism = float(rng.choice([0.0, rng.uniform(0.0, 1.0), 1.0], p=[0.2, 0.5, 0.3]))
    return SceneSpec(seed, style, w, h, factors, 0.875 * w, d_max, max(0.5, d_min), n, realism,
                     photo_dir)


def sim_config(spec: SceneSpec):
    """The SimConfig of a spec (depth range from its disparity range)."""
    from capture.sim import SimConfig

    fb = spec.focal_px * BASELINE_M
    return SimConfig(width=spec.width, height=spec.height, focal_px=spec.focal_px,
                     baseline_m=BASELINE_M, min_depth_m=fb / spec.d_max,
                     max_depth_m=fb / spec.d_min, n_surfaces=spec.n_surfaces, seed=spec.seed,
                     relayout_every=0, realism=spec.realism, style=spec.style,
                     photo_dir=spec.photo_dir)


@dataclass
class RenderedScene:
    """One size of a render: images view → (H, W, 3) uint8, gt (H, W) float32 px (0 =
    unknown), name, and the wall time of the whole render (s, shared by its copies)."""

    name: str
    images: dict[str, np.ndarray]
    gt: np.ndarray
    render_s: float


def render_spec(spec: SceneSpec) -> list[RenderedScene]:
    """The spec's render and its downscaled copies (one RenderedScene per factor)."""
    import cv2

    from capture.sim import SimRig
    from capture.sim.multiscale import render_scales

    cv2.setNumThreads(1)  # a worker beside the training process: one core's worth
    t = time.perf_counter()
    rig = SimRig(sim_config(spec))
    scaled = render_scales(rig, spec.factors)
    dt = time.perf_counter() - t
    return [RenderedScene(f"{spec.name}/{s.factor}", s.images, s.gt, dt) for s in scaled]


def spec_dict(spec: SceneSpec) -> dict:
    return asdict(spec)

"""The one thing drivers hand over: a synchronized set of views of one scene.

Conventions (see DESIGN.md):
- images are ``numpy.uint8`` H×W×3 **RGB**, one per view name (``left``, ``center``, ``right``,
  optionally ``top``/``bottom``); the center view is the reference;
- ``positions_m`` is each camera centre's signed offset from the center camera along the rig
  axis in metres (left < 0 < right; top < 0 < bottom along the vertical axis of a cross);
- ground-truth disparity, where known, is of the center view, in pixels, for the *reference*
  baseline ``|positions_m['right']|`` (or the first side view if there is no right view), and
  means ``I_c(u, v) ≈ I_r(u − D·s_r, v) ≈ I_l(u + D·s_l, v)`` with ``s_k = baseline_k / baseline_ref``;
- ``occlusion[view]`` is True where a center pixel is not visible in that side view.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from rig.views import reference_view, rig_order, side_views


@dataclass
class Multiview:
    """One scene seen from every camera position of the rig.

    images: view name → (H, W, 3) uint8 RGB.
    timestamps_ns: view name → ``time.monotonic_ns()`` at grab.
    positions_m: view name → signed camera offset from center along the rig axis (m).
    gt_disparity: (H, W) float32 center-view disparity in px for the reference baseline;
        0 or non-finite = unknown. Only the sim rig (or a data set) knows it.
    occlusion: side view name → (H, W) bool, True where the center pixel is hidden in that view.
    """

    images: dict[str, np.ndarray]
    timestamps_ns: dict[str, int]
    positions_m: dict[str, float]
    rig_kind: str = "sim"
    rectified: bool = False
    focal_px: float | None = None
    calibration_id: str | None = None
    camera_ids: dict[str, str] = field(default_factory=dict)
    camera_settings: dict[str, dict] = field(default_factory=dict)
    gt_disparity: np.ndarray | None = None
    occlusion: dict[str, np.ndarray] = field(default_factory=dict)
    seq: int = 0
    wall_time: float = field(default_factory=time.time)
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if "center" not in self.images:
            raise ValueError(f"Multiview needs a 'center' view, got {sorted(self.images)}")
        shapes = {v: im.shape for v, im in self.images.items()}
        for v, im in self.images.items():
            if im.dtype != np.uint8 or im.ndim != 3 or im.shape[2] != 3:
                raise ValueError(f"view {v!r}: expected (H, W, 3) uint8 RGB, got {im.shape} {im.dtype}")
        if self.rectified and len(set(shapes.values())) != 1:
            raise ValueError(f"rectified views must share one size, got {shapes}")

    @property
    def views(self) -> list[str]:
        return rig_order(self.images)

    @property
    def side_views(self) -> list[str]:
        return side_views(self.images)

    @property
    def size(self) -> tuple[int, int]:
        """(H, W) of the center view."""
        h, w = self.images["center"].shape[:2]
        return h, w

    @property
    def reference_view(self) -> str:
        """The side view whose baseline defines disparity units (:func:`rig.views.reference_view`)."""
        return reference_view(self.images)

    @property
    def baseline_ref_m(self) -> float:
        return abs(self.positions_m[self.reference_view])

    def baseline_m(self, view: str) -> float:
        return abs(self.positions_m[view])

    def scale(self, view: str) -> float:
        """s_k = baseline_k / baseline_ref: multiply reference disparity by this for view k."""
        return self.baseline_m(view) / self.baseline_ref_m

    @property
    def skew_ns(self) -> int:
        """Spread of the grab timestamps across views (ns)."""
        ts = list(self.timestamps_ns.values())
        return int(max(ts) - min(ts)) if ts else 0

"""Shared fixtures: paths, the optional real data set, small Multiviews."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from capture.multiview import Multiview

REPO = Path(__file__).resolve().parent.parent


def shared_data_dir() -> Path | None:
    """The real multi-view data set: $RIGD_DATA, else ../shared/data beside the repo."""
    env = os.environ.get("RIGD_DATA")
    for p in ([Path(env)] if env else []) + [REPO.parent / "shared" / "data"]:
        if p.is_dir():
            return p
    return None


@pytest.fixture
def data_dir() -> Path:
    d = shared_data_dir()
    if d is None:
        pytest.skip("real data not found: set RIGD_DATA or place it at ../shared/data")
    return d


def make_multiview(h: int = 24, w: int = 32, seed: int = 0, gt: bool = True, seq: int = 0) -> Multiview:
    rng = np.random.default_rng(seed)
    views = ("left", "center", "right")
    images = {v: rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for v in views}
    disp = rng.uniform(0.5, 40.0, (h, w)).astype(np.float32) if gt else None
    occ = {v: rng.random((h, w)) < 0.2 for v in ("left", "right")} if gt else {}
    return Multiview(
        images=images,
        timestamps_ns={v: 1000 + i for i, v in enumerate(views)},
        positions_m={"left": -0.04, "center": 0.0, "right": 0.04},
        rig_kind="sim",
        rectified=True,
        focal_px=560.0,
        camera_ids={v: f"sim-{v}" for v in views},
        gt_disparity=disp,
        occlusion=occ,
        seq=seq,
    )


@pytest.fixture
def small_mv() -> Multiview:
    return make_multiview()

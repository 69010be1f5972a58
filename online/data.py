"""Scenes on disk (or in memory) as training / evaluation samples.

An item is ``{"images": {view: (3, H, W) float32 [0, 1]}, "scales": {view: float}}`` plus, where
the scene has them, ``"disparity"`` (1, H, W) float32 px of the reference baseline (0 = unknown)
and ``"occlusion"`` {side view: (1, H, W) bool}. A random crop, when asked for, is the SAME window
in every view and in the ground truth (the views are rectified: a window shift is no disparity
change). Scenes come from ``capture.recorder`` (our layout and the paper's released one).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from capture.multiview import Multiview
from capture.recorder import find_scenes, read_scene
from online.proxy import ProxyConfig, multiview_proxy
from rig.errors import DataError


def multiview_to_item(mv: Multiview, views: list[str] | None = None) -> dict:
    """Tensors of one Multiview (see module docstring); ``views`` restricts the views."""
    views = list(views) if views is not None else mv.views
    missing = [v for v in views if v not in mv.images]
    if missing:
        raise DataError(f"scene {mv.extra.get('path', '(memory)')}: expected views {views}, "
                        f"found {mv.views}; record all views or pick another data set")
    item: dict = {
        "images": {v: torch.from_numpy(np.ascontiguousarray(mv.images[v])).permute(2, 0, 1)
                   .float().div_(255.0).contiguous() for v in views},
        "scales": {v: float(mv.scale(v)) if v != "center" else 1.0 for v in views},
    }
    if mv.gt_disparity is not None:
        gt = np.nan_to_num(mv.gt_disparity.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
        item["disparity"] = torch.from_numpy(gt)[None]
    if mv.occlusion:
        item["occlusion"] = {v: torch.from_numpy(np.asarray(m, bool))[None]
                             for v, m in mv.occlusion.items() if v in views}
    return item


def crop_item(item: dict, top: int, left: int, h: int, w: int) -> dict:
    """The same (top, left, h, w) window of every image and map of ``item``."""
    sl = (slice(None), slice(top, top + h), slice(left, left + w))
    out = {"images": {v: t[sl] for v, t in item["images"].items()}, "scales": item["scales"]}
    if "disparity" in item:
        out["disparity"] = item["disparity"][sl]
    if "occlusion" in item:
        out["occlusion"] = {v: m[sl] for v, m in item["occlusion"].items()}
    for k in ("proxy", "proxy_keep"):
        if k in item:
            out[k] = item[k][sl]
    return out


class SceneDataset(Dataset):
    """Scenes under one or more folders (or given Multiviews), optionally randomly cropped.

    roots: folder(s) searched with ``find_scenes``; scenes: explicit Multiviews instead.
    crop: (H, W) random crop, the same window in all views; None = full images.
    views: the views to load (default: those of the first scene); every scene must have them.
    proxy: compute each scene's multiscopic SGBM proxy (online/proxy.py) the first time it is
        loaded and keep it (per DataLoader worker: use persistent workers); items then carry
        "proxy" (1, H, W) reference px and "proxy_keep" (1, H, W) bool, cropped with the views.
    """

    def __init__(self, roots=(), crop: tuple[int, int] | None = None,
                 views: list[str] | None = None, scenes: list[Multiview] | None = None,
                 proxy: ProxyConfig | None = None):
        if isinstance(roots, str | Path):
            roots = [roots]
        self.paths: list[Path] = []
        for r in roots:
            self.paths += find_scenes(r)
        self.memory = list(scenes or [])
        if not self.paths and not self.memory:
            raise DataError(f"--data {[str(r) for r in roots]}: expected recorded scenes, found "
                            f"none; record some with `rigd capture` or point at a scene folder")
        self.crop = tuple(crop) if crop is not None else None
        self.proxy = proxy
        self._proxies: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
        first = self._load(0)
        self.views = list(views) if views is not None else first.views
        if len([v for v in self.views if v != "center"]) < 1:
            raise DataError(f"scene {first.extra.get('path', '(memory)')}: expected a center and at "
                            f"least one side view, found {first.views}")

    def __len__(self) -> int:
        return len(self.memory) + len(self.paths)

    def _load(self, i: int) -> Multiview:
        if i < len(self.memory):
            return self.memory[i]
        return read_scene(self.paths[i - len(self.memory)])

    def scene_name(self, i: int) -> str:
        if i < len(self.memory):
            return str(self.memory[i].extra.get("path", f"scene{i}"))
        return str(self.paths[i - len(self.memory)])

    def _proxy_of(self, i: int, mv: Multiview) -> tuple[torch.Tensor, torch.Tensor]:
        if i not in self._proxies:
            proxy, keep = multiview_proxy(mv, self.proxy)
            self._proxies[i] = (torch.from_numpy(proxy)[None], torch.from_numpy(keep)[None])
        return self._proxies[i]

    def __getitem__(self, i: int) -> dict:
        mv = self._load(i)
        item = multiview_to_item(mv, self.views)
        if self.proxy is not None:
            item["proxy"], item["proxy_keep"] = self._proxy_of(i, mv)
        if self.crop is None:
            return item
        ch, cw = self.crop
        h, w = mv.size
        if h < ch or w < cw:
            raise DataError(f"scene {self.scene_name(i)}: expected images of at least {ch}×{cw} "
                            f"for the crop, found {h}×{w}; pass a smaller --crop")
        # torch's RNG: seeded per DataLoader worker, reproducible under torch.manual_seed
        top = int(torch.randint(0, h - ch + 1, ()).item())
        left = int(torch.randint(0, w - cw + 1, ()).item())
        return crop_item(item, top, left, ch, cw)


def collate(items: list[dict]) -> dict:
    """Stack items into a batch: images (B, 3, H, W), scales (B,), disparity (B, 1, H, W)."""
    out = {
        "images": {v: torch.stack([it["images"][v] for it in items]) for v in items[0]["images"]},
        "scales": {v: torch.tensor([it["scales"][v] for it in items], dtype=torch.float32)
                   for v in items[0]["scales"]},
    }
    if all("disparity" in it for it in items):
        out["disparity"] = torch.stack([it["disparity"] for it in items])
    if all("occlusion" in it for it in items):
        out["occlusion"] = {v: torch.stack([it["occlusion"][v] for it in items])
                            for v in items[0]["occlusion"]}
    for k in ("proxy", "proxy_keep"):
        if all(k in it for it in items):
            out[k] = torch.stack([it[k] for it in items])
    return out

"""Adaptation on a deployment set: self-supervised steps (+ proxy) on a few scenes, judged on
held-back data, rolled back when it made things worse.

A scene is held in memory with its multiscopic proxy computed once (:class:`ProxiedScene`);
training batches are random crops, the same window in every view, in the proxy and its mask,
with random mirroring (a mirrored rig — left and right swapped — is a rig). Ground truth is
never read here.

Held-back loss: the self-supervised photometric term at full resolution of the held-back scenes
(every ``holdout_every``-th scene; with fewer scenes than that, of whole images of every scene,
while training sees random crops of them), before and after. A rise beyond ``rollback_tol``
restores the weights and optimizer state of before.
"""

from __future__ import annotations

import copy
import logging
from dataclasses import dataclass, field

import numpy as np
import torch

from capture.multiview import Multiview
from online.multiscopic import LossConfig, multiscopic_loss
from online.network import match_many
from online.proxy import ProxyConfig, multiview_proxy

log = logging.getLogger("rigd.online.adapt")


@dataclass
class ProxiedScene:
    """One scene's side-by-side views (H, W, 3) uint8, scales s_k, proxy (H, W) reference px
    with its keep mask (H, W) bool, a name for messages, and optionally the guided stage's hint
    (the proxy in its denser guide configuration, online/guide.py; None: the proxy is the
    hint)."""

    name: str
    images: dict[str, np.ndarray]
    scales: dict[str, float]
    proxy: np.ndarray
    keep: np.ndarray
    extra: dict = field(default_factory=dict)
    hint: np.ndarray | None = None
    hint_keep: np.ndarray | None = None

    @classmethod
    def from_multiview(cls, mv: Multiview, name: str, cfg: ProxyConfig | None = None,
                       hint_cfg: ProxyConfig | None = None):
        views = [v for v in ("left", "center", "right") if v in mv.images]
        images = {v: np.ascontiguousarray(mv.images[v]) for v in views}
        scales = {v: (float(mv.scale(v)) if v != "center" else 1.0) for v in views}
        proxy, keep = multiview_proxy(mv, cfg)
        hint, hint_keep = multiview_proxy(mv, hint_cfg) if hint_cfg is not None else (None, None)
        return cls(name, images, scales, proxy, keep, hint=hint, hint_keep=hint_keep)

    @property
    def size(self) -> tuple[int, int]:
        return self.proxy.shape


def _tensor(img: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)


def sample_batch(scenes: list[ProxiedScene], batch: int, crop: tuple[int, int],
                 rng: np.random.Generator, mirror: bool = True) -> dict:
    """A trainer batch of ``batch`` random crops (H, W) = ``crop`` (clipped to each scene's
    size; all scenes of one batch must then agree) with "proxy" and "proxy_keep" (and "hint",
    "hint_keep" when every scene has a hint)."""
    views = [v for v in ("left", "center", "right") if v in scenes[0].images]
    imgs: dict[str, list] = {v: [] for v in views}
    proxies, keeps, hints, hint_keeps = [], [], [], []
    with_hint = all(s.hint is not None for s in scenes)
    scales: dict[str, list] = {v: [] for v in views if v != "center"}
    for _ in range(batch):
        s = scenes[int(rng.integers(len(scenes)))]
        h, w = s.size
        ch, cw = min(crop[0], h), min(crop[1], w)
        y, x = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
        win = (slice(y, y + ch), slice(x, x + cw))
        vs = {v: s.images[v][win] for v in views}
        p, k, sc = s.proxy[win], s.keep[win], dict(s.scales)
        hk = (s.hint[win], s.hint_keep[win]) if with_hint else None
        if mirror and "left" in vs and "right" in vs and rng.random() < 0.5:
            vs = {"left": vs["right"][:, ::-1], "center": vs["center"][:, ::-1],
                  "right": vs["left"][:, ::-1]}
            p, k = p[:, ::-1], k[:, ::-1]
            hk = (hk[0][:, ::-1], hk[1][:, ::-1]) if hk else None
            sc["left"], sc["right"] = s.scales["right"], s.scales["left"]
        if hk:
            hints.append(torch.from_numpy(np.ascontiguousarray(hk[0]))[None])
            hint_keeps.append(torch.from_numpy(np.ascontiguousarray(hk[1]))[None])
        for v in views:
            imgs[v].append(_tensor(vs[v]))
        for v in scales:
            scales[v].append(sc[v])
        proxies.append(torch.from_numpy(np.ascontiguousarray(p))[None])
        keeps.append(torch.from_numpy(np.ascontiguousarray(k))[None])
    out = {
        "images": {v: torch.stack(t).float().div_(255.0).contiguous() for v, t in imgs.items()},
        "scales": {v: torch.tensor(t, dtype=torch.float32) for v, t in scales.items()},
        "proxy": torch.stack(proxies), "proxy_keep": torch.stack(keeps),
    }
    if with_hint:
        out["hint"], out["hint_keep"] = torch.stack(hints), torch.stack(hint_keeps)
    return out


@torch.no_grad()
def photometric_of(trainer, batches: list[dict]) -> float:
    """Mean full-resolution photometric term (the paper's L_P, cross warps) of trainer
    batches ({"images": {view: (B, 3, H, W)}, "scales": {view: (B,)}}) with the current
    weights, in eval mode: the held-back measure of adaptation."""
    net = trainer.net
    was_training = net.training
    net.eval()
    cfg = LossConfig(mode=trainer.cfg.loss.mode, pyramid=(1,), full_res_from_step=None)
    vals = []
    for b in batches:
        images = {v: t.to(trainer.device).float() for v, t in b["images"].items()}
        scales = {v: torch.as_tensor(t).float() for v, t in b.get("scales", {}).items()}
        with trainer._autocast():
            out = match_many(net, images["center"],
                             {v: t for v, t in images.items() if v != "center"})
        out = {v: (d.float(), ls.float()) for v, (d, ls) in out.items()}
        vals.append(float(multiscopic_loss(images, out, scales, cfg)["photo"]))
    net.train(was_training)
    return float(np.mean(vals))


def scene_batch(s: ProxiedScene) -> dict:
    """A one-scene trainer batch of the whole images (no proxy)."""
    return {"images": {v: _tensor(im).float().div(255.0)[None] for v, im in s.images.items()},
            "scales": {v: torch.tensor([sc]) for v, sc in s.scales.items() if v != "center"}}


def heldback_photometric(trainer, scenes: list[ProxiedScene]) -> float:
    """:func:`photometric_of` whole ``scenes``."""
    return photometric_of(trainer, [scene_batch(s) for s in scenes])


@dataclass(frozen=True)
class AdaptConfig:
    """steps, batch, crop (H, W) of the adaptation; holdout_every: every n-th scene is held
    back (fewer scenes: whole images of all of them); rollback_tol: relative rise of the
    held-back loss that rolls the weights back; seed of the crop sampler."""

    steps: int = 200
    batch: int = 2
    crop: tuple[int, int] = (128, 256)
    holdout_every: int = 5
    rollback_tol: float = 0.0
    seed: int = 0


@dataclass
class AdaptReport:
    steps: int
    heldback_before: float
    heldback_after: float
    rolled_back: bool
    losses: list[float]

    def line(self) -> str:
        verdict = ("worse: rolled back to the weights of before" if self.rolled_back
                   else "kept")
        return (f"adaptation: {self.steps} steps, held-back photometric loss "
                f"{self.heldback_before:.4f} → {self.heldback_after:.4f} ({verdict})")


def split_holdout(scenes: list, every: int) -> tuple[list, list]:
    """(train, held back): every ``every``-th scene held back; with fewer than ``every``
    scenes all of them train and all are held back (as whole images)."""
    if len(scenes) < every:
        return list(scenes), list(scenes)
    held = scenes[every - 1::every]
    return [s for i, s in enumerate(scenes) if (i + 1) % every], held


def adapt(trainer, scenes: list[ProxiedScene], cfg: AdaptConfig = AdaptConfig()) -> AdaptReport:
    """``cfg.steps`` trainer steps on random crops of ``scenes``; see the module docstring."""
    if not scenes:
        raise ValueError("adapt: expected at least one scene, got none")
    train, held = split_holdout(scenes, cfg.holdout_every)
    rng = np.random.default_rng(cfg.seed)
    before_state = copy.deepcopy(trainer.state_dict())
    before = heldback_photometric(trainer, held)
    losses = []
    for _ in range(cfg.steps):
        losses.append(trainer.step(sample_batch(train, cfg.batch, cfg.crop, rng))["total"])
    after = heldback_photometric(trainer, held)
    rolled = after > before * (1.0 + cfg.rollback_tol)
    if rolled:
        trainer.load_state_dict(before_state)
    report = AdaptReport(cfg.steps, before, after, rolled, losses)
    log.info(report.line())
    return report

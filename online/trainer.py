"""Self-supervised training of the multiscopic network: one object owns net, optimizer, step.

Used offline by ``rigd train`` and online by the daemon's fine-tuning loop. Device-agnostic:
CUDA if available (with mixed precision), else CPU (optionally bf16 autocast, which oneDNN runs
on AMX). Under ``torchrun`` (WORLD_SIZE > 1) the network is wrapped in
DistributedDataParallel; the process group must be initialised first (see
:func:`init_distributed`).
"""

from __future__ import annotations

import contextlib
import copy
import logging
import math
import os
import threading
from dataclasses import asdict, dataclass, field, fields

import torch
from torch import Tensor, nn

from online import numerics
from online.anchor import anchor_loss
from online.guide import drop_guide, pair_guides
from online.multiscopic import LossConfig, loss_views, multiscopic_loss
from online.network import MultiscopicNet, get_preset, match_auto, match_many, with_max_disp
from online.supervised import SupervisedConfig, add_supervised
from rig.errors import ConfigError

log = logging.getLogger("rigd.online.trainer")

# Non-finite steps in a row under CPU bf16 after which the trainer goes on in float32 (once).
BF16_FALLBACK_AFTER = 3
_announced: list[numerics.Bf16Plan] = []  # the plans this process has logged

# TrainConfig.trainable → the parameter-name prefixes that train (() = all of them)
TRAINABLE: dict[str, tuple[str, ...]] = {
    "all": (), "refine": ("refinement.", "guide_stage."), "guide": ("guide_stage.",)}


@dataclass
class TrainConfig:
    """Training hyper-parameters (the paper's: Adam 1e-4, β 0.9/0.999, batch 4, 256×512)."""

    preset: str = "small"
    max_disp: int | None = None  # override the preset's max disparity (same weight shapes)
    lr: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.999)
    batch: int = 4
    crop: tuple[int, int] = (256, 512)  # (H, W), the same window in every view
    loss: LossConfig = field(default_factory=LossConfig)
    amp: bool = True  # CUDA only: bf16 autocast where supported, else fp16 with a GradScaler
    # CPU only: bf16 autocast of the convolutions (the regression stays fp32). "auto": where
    # the numerics guard (online/numerics.py) finds the bf16 step right on this CPU, checked
    # once per machine before the first step; True: bf16 without the check; False: float32.
    cpu_bf16: bool | str = "auto"
    grad_clip: float | None = 10.0
    # Fine-tuning: keep BatchNorm on its running statistics (no update). Online steps see one
    # small batch of one scene at a time; letting BN re-estimate its statistics from that
    # drove a well-trained net from 1.2 px to 10 px EPE within 30 steps (sim and Middlebury).
    freeze_bn: bool = False
    # The guided stage (online/refine.py, online/guide.py): ``predict`` passes a given hint
    # to a guided net; with guide_train, training steps pass the batch's hint (or its proxy),
    # dropped per sample (guide_drop_all) and per guide_block-px tile (guide_drop_block) so
    # that the stage learns to fill holes. guide False = never pass a hint.
    # What the steps update: "all" weights; the "refine" stages and the guided stage alone
    # (the coarse part frozen, its BatchNorm on its running statistics: no backward through
    # the 3D convs, a 256×512 three-view step 1.26 → 0.89 s CPU on one thread); or the
    # "guide" stage alone (the unguided net stays as it is, bit for bit).
    trainable: str = "all"
    guide: bool = True
    # Pass the hint in training steps too (the guided stage then trains). Off by default: four
    # runs of the stage alone left the guided validation flat (online/weights/README.md),
    # and the stage's forward and backward cost a tenth of a step (bench_network).
    guide_train: bool = False
    guide_drop_all: float = 0.1
    guide_drop_block: float = 0.5
    guide_block: int = 32

    def __post_init__(self) -> None:
        if isinstance(self.loss, dict):
            self.loss = LossConfig(**self.loss)
        self.betas = tuple(self.betas)
        self.crop = tuple(self.crop)
        get_preset(self.preset)
        bf16 = {"auto": "auto", "true": True, "false": False}.get(str(self.cpu_bf16).lower())
        if bf16 is None:
            raise ConfigError(f"train cpu_bf16: expected true, false or auto, got "
                              f"{self.cpu_bf16!r}")
        self.cpu_bf16 = bf16
        if self.lr <= 0 or self.batch < 1:
            raise ConfigError(f"train config: expected lr > 0 and batch ≥ 1, got lr {self.lr}, "
                              f"batch {self.batch}")
        if self.trainable not in TRAINABLE:
            raise ConfigError(f"train trainable: expected one of {list(TRAINABLE)}, got "
                              f"{self.trainable!r}")
        if len(self.crop) != 2 or min(self.crop) < 16:
            raise ConfigError(f"train crop: expected (H, W) ≥ 16 px, got {self.crop}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})

    def net_preset(self):
        p = get_preset(self.preset)
        return with_max_disp(p, self.max_disp) if self.max_disp else p


def resolve_device(device: torch.device | str | None) -> torch.device:
    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def world_size() -> int:
    return int(os.environ.get("WORLD_SIZE", "1"))


def init_distributed() -> tuple[int, int]:
    """Initialise torch.distributed from torchrun's environment if WORLD_SIZE > 1.
    Returns (rank, world size); (0, 1) without torchrun, touching nothing."""
    import torch.distributed as dist

    if world_size() <= 1:
        return 0, 1
    if not dist.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        dist.init_process_group(backend)
        if torch.cuda.is_available():
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    return dist.get_rank(), dist.get_world_size()


def _distributed() -> bool:
    import torch.distributed as dist

    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


class Trainer:
    """Network + Adam + step counter. ``step(batch)`` is one optimizer step."""

    def __init__(self, cfg: TrainConfig, net: MultiscopicNet | None = None,
                 device: torch.device | str | None = None):
        self.cfg = cfg
        self.device = resolve_device(device)
        self.net = (net if net is not None else MultiscopicNet(cfg.net_preset())).to(self.device)
        self.model: nn.Module = self.net
        prefixes = TRAINABLE[cfg.trainable]
        if prefixes:
            if not any(getattr(self.net, p.rstrip("."), None) is not None for p in prefixes):
                raise ConfigError(f"train trainable {cfg.trainable!r}: preset {cfg.preset!r} has "
                                  f"no such stages; use 'all'")
            for name, prm in self.net.named_parameters():
                prm.requires_grad_(name.startswith(prefixes))
        if self.net.guided and not (cfg.guide and cfg.guide_train):
            # no step passes a hint, so the guided stage gets no gradient: freeze it, or DDP
            # waits for gradients that never come ("parameters that were not used")
            if cfg.trainable == "guide":
                raise ConfigError("train trainable 'guide': the guided stage trains only on "
                                  "hints; set guide_train: true")
            for prm in self.net.guide_stage.parameters():
                prm.requires_grad_(False)
        if _distributed():
            from torch.nn.parallel import DistributedDataParallel as DDP

            ids = [self.device.index or 0] if self.device.type == "cuda" else None
            self.model = DDP(self.net, device_ids=ids)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=cfg.lr, betas=cfg.betas)
        cuda = self.device.type == "cuda"
        self._amp_dtype = None
        if cuda and cfg.amp:
            self._amp_dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
        elif self.device.type == "cpu" and cfg.cpu_bf16 is not False:
            self._amp_dtype = torch.bfloat16
        # CPU bf16 is settled by the numerics guard before the first step or prediction
        self._precision_pending = self.device.type == "cpu" and self._amp_dtype is not None
        self._precision_lock = threading.Lock()
        self.bf16_plan: numerics.Bf16Plan | None = None
        self._nonfinite_run = 0
        # fp16 needs loss scaling; bf16 has float32's range and does not
        self.scaler = torch.amp.GradScaler("cuda", enabled=self._amp_dtype == torch.float16)
        self.step_count = 0
        self.skipped_steps = 0
        # loss.w_anchor > 0: a frozen copy of the weights the first step of this trainer starts
        # from (after any checkpoint was loaded; a resumed run anchors to the resumed weights)
        self.anchor_net: MultiscopicNet | None = None

    # -- internals -------------------------------------------------------------------------

    @property
    def precision(self) -> str:
        """The precision path of the next step: "bf16", "fp16" or "fp32" (autocast off)."""
        self._settle_precision()
        return {torch.bfloat16: "bf16", torch.float16: "fp16"}.get(self._amp_dtype, "fp32")

    def _settle_precision(self) -> None:
        """On CPU, before the first bf16 step or prediction of this trainer: the numerics
        guard's plan for this CPU (cached per machine, online/numerics.py) — the dilated
        convolutions' layout workaround where its probe finds the kernel broken, and float32
        where the bf16 step disagrees with float32's or is not faster (``cpu_bf16: auto``)."""
        if not self._precision_pending:
            return
        with self._precision_lock:
            if not self._precision_pending:
                return
            plan = numerics.cpu_bf16_plan(self.net.preset, check=self.cfg.cpu_bf16 == "auto")
            # the layout workaround is for the bf16 kernels only; float32's NHWC path is right
            nchw = plan.nchw_dilated and plan.bf16
            numerics.set_nchw_dilated(self.net, nchw)
            self.bf16_plan = plan
            self._precision_pending = False
            if not plan.bf16:
                self._amp_dtype = None
            if plan in _announced:  # one line per process, not one per trainer
                return
            _announced.append(plan)
            where = f"{numerics.cpu_model()}, oneDNN ISA {numerics.onednn_isa()}"
            if nchw:
                log.info("CPU bf16: the dilated convolutions run on NCHW input (oneDNN's bf16 "
                         "weight gradient of a dilated conv on NHWC input is wrong on %s)",
                         where)
            if not plan.bf16:
                log.warning("CPU bf16 off, training in float32: %s on %s; set train.cpu_bf16: "
                            "true to force bf16, false to skip this check", plan.reason, where)

    def _fall_back_to_fp32(self) -> None:
        """A run of non-finite steps under CPU bf16: float32 from now on (once, logged)."""
        self._amp_dtype = None
        log.warning("%d non-finite steps in a row under CPU bf16: training in float32 from now "
                    "on (set train.cpu_bf16: false to start there)", self._nonfinite_run)
        self._nonfinite_run = 0

    def _autocast(self):
        self._settle_precision()
        if self._amp_dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.device.type, dtype=self._amp_dtype)

    def _to_device(self, batch: dict) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        if "images" not in batch:
            raise ValueError(f"batch: expected keys 'images' and 'scales', got {sorted(batch)}")
        # contiguous: a batch stacked from HWC-permuted images is channels_last, which sent the
        # 2D convs down a path 10× slower on CPU
        images = {v: t.to(self.device, non_blocking=True).float().contiguous()
                  for v, t in batch["images"].items()}
        scales = {v: torch.as_tensor(s).to(self.device).float()
                  for v, s in batch.get("scales", {}).items()}
        return images, scales

    def _outputs(self, images: dict[str, Tensor], views,
                 guides: dict[str, Tensor] | None = None) -> dict[str, tuple[Tensor, Tensor]]:
        with self._autocast():
            return match_many(self.model, images["center"], {v: images[v] for v in views},
                              guides)

    @property
    def guided(self) -> bool:
        """Whether this trainer passes hints to its net (a guided preset, ``cfg.guide``)."""
        return self.cfg.guide and self.net.guided

    def _guides(self, batch: dict, scales: dict[str, Tensor], views) -> dict[str, Tensor] | None:
        """The batch's proxy as each pair's hint (dropped out in training mode), or None."""
        key = "hint" if "hint" in batch else "proxy"  # a batch's own hint, else its labels
        if not self.guided or not self.cfg.guide_train or key not in batch:
            return None
        proxy = batch[key].to(self.device).float()
        keep = batch[key + "_keep"].to(self.device).bool()
        if self.net.training:
            keep = drop_guide(keep, self.cfg.guide_drop_all, self.cfg.guide_drop_block,
                              self.cfg.guide_block)
        return pair_guides(proxy, keep, scales, views)

    def _start_anchor(self) -> None:
        """Freeze a copy of the current weights as the anchor (online/anchor.py), once."""
        if self.cfg.loss.w_anchor > 0 and self.anchor_net is None:
            self._settle_precision()  # the copy takes the net's layout workaround with it
            self.anchor_net = copy.deepcopy(self.net).eval()
            for prm in self.anchor_net.parameters():
                prm.requires_grad_(False)

    def _anchor_term(self, batch: dict, images: dict[str, Tensor], scales: dict[str, Tensor],
                     views, guides, outputs) -> Tensor:
        """The anchor loss of this batch: the start weights' disparities on the same crop (no
        gradient, eval mode), compared on the proxy's holes (every pixel without a proxy)."""
        with torch.no_grad(), self._autocast():
            start = match_many(self.anchor_net, images["center"], {v: images[v] for v in views},
                               guides)
        if "proxy_keep" in batch:
            holes = ~batch["proxy_keep"].to(self.device).bool()
        else:
            holes = torch.ones_like(outputs[views[0]][0], dtype=torch.bool)
        return anchor_loss(outputs, start, scales, holes, list(views))

    def _loss_terms(self, batch: dict, anchor: bool = False) -> dict[str, Tensor]:
        """The loss terms of ``batch``; ``anchor``: with the start-weights anchor (training
        steps only: the guard's held-back loss stays the self-supervised one)."""
        images, scales = self._to_device(batch)
        sides = [v for v in images if v != "center"]
        views = loss_views(sides, self.cfg.loss.mode)
        guides = self._guides(batch, scales, views)
        outputs = self._outputs(images, views, guides)
        proxy = None
        if "proxy" in batch and self.cfg.loss.w_proxy > 0:
            proxy = (batch["proxy"].to(self.device).float(),
                     batch["proxy_keep"].to(self.device).bool())
        terms = multiscopic_loss(images, outputs, scales, self.cfg.loss, step=self.step_count,
                                 proxy=proxy)
        if "gt" in batch and self.cfg.loss.w_supervised > 0:  # exact GT: synthetic pretraining
            lc = self.cfg.loss
            sup = SupervisedConfig(beta=lc.sup_beta, w_nll=lc.w_sup_nll,
                                   max_disp=float(self.net.preset.max_disp),
                                   nll_offset=lc.sup_nll_offset)
            terms = add_supervised(terms, outputs, batch["gt"].to(self.device).float(), scales,
                                   lc.w_supervised, sup)
        if anchor and self.anchor_net is not None and (len(sides) == 1
                                                      or self.cfg.loss.anchor_multiscopic):
            terms["anchor"] = self._anchor_term(batch, images, scales, views, guides, outputs)
            terms["total"] = terms["total"] + self.cfg.loss.w_anchor * terms["anchor"]
        return terms

    def _all_agree_finite(self, ok: bool) -> bool:
        """Under DDP every rank must take the same branch (or the all-reduce hangs)."""
        if not _distributed():
            return ok
        import torch.distributed as dist

        flag = torch.tensor([0.0 if ok else 1.0], device=self.device)
        dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        return flag.item() == 0.0

    # -- public ----------------------------------------------------------------------------

    def step(self, batch: dict) -> dict[str, float]:
        """One optimizer step on ``batch`` = {"images": {view: (B, 3, H, W)}, "scales":
        {view: (B,)}} and optionally "proxy" (B, 1, H, W) reference px with "proxy_keep"
        (B, 1, H, W) bool (online/proxy.py; used when ``loss.w_proxy > 0``). Returns the loss terms as floats and "skipped" (1.0 if the loss or
        the gradients were non-finite: no update, ``skipped_steps`` += 1)."""
        self.net.train()
        if self.cfg.freeze_bn or self.cfg.trainable != "all":
            for m in self.net.modules():
                if isinstance(m, nn.modules.batchnorm._BatchNorm):
                    m.eval()
        self.optimizer.zero_grad(set_to_none=True)
        self._start_anchor()
        terms = self._loss_terms(batch, anchor=True)
        total = terms["total"]
        result = {k: float(v.detach()) for k, v in terms.items()}
        finite = self._all_agree_finite(bool(torch.isfinite(total)))
        if finite:
            self.scaler.scale(total).backward()
            self.scaler.unscale_(self.optimizer)
            clip = self.cfg.grad_clip if self.cfg.grad_clip else math.inf
            norm = torch.nn.utils.clip_grad_norm_(self.net.parameters(), clip)
            finite = self._all_agree_finite(bool(torch.isfinite(norm)))
        if not finite:
            self.optimizer.zero_grad(set_to_none=True)
            if self.scaler.is_enabled():
                self.scaler.update()
            self.skipped_steps += 1
            self._nonfinite_run += 1
            if (self.device.type == "cpu" and self._amp_dtype is not None
                    and self._nonfinite_run >= BF16_FALLBACK_AFTER):
                self._fall_back_to_fp32()
            result["skipped"] = 1.0
            return result
        self._nonfinite_run = 0
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.step_count += 1
        result["skipped"] = 0.0
        return result

    @torch.no_grad()
    def predict(self, images: dict[str, Tensor], guides: dict[str, Tensor] | None = None,
                min_width: int | None = None,
                auto_scale: bool = False) -> dict[str, tuple[Tensor, Tensor]]:
        """Eval mode, no grad: side view → (disparity px, log σ), each (B, 1, H, W), for every
        side view in ``images`` (any H, W: padded and cropped back). guides: view → (B, 2, H,
        W) hints (online/guide.py; used by guided nets when ``cfg.guide``), None = none.
        min_width: upsample narrower images first (:func:`online.network.match_many`).
        auto_scale: (without ``min_width``) at the scale the scene's disparities suit the net
        (:func:`online.network.match_auto`)."""
        self.net.eval()
        imgs = {v: t.to(self.device).float().contiguous() for v, t in images.items()}
        views = [v for v in imgs if v != "center"]
        if guides is not None and self.guided:
            guides = {v: g.to(self.device).float() for v, g in guides.items()}
        else:
            guides = None
        sides = {v: imgs[v] for v in views}
        with self._autocast():
            if auto_scale and min_width is None:
                out, _ = match_auto(self.net, imgs["center"], sides, guides)
            else:
                out = match_many(self.net, imgs["center"], sides, guides, min_width=min_width)
        return {v: (d.float(), s.float()) for v, (d, s) in out.items()}

    @torch.no_grad()
    def evaluate_loss(self, batch: dict) -> float:
        """The self-supervised total loss of ``batch`` with the current weights (eval mode, no
        step): what the daemon's collapse guard watches."""
        self.net.eval()
        return float(self._loss_terms(batch)["total"])

    def _fit_optimizer_state(self, opt: dict) -> dict:
        """Adam's saved state for a net that has grown since it was written: the guided stage
        (registered last, so its parameters come last) joins with no moments. Adam matches
        parameters by position, so a saved group with more parameters than ours cannot be
        mapped: its state is left out (the moments restart) rather than misassigned."""
        ids = [i for g in opt["param_groups"] for i in g["params"]]
        nxt = max(ids, default=-1) + 1
        for saved, ours in zip(opt["param_groups"], self.optimizer.param_groups, strict=False):
            extra = len(ours["params"]) - len(saved["params"])
            if extra < 0:
                return self.optimizer.state_dict() | {"state": {}}
            saved["params"] = list(saved["params"]) + list(range(nxt, nxt + extra))
            nxt += extra
        return opt

    def state_dict(self) -> dict:
        sd = {
            "model": self.net.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "step": self.step_count,
            "skipped_steps": self.skipped_steps,
        }
        if self.scaler.is_enabled():
            sd["scaler"] = self.scaler.state_dict()
        return sd

    def load_state_dict(self, sd: dict) -> None:
        self.net.load_state_dict(sd["model"])
        if "optimizer" in sd:
            # deep copy: Optimizer.load_state_dict keeps same-device tensors as they are, so
            # two live trainers would otherwise share (and doubly update) Adam's moments
            opt = self._fit_optimizer_state(copy.deepcopy(sd["optimizer"]))
            self.optimizer.load_state_dict(opt)
            # Adam's saved param groups carry the lr/betas of the run that wrote them; this run's
            # config wins (fine-tuning a checkpoint at its training lr tripled the error).
            for group in self.optimizer.param_groups:
                group["lr"] = self.cfg.lr
                group["betas"] = self.cfg.betas
        self.step_count = int(sd.get("step", 0))
        self.skipped_steps = int(sd.get("skipped_steps", 0))
        if "scaler" in sd and self.scaler.is_enabled():
            self.scaler.load_state_dict(sd["scaler"])

"""The rig file: one YAML file that composes every component's own config.

Each section is the config dataclass of the component it configures — ``cameras.<view>``:
:class:`capture.camera.CameraConfig`, ``rail``: :class:`capture.rail.base.RailConfig`, ``sim``:
:class:`capture.sim.config.SimConfig`, ``rectify``: :class:`calibration.rectify.RectifyConfig`,
``finetune.train`` / ``finetune.loss`` / ``finetune.loop`` / ``finetune.live``:
:class:`online.trainer.TrainConfig`, :class:`online.multiscopic.LossConfig`,
:class:`online.finetune.LoopConfig`, :class:`online.liveview.LiveViewConfig`, ``rerun``:
:class:`online.stream.StreamConfig`. The generic loader (:mod:`rig.configfile`) builds each from
its type hints, so a field added to a component is a rig-file key with no change here. This
module adds only what spans sections: what each rig kind needs, and that files exist.
"""

from __future__ import annotations

import dataclasses
import difflib
import logging
import secrets
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from calibration.rectify import RectifyConfig
from capture.camera import CameraConfig
from capture.rail.base import RailConfig
from capture.sim.config import SimConfig
from online.finetune import LoopConfig
from online.liveview import LiveViewConfig
from online.multiscopic import LossConfig
from online.stream import StreamConfig
from online.trainer import TrainConfig
from rig.configfile import POSITIVE, build, read_yaml, setting
from rig.errors import ConfigError
from rig.views import VIEW_NAMES

log = logging.getLogger("rigd.app.config")

RIG_KINDS = ("sim", "multi-eye", "moving-eye")


@dataclass
class FinetuneConfig:
    """The rig file's ``finetune:`` section: the learner's own configs, composed. ``loss`` is the
    trainer's loss (``train.loss`` is set from it). Fine-tuning's one default that differs from
    offline training: BatchNorm stays on its running statistics (``train.freeze_bn``), as one
    scene's small online batches must not re-estimate them."""

    train: TrainConfig = setting(factory=lambda: TrainConfig(freeze_bn=True),
                                 fixed={"loss": "finetune.loss"})
    loss: LossConfig = setting(factory=LossConfig)
    loop: LoopConfig = setting(factory=LoopConfig)
    live: LiveViewConfig = setting(factory=LiveViewConfig)

    def __post_init__(self) -> None:
        if self.train.loss is not self.loss:
            self.train = dataclasses.replace(self.train, loss=self.loss)


@dataclass
class RigConfig:
    """A whole rig. ``baseline_m``: nominal camera spacing (multi-eye; a calibration overrides
    it); ``max_skew_s``: multi-eye sync bound (default half a frame period)."""

    kind: Literal["sim", "multi-eye", "moving-eye"] = "sim"
    name: str = "rig"
    cameras: dict[str, CameraConfig] = setting(factory=dict)
    rail: RailConfig | None = None
    sim: SimConfig = setting(factory=SimConfig, fixed={
        "width": "rectify.width (the ideal sim renders at the working size)",
        "height": "rectify.height (the ideal sim renders at the working size)"})
    calibration: str | None = None
    baseline_m: float = setting(0.04, POSITIVE)
    max_skew_s: float | None = setting(None, POSITIVE)
    rectify: RectifyConfig = setting(factory=RectifyConfig)
    buffer_capacity: int = setting(64, POSITIVE)
    # the ring buffer takes at most this many sets per second, the newest each time (the rest are
    # never decoded); unset: every set it keeps up with. Not used for `finetune --data`.
    buffer_take_hz: float | None = setting(None, POSITIVE)
    finetune: FinetuneConfig = setting(factory=FinetuneConfig)
    rerun: StreamConfig = setting(factory=StreamConfig)
    source_path: str | None = setting(None, derived="the file the rig was loaded from")
    sim_seed_drawn: bool = setting(False, derived="True when sim.seed was not set: a fresh one "
                                   "is drawn per run")


def _validate_rig(cfg: RigConfig, base: Path | None) -> None:
    """Cross-section checks: what a kind needs, and that referenced files exist."""
    for view in cfg.cameras:
        if view not in VIEW_NAMES:
            close = difflib.get_close_matches(view, VIEW_NAMES, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ConfigError(f"cameras.{view}: unknown view name, expected one of {list(VIEW_NAMES)}{hint}")
    if cfg.kind == "multi-eye":
        if "center" not in cfg.cameras or len(cfg.cameras) < 2:
            raise ConfigError(
                f"cameras: a multi-eye rig needs a center camera and at least one side camera, "
                f"got {sorted(cfg.cameras) or 'none'}"
            )
        for view, cam in cfg.cameras.items():
            if not cam.source:
                raise ConfigError(f"cameras.{view}.source: expected a device path, by-id path or recording, got nothing")
    if cfg.kind == "moving-eye":
        if len(cfg.cameras) != 1:
            raise ConfigError(
                f"cameras: a moving-eye rig has exactly one camera, got {len(cfg.cameras)} ({sorted(cfg.cameras)})"
            )
        if cfg.rail is None:
            raise ConfigError("rail: a moving-eye rig needs a rail section (backend, port, stops_mm)")
        lo, hi = cfg.rail.soft_limits_mm
        for i, s in enumerate(cfg.rail.stops_mm):
            if not lo <= s <= hi:
                raise ConfigError(
                    f"rail.stops_mm[{i}]: expected a position within rail.soft_limits_mm [{lo}, {hi}], got {s}"
                )
        if cfg.rail.backend == "grbl" and not cfg.rail.port:
            raise ConfigError("rail.port: the grbl backend needs a serial port or pyserial URL, got nothing")
    if cfg.calibration and cfg.kind == "sim" and cfg.sim.output == "ideal":
        raise ConfigError(
            "calibration: the ideal sim (sim.output: ideal) renders rectified views and would "
            "ignore it; remove calibration: or set sim.output: raw to rectify the raw sim cameras"
        )
    if cfg.calibration:
        p = Path(cfg.calibration)
        if not p.is_absolute() and base is not None:
            p = base / p
        if not p.is_file():
            raise ConfigError(
                f"calibration: file {str(p)!r} not found; run `rigd calibrate` to make one or fix the path"
            )
        cfg.calibration = str(p)


def parse_rig(data: Any, base: Path | None = None) -> RigConfig:
    """Build a RigConfig from already-parsed YAML data (``base``: folder for relative paths)."""
    if data is not None and not isinstance(data, dict):
        raise ConfigError(f"rig file: expected a mapping of keys, got {type(data).__name__}")
    cfg = build(RigConfig, data, "")
    _validate_rig(cfg, base)
    sim = (data or {}).get("sim")
    if not (isinstance(sim, dict) and "seed" in sim):
        # No seed in the file: a fresh one per run, so that repeated captures do not repeat the
        # same scenes (a file that sets sim.seed gets exactly that run again).
        cfg.sim = dataclasses.replace(cfg.sim, seed=secrets.randbelow(2**31))
        cfg.sim_seed_drawn = True
    return cfg


def log_sim_seed(cfg: RigConfig) -> None:
    """Say once which seed the sim runs on (it is also in each scene's meta.json)."""
    if cfg.sim_seed_drawn:
        log.info("sim seed %d (drawn for this run; set sim.seed: %d in the rig file to repeat it)",
                 cfg.sim.seed, cfg.sim.seed)
    else:
        log.info("sim seed %d (from the rig file)", cfg.sim.seed)


BUILTIN_SIM = Path(__file__).resolve().parents[1] / "examples" / "sim.yaml"


def load_rig(path: str | Path | None) -> RigConfig:
    """Load a rig file; ``None`` gives the built-in simulated rig (``rig/examples/sim.yaml``)."""
    if path is None:
        cfg = load_rig(BUILTIN_SIM)
        cfg.name = "built-in sim"
        return cfg
    p = Path(path)
    if not p.exists():
        raise ConfigError(f"rig file {str(p)!r} not found; pass an existing YAML file or omit --rig for the sim rig")
    data = read_yaml(p, "rig file")
    if data is None:  # nothing but blanks and comments: running it as the sim would surprise
        raise ConfigError(
            f"rig file {str(p)!r} is empty; copy rig/examples/sim.yaml, multi-eye.yaml or "
            f"moving-eye.yaml and edit it, or omit --rig for the built-in sim"
        )
    cfg = parse_rig(data, base=p.parent)
    cfg.source_path = str(p)
    return cfg

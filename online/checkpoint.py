"""Checkpoints: atomic save, weights-only load, clear errors for wrong or broken files.

A checkpoint is a plain dict of tensors and built-in types (``torch.load(weights_only=True)``
can read it; a checkpoint is never trusted code):
``{"format": "rigd-checkpoint", "version": 1, "preset": name, "preset_fields": {...},
"config": TrainConfig as dict, "trainer": Trainer.state_dict(), "extra": {...}}``.
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import torch

from online.network import PRESETS, MultiscopicNet, NetPreset, get_preset
from rig.atomic import atomic_write
from rig.errors import DataError

FORMAT = "rigd-checkpoint"
VERSION = 1
# the project's default weights (made by a separate training run; may be absent)
DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "small.pt"


def save_checkpoint(path, trainer, extra: dict | None = None) -> None:
    """Write ``trainer``'s weights, optimizer, step and config to ``path`` atomically: a
    temporary file in the same folder, fsync, rename, fsync of the folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "preset": trainer.net.preset.name,
        "preset_fields": asdict(trainer.net.preset),
        "config": trainer.cfg.to_dict(),
        "trainer": trainer.state_dict(),
        "extra": dict(extra or {}),
    }
    atomic_write(path, lambda f: torch.save(payload, f))


def read_checkpoint(path) -> dict:
    """Load and validate a checkpoint dict (weights-only). Missing, truncated, corrupt or
    foreign files raise DataError with a one-line message."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"checkpoint {path}: expected a file, found nothing; pass an existing "
                        f"checkpoint or train one with `rigd train`")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many kinds for truncated/corrupt zips and pickles
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise DataError(f"checkpoint {path}: expected a rigd checkpoint, found an unreadable "
                        f"(truncated or corrupt) file ({first[:120]}); re-save or pick another") from e
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise DataError(f"checkpoint {path}: expected format {FORMAT!r}, found "
                        f"{type(payload).__name__} without it; pass a file saved by rigd")
    if payload.get("version") != VERSION:
        raise DataError(f"checkpoint {path}: expected version {VERSION}, found "
                        f"{payload.get('version')!r}; re-train or convert it")
    return payload


def preset_of(payload: dict) -> NetPreset:
    """The NetPreset a checkpoint was trained with (lists back to tuples)."""
    fields = {k: tuple(v) if isinstance(v, list) else v
              for k, v in payload["preset_fields"].items()}
    return NetPreset(**fields)


def _check_preset(path, payload: dict, want: NetPreset) -> None:
    got = preset_of(payload)
    # max_disp may differ: the weights do not depend on it for the "disparity" upsampling
    same = asdict(got) | {"max_disp": 0} == asdict(want) | {"max_disp": 0}
    if got.name != want.name or not same:
        raise DataError(f"checkpoint {path}: expected network preset {want.name!r}, found "
                        f"{got.name!r}; pass --preset {got.name} or another checkpoint")


def load_checkpoint(path, trainer=None, preset: str | NetPreset | None = None) -> dict:
    """Read ``path`` (weights-only); if ``trainer`` is given, restore its weights, optimizer
    and step. A checkpoint of another preset (than ``preset`` or the trainer's) → DataError.
    Returns the checkpoint dict."""
    payload = read_checkpoint(path)
    if preset is not None:
        _check_preset(path, payload, get_preset(preset))
    if trainer is not None:
        _check_preset(path, payload, trainer.net.preset)
        try:
            trainer.load_state_dict(payload["trainer"])
        except (RuntimeError, KeyError, ValueError) as e:
            raise DataError(f"checkpoint {path}: expected weights for preset "
                            f"{trainer.net.preset.name!r}, found mismatching tensors "
                            f"({str(e).splitlines()[0][:120]})") from e
    return payload


def load_network(path, device: torch.device | str | None = None,
                 max_disp: int | None = None) -> MultiscopicNet:
    """A network in eval mode with a checkpoint's weights (for eval / infer)."""
    payload = read_checkpoint(path)
    p = preset_of(payload)
    if max_disp:
        p = NetPreset(**(asdict(p) | {"max_disp": max_disp}))
    net = MultiscopicNet(p)
    try:
        net.load_state_dict(payload["trainer"]["model"])
    except (RuntimeError, KeyError) as e:
        raise DataError(f"checkpoint {path}: expected weights of preset {p.name!r}, found "
                        f"mismatching tensors ({str(e).splitlines()[0][:120]})") from e
    if device is not None:
        net = net.to(device)
    return net.eval()


def resolve_checkpoint(path=None, default: Path | None = None) -> Path:
    """``path`` if given, else the default weights; neither → DataError saying what to do."""
    if path:
        return Path(path)
    default = DEFAULT_WEIGHTS if default is None else default
    if default.is_file():
        return default
    raise DataError(f"no --checkpoint given and no default weights at {default}; train some with "
                    f"`rigd train --data DIR --out runs/train` and pass --checkpoint runs/train/last.pt")


__all__ = ["save_checkpoint", "load_checkpoint", "load_network", "read_checkpoint", "resolve_checkpoint",
           "DEFAULT_WEIGHTS", "PRESETS"]

"""Checkpoints: atomic save, weights-only load, clear errors for wrong or broken files.

A checkpoint is a plain dict of tensors and built-in types (``torch.load(weights_only=True)``
can read it; a checkpoint is never trusted code):
``{"format": "rigd-checkpoint", "version": 1, "preset": name, "preset_fields": {...},
"config": TrainConfig as dict, "trainer": Trainer.state_dict(), "extra": {...}}``.
"""

from __future__ import annotations

import os
import time
import warnings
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


def save_checkpoint(path, trainer, extra: dict | None = None, *, model: dict | None = None,
                    optimizer: bool = True) -> None:
    """Write ``trainer``'s weights, optimizer, step and config to ``path`` atomically: a
    temporary file in the same folder, fsync, rename, fsync of the folder.

    ``model``: write this network state instead of the trainer's own (a weight average,
    online/ema.py); such a file never carries the optimizer, whose moments belong to the
    trainer's weights. ``optimizer=False`` leaves Adam's state out (shipped weights: its saved
    param groups carry a learning rate that would override the lr of a run that loads them)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = trainer.state_dict()
    if model is not None:
        state["model"] = model
    if model is not None or not optimizer:
        state.pop("optimizer", None)
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "preset": trainer.net.preset.name,
        "preset_fields": asdict(trainer.net.preset),
        "config": trainer.cfg.to_dict(),
        "trainer": state,
        "extra": dict(extra or {}),
    }
    atomic_write(path, lambda f: torch.save(payload, f))


def _is_unsafe_refusal(e: BaseException) -> bool:
    """torch's weights-only unpickler refusing a global (code, a foreign class): the file is
    whole, it is just not a plain-data checkpoint."""
    text = str(e)
    return "GLOBAL" in text or "Unsupported global" in text


ZIP_MAGIC = b"PK\x03\x04"  # torch.save's format since 1.6 (rigd writes nothing else)


def read_checkpoint(path) -> dict:
    """Load and validate a checkpoint dict (weights-only). Missing, truncated, corrupt, unsafe
    or foreign files raise DataError with a one-line message; :class:`RefusedCheckpoint` (a
    DataError) for a file that is whole but not a plain rigd checkpoint."""
    path = Path(path)
    if path.is_dir():
        raise DataError(f"checkpoint {str(path)!r} is a folder, expected a checkpoint file (.pt); "
                        "pass the file inside it, e.g. latest.pt or last.pt")
    if not path.is_file():
        raise DataError(f"checkpoint {str(path)!r} not found; pass an existing checkpoint or "
                        "train one with `rigd train`")
    if path.stat().st_size == 0:
        raise TruncatedCheckpoint(f"checkpoint {str(path)!r} is empty (a write was cut short?); "
                                  "re-save it or pick another")
    with open(path, "rb") as f:
        magic = f.read(4)
    if magic != ZIP_MAGIC:
        raise RefusedCheckpoint(f"checkpoint {str(path)!r}: not a rigd checkpoint (not a PyTorch "
                                "file at all); pass a file saved by rigd")
    try:
        with warnings.catch_warnings():  # torch's own pickle-protocol notes: not the user's news
            warnings.simplefilter("ignore")
            payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many kinds for truncated/corrupt zips and pickles
        if _is_unsafe_refusal(e):
            raise RefusedCheckpoint(
                f"checkpoint {str(path)!r}: not a rigd checkpoint — refused unsafe content (it "
                "holds code or objects, not just tensors; rigd never runs a checkpoint's code); "
                "pass a file saved by rigd") from e
        first = _first_words(e)
        raise TruncatedCheckpoint(
            f"checkpoint {str(path)!r}: unreadable, truncated or corrupt ({first}); re-save it "
            "or pick another") from e
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise RefusedCheckpoint(f"checkpoint {str(path)!r}: not a rigd checkpoint (a "
                                f"{type(payload).__name__} without format {FORMAT!r}); pass a file "
                                "saved by rigd")
    if payload.get("version") != VERSION:
        raise RefusedCheckpoint(f"checkpoint {str(path)!r}: expected version {VERSION}, found "
                                f"{payload.get('version')!r}; re-train or convert it")
    return payload


class RefusedCheckpoint(DataError):
    """A whole file that is not a plain rigd checkpoint (unsafe pickle, foreign dict, version)."""


class TruncatedCheckpoint(DataError):
    """A file that cannot be read to its end (cut short, corrupt, empty)."""


def _first_words(e: BaseException, limit: int = 100) -> str:
    """The first line of an exception's text, cut at a word boundary."""
    text = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    if len(text) <= limit:
        return text
    return text[:limit].rsplit(" ", 1)[0] + " …"


def move_aside(path) -> Path:
    """Rename a refused checkpoint to ``<name>.refused-<timestamp>`` (never overwrite it: it may
    be someone's work, or evidence); returns the new path."""
    path = Path(path)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    dest = path.with_name(f"{path.name}.refused-{stamp}")
    n = 1
    while dest.exists():
        dest = path.with_name(f"{path.name}.refused-{stamp}-{n}")
        n += 1
    os.rename(path, dest)
    return dest


def set_aside_unusable(folder, names, preset: str) -> list[str]:
    """Before a run resumes from ``folder``: every checkpoint of ``names`` there that cannot be
    used (refused, truncated, another preset) is renamed ``<name>.refused-<timestamp>``, so that
    this run's first save does not overwrite it. Returns one warning line per file moved."""
    notes = []
    for name in names:
        p = Path(folder) / name
        if not p.is_file():
            continue
        try:
            _check_preset(p, read_checkpoint(p), get_preset(preset))
        except DataError as e:
            dest = move_aside(p)
            notes.append(f"{e} — moved aside to {dest.name}, not overwritten")
    return notes


def load_weights(path, trainer) -> dict:
    """Only the network weights of ``path`` into ``trainer`` (optimizer and step start fresh):
    ``rigd train --init``. Another preset → DataError. Returns the checkpoint dict."""
    payload = read_checkpoint(path)
    _check_preset(path, payload, trainer.net.preset)
    try:
        trainer.net.load_state_dict(payload["trainer"]["model"])
    except (RuntimeError, KeyError, TypeError) as e:
        raise DataError(f"checkpoint {str(path)!r}: expected weights for preset "
                        f"{trainer.net.preset.name!r}, found mismatching tensors "
                        f"({_first_words(e)})") from e
    return payload


def preset_of(payload: dict) -> NetPreset:
    """The NetPreset a checkpoint was trained with (lists back to tuples)."""
    fields = {k: tuple(v) if isinstance(v, list) else v
              for k, v in payload["preset_fields"].items()}
    return NetPreset(**fields)


def _check_preset(path, payload: dict, want: NetPreset) -> None:
    got = preset_of(payload)
    # max_disp may differ: the weights do not depend on it for the "disparity" upsampling;
    # unguided weights load into a guided net (its guided stage as built, refine.py), not
    # the other way round
    loose = {"max_disp": 0, "guided": got.guided or want.guided}
    same = asdict(got) | loose == asdict(want) | {"max_disp": 0}
    if got.name != want.name:
        raise DataError(f"checkpoint {path}: expected network preset {want.name!r}, found "
                        f"{got.name!r}; pass --preset {got.name} or another checkpoint")
    if not same:
        # the same name, another architecture: a checkpoint written before a preset changed
        diff = [f"{k} {v!r} (here {getattr(want, k)!r})" for k, v in asdict(got).items()
                if k not in loose and getattr(want, k) != v]
        raise DataError(f"checkpoint {path}: preset {got.name!r} of another architecture: "
                        f"{', '.join(diff)}; start from the shipped weights, or carry the "
                        f"tensors that still fit over with `python -m "
                        f"benchmarks.change_max_disp {path} NEW.pt --max-disp {got.max_disp}`")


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
                            f"({_first_words(e)})") from e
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
                        f"mismatching tensors ({_first_words(e)})") from e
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


__all__ = ["save_checkpoint", "load_checkpoint", "load_weights", "move_aside", "RefusedCheckpoint",
           "TruncatedCheckpoint", "load_network", "read_checkpoint", "resolve_checkpoint",
           "DEFAULT_WEIGHTS", "PRESETS"]

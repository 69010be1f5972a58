"""Rig configuration: one YAML file → typed dataclasses, with one-line errors that name the key.

The loader is generic over the dataclasses below: every field's type annotation says what the
YAML may hold, and ``__post_init__``-free range checks live in ``_CHECKS`` so that an error can
name the full key path (``cameras.center.fps: expected a positive number, got 'thirty'``).
"""

from __future__ import annotations

import dataclasses
import difflib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin

import yaml

from rig.errors import ConfigError

RIG_KINDS = ("sim", "multi-eye", "moving-eye")
VIEW_NAMES = ("left", "center", "right", "top", "bottom")


@dataclass
class CameraConfig:
    """One camera. ``source`` is ``/dev/videoN``, a ``/dev/v4l/by-id/...`` path, an integer index,
    a video file or an image-sequence pattern (``dir/%06d.png``), all opened through OpenCV."""

    source: str = ""
    width: int = 1920
    height: int = 1080
    fps: float = 30.0
    fourcc: str = "MJPG"
    buffer_size: int = 4
    # Manual settings: None leaves the camera's own value. They must match across cameras,
    # or the photometric loss compares differently exposed images.
    exposure: float | None = None
    gain: float | None = None
    white_balance_k: float | None = None
    serial: str | None = None


@dataclass
class RailConfig:
    """The linear rail of a moving-eye rig."""

    backend: Literal["grbl", "tic"] = "grbl"
    port: str | None = None  # serial device or a pyserial URL (grbl)
    serial_number: str | None = None  # USB serial number (tic)
    baudrate: int = 115200
    steps_per_mm: float = 80.0
    stops_mm: list[float] = field(default_factory=lambda: [0.0, 40.0, 80.0])
    speed_mm_s: float = 20.0
    accel_mm_s2: float = 100.0
    settle_s: float = 0.3
    soft_limits_mm: list[float] = field(default_factory=lambda: [0.0, 300.0])
    home_on_start: bool = False
    timeout_s: float = 30.0


@dataclass
class RectifyConfig:
    """Rectified working size (what the network sees) and crop margin against vignetting."""

    width: int = 640
    height: int = 480
    crop_margin: float = 0.0  # fraction of the valid rectangle cut from each side


@dataclass
class LossWeights:
    photo: float = 1.0
    unc: float = 0.01
    mutual: float = 0.03
    smooth: float = 0.03


@dataclass
class FinetuneConfig:
    preset: Literal["small", "paper"] = "small"
    crop: list[int] = field(default_factory=lambda: [256, 512])  # [height, width]
    batch: int = 4
    lr: float = 1e-4
    loss_mode: Literal["2-images", "3-no-cross", "cross", "cross+mutual", "full"] = "full"
    loss_weights: LossWeights = field(default_factory=LossWeights)
    checkpoint_dir: str = "checkpoints"
    checkpoint_every: int = 100
    torch_threads: int = 1


@dataclass
class RerunConfig:
    sink: Literal["none", "save", "connect", "serve"] = "none"
    path: str = "rigd.rrd"  # for sink = save
    url: str = "rerun+http://127.0.0.1:9876/proxy"  # for sink = connect
    bind: str = "127.0.0.1"  # for sink = serve: loopback unless configured
    port: int = 9876
    web_port: int = 9090


@dataclass
class SimRigConfig:
    """The built-in simulated rig (kind: sim)."""

    views: list[str] = field(default_factory=lambda: ["left", "center", "right"])
    baseline_m: float = 0.04
    focal_px: float = 560.0
    fps: float = 10.0
    output: Literal["ideal", "raw"] = "ideal"
    seed: int = 0
    min_depth_m: float = 0.5
    max_depth_m: float = 8.0
    n_surfaces: int = 6
    drift_m_per_s: float = 0.05
    relayout_every: int = 50  # a fresh random layout after this many captures (0 = never)
    raw_width: int = 960
    raw_height: int = 540
    supersample: int = 2  # anti-aliasing factor per axis


@dataclass
class RigConfig:
    kind: Literal["sim", "multi-eye", "moving-eye"] = "sim"
    name: str = "rig"
    cameras: dict[str, CameraConfig] = field(default_factory=dict)
    rail: RailConfig | None = None
    sim: SimRigConfig = field(default_factory=SimRigConfig)
    calibration: str | None = None
    baseline_m: float = 0.04  # nominal spacing (multi-eye); calibration overrides it
    max_skew_s: float | None = None  # multi-eye sync bound; default half a frame period
    rectify: RectifyConfig = field(default_factory=RectifyConfig)
    buffer_capacity: int = 64
    finetune: FinetuneConfig = field(default_factory=FinetuneConfig)
    rerun: RerunConfig = field(default_factory=RerunConfig)
    source_path: str | None = None  # the file this was loaded from (not a YAML key)


# Range checks by key name within a dataclass: (predicate, expectation text).
_POSITIVE = (lambda v: v > 0, "a positive number")
_NONNEG = (lambda v: v >= 0, "a number ≥ 0")
_CHECKS: dict[type, dict[str, tuple[typing.Callable[[Any], bool], str]]] = {
    CameraConfig: {
        "width": _POSITIVE,
        "height": _POSITIVE,
        "fps": _POSITIVE,
        "buffer_size": (lambda v: 1 <= v <= 10, "an integer from 1 to 10"),
        "fourcc": (lambda v: len(v) == 4, "a four-character code such as MJPG or YUYV"),
        "gain": _NONNEG,
        "white_balance_k": (lambda v: 1000 <= v <= 15000, "a colour temperature from 1000 to 15000 K"),
    },
    RailConfig: {
        "steps_per_mm": _POSITIVE,
        "speed_mm_s": _POSITIVE,
        "accel_mm_s2": _POSITIVE,
        "settle_s": _NONNEG,
        "timeout_s": _POSITIVE,
        "baudrate": _POSITIVE,
        "stops_mm": (lambda v: len(v) >= 2, "a list of at least two stop positions"),
        "soft_limits_mm": (lambda v: len(v) == 2 and v[0] < v[1], "[min, max] with min < max"),
    },
    RectifyConfig: {
        "width": _POSITIVE,
        "height": _POSITIVE,
        "crop_margin": (lambda v: 0 <= v < 0.5, "a fraction from 0 to 0.5"),
    },
    FinetuneConfig: {
        "crop": (lambda v: len(v) == 2 and all(x > 0 for x in v), "[height, width] in px"),
        "batch": _POSITIVE,
        "lr": _POSITIVE,
        "checkpoint_every": _POSITIVE,
        "torch_threads": _POSITIVE,
    },
    SimRigConfig: {
        "baseline_m": _POSITIVE,
        "min_depth_m": _POSITIVE,
        "max_depth_m": _POSITIVE,
        "n_surfaces": _NONNEG,
        "drift_m_per_s": _NONNEG,
        "relayout_every": _NONNEG,
        "raw_width": _POSITIVE,
        "raw_height": _POSITIVE,
        "supersample": (lambda v: 1 <= v <= 4, "an integer from 1 to 4"),
        "focal_px": _POSITIVE,
        "fps": _POSITIVE,
        "views": (
            lambda v: "center" in v and len(v) >= 2 and all(x in VIEW_NAMES for x in v),
            f"a list of view names from {list(VIEW_NAMES)} that includes center",
        ),
    },
    RerunConfig: {"port": _POSITIVE, "web_port": _POSITIVE},
    RigConfig: {
        "baseline_m": _POSITIVE,
        "buffer_capacity": _POSITIVE,
        "max_skew_s": _POSITIVE,
    },
}


def _describe(value: Any) -> str:
    return repr(value) if not isinstance(value, (dict, list)) else type(value).__name__


def _expected(tp: Any) -> str:
    if tp is bool:
        return "true or false"
    if tp is int:
        return "an integer"
    if tp is float:
        return "a number"
    if tp is str:
        return "a string"
    origin = get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    if origin in (list, tuple):
        return f"a list of {_expected(get_args(tp)[0]).removeprefix('a ').removeprefix('an ')}s"
    if origin is dict:
        return "a mapping"
    if dataclasses.is_dataclass(tp):
        return "a mapping"
    return str(tp)


def _convert(tp: Any, value: Any, path: str) -> Any:
    """Convert a YAML value to the annotated type, or raise ConfigError naming ``path``."""
    origin = get_origin(tp)
    if origin in (Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _convert(inner[0], value, path)
    if tp is Any:
        return value
    if origin is Literal:
        if value not in get_args(tp):
            close = difflib.get_close_matches(str(value), [str(a) for a in get_args(tp)], n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ConfigError(f"{path}: expected {_expected(tp)}, got {_describe(value)}{hint}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true or false, got {_describe(value)}")
        return value
    if tp in (int, float):
        ok = isinstance(value, int) if tp is int else isinstance(value, (int, float))
        if isinstance(value, bool) or not ok:
            raise ConfigError(f"{path}: expected {_expected(tp)}, got {_describe(value)}")
        return tp(value)
    if tp is str:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return str(value)  # e.g. a camera index ``source: 0``
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {_describe(value)}")
        return value
    if origin in (list, tuple):
        if not isinstance(value, list):
            raise ConfigError(f"{path}: expected {_expected(tp)}, got {_describe(value)}")
        (item_tp,) = get_args(tp)[:1]
        return [_convert(item_tp, v, f"{path}[{i}]") for i, v in enumerate(value)]
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: expected a mapping, got {_describe(value)}")
        _, val_tp = get_args(tp)
        return {str(k): _convert(val_tp, v, f"{path}.{k}") for k, v in value.items()}
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, path)
    raise TypeError(f"unsupported config type {tp!r} at {path}")  # programming error


def _build(cls: type, data: Any, path: str) -> Any:
    prefix = f"{path}." if path else ""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path or 'rig file'}: expected a mapping, got {_describe(data)}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name != "source_path"}
    for key in data:
        if key not in fields:
            close = difflib.get_close_matches(str(key), list(fields), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else f"; known keys: {', '.join(fields)}"
            raise ConfigError(f"{prefix}{key}: unknown key{hint}")
    kwargs = {}
    checks = _CHECKS.get(cls, {})
    for name in fields:
        if name not in data:
            continue
        try:
            value = _convert(hints[name], data[name], f"{prefix}{name}")
        except ConfigError:
            if name not in checks:
                raise
            # A wrong type where a range is also known: say the whole expectation at once.
            raise ConfigError(
                f"{prefix}{name}: expected {checks[name][1]}, got {_describe(data[name])}"
            ) from None
        if name in checks and value is not None:
            ok, what = checks[name]
            if not ok(value):
                raise ConfigError(f"{prefix}{name}: expected {what}, got {_describe(data[name])}")
        kwargs[name] = value
    return cls(**kwargs)


def _validate_rig(cfg: RigConfig, base: Path | None) -> None:
    """Cross-field checks: what a kind needs, and that referenced files exist."""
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
    if cfg.sim.min_depth_m >= cfg.sim.max_depth_m:
        raise ConfigError(
            f"sim.min_depth_m: expected less than sim.max_depth_m ({cfg.sim.max_depth_m}), got {cfg.sim.min_depth_m}"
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
    cfg = _build(RigConfig, data, "")
    _validate_rig(cfg, base)
    return cfg


BUILTIN_SIM = Path(__file__).resolve().parent / "examples" / "sim.yaml"


def load_rig(path: str | Path | None) -> RigConfig:
    """Load a rig file; ``None`` gives the built-in simulated rig (``rig/examples/sim.yaml``)."""
    if path is None:
        cfg = load_rig(BUILTIN_SIM)
        cfg.name = "built-in sim"
        return cfg
    p = Path(path)
    if not p.exists():
        raise ConfigError(f"rig file {str(p)!r} not found; pass an existing YAML file or omit --rig for the sim rig")
    if not p.is_file():
        raise ConfigError(f"rig file {str(p)!r} is not a file")
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise ConfigError(f"rig file {str(p)!r}:{where}: malformed YAML ({problem})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"rig file {str(p)!r}: not UTF-8 text") from None
    cfg = parse_rig(data, base=p.parent)
    cfg.source_path = str(p)
    return cfg


def to_dict(cfg: Any) -> dict:
    """A plain dict of a config (for meta.json and checkpoints)."""
    d = dataclasses.asdict(cfg)
    d.pop("source_path", None)
    return d

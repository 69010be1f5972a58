"""The calibration file: one YAML document a person can read, written atomically.

Layout (version 1)::

    format: rigd-calibration
    version: 1
    id: calib-20261214T030000Z-1a2b3c4d   # stored in every recorded scene
    date: 2026-12-14T03:00:00Z
    rig_kind: multi-eye                   # or moving-eye
    board: checkerboard:9x6:25
    reference: center
    views: [left, center, right]          # left to right (then top, bottom)
    image_size: [1920, 1080]              # raw width, height of every camera
    rectified:
      size: [640, 360]                    # working width, height
      K: [[f, 0, cx], [0, f, cy], [0, 0, 1]]   # shared by every rectified view
      R_rect: …                           # world (reference camera) → rectified
      crop: [x, y, width, height]         # valid rectangle in the unscaled rectified plane
      focal_unscaled: f0
    baselines_m: {left: 0.04, right: 0.04}
    cameras:
      left:
        image_size: [1920, 1080]
        K: …  dist: [k1, k2, p1, p2, k3]
        rotation: …  center_m: […]         # world → camera, camera centre (m)
        R: …  P: …                         # OpenCV rectification rotation and projection
        position_m: -0.04                  # signed, along its rig axis
        axis: x
        rms_px: 0.21                       # intrinsic reprojection RMS
        extrinsic_rms_px: 0.25             # stereo (or rail) reprojection RMS
        views: 18
    extra: {…}                            # diagnostics (line residual, rail direction, …)
"""

from __future__ import annotations

import datetime as _dt
import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from calibration.collinear import CameraGeometry
from rig.atomic import atomic_write
from rig.errors import DataError
from rig.views import rig_order

FORMAT = "rigd-calibration"
VERSION = 1
SUPPORTED_VERSIONS = (1,)


@dataclass
class CameraCalibration:
    """One camera (or rail stop). K (3, 3) px; dist (5,); rotation (3, 3) world→camera;
    center_m (3,) m; image_size (width, height) px; R (3, 3) camera→rectified; P (3, 4)
    rectified projection at the working size; position_m signed baseline along ``axis``."""

    K: np.ndarray
    dist: np.ndarray
    rotation: np.ndarray
    center_m: np.ndarray
    image_size: tuple[int, int]
    R: np.ndarray
    P: np.ndarray
    position_m: float
    axis: str = "x"
    rms_px: float = float("nan")
    extrinsic_rms_px: float | None = None
    views: int = 0

    def geometry(self) -> CameraGeometry:
        return CameraGeometry(self.K, self.dist, self.rotation, self.center_m, self.image_size)


@dataclass
class Calibration:
    """A whole rig's calibration and rectification (mirrors the file, see the module docstring).

    rectified_size: (width, height) px. K_rect: (3, 3) shared rectified camera matrix.
    R_rect: (3, 3) world → rectified. crop: (x, y, width, height) unscaled rectified plane."""

    rig_kind: str
    reference: str
    cameras: dict[str, CameraCalibration]
    rectified_size: tuple[int, int]
    K_rect: np.ndarray
    R_rect: np.ndarray
    crop: tuple[float, float, float, float]
    focal_unscaled: float
    board: str
    id: str = ""
    date: str = ""
    version: int = VERSION
    extra: dict = field(default_factory=dict)

    @property
    def views(self) -> list[str]:
        return rig_order(self.cameras)

    @property
    def focal_px(self) -> float:
        """Rectified focal length at the working size (px)."""
        return float(self.K_rect[0, 0])

    @property
    def positions_m(self) -> dict[str, float]:
        return {v: c.position_m for v, c in self.cameras.items()}

    @property
    def baselines_m(self) -> dict[str, float]:
        return {v: abs(c.position_m) for v, c in self.cameras.items() if v != self.reference}

    @property
    def image_size(self) -> tuple[int, int]:
        """Raw (width, height) of the reference camera."""
        return self.cameras[self.reference].image_size


def _num(x: float) -> float:
    return float(f"{float(x):.12g}")


def _mat(a) -> list:
    a = np.asarray(a, np.float64)
    return [_num(v) for v in a] if a.ndim == 1 else [[_num(v) for v in row] for row in a]


class _Dumper(yaml.SafeDumper):
    pass


def _represent_list(dumper, data):
    # Rows of numbers on one line ("[f, 0, cx]"), nested lists as one row per line.
    flow = all(not isinstance(x, (list, dict)) for x in data)
    return dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=flow)


_Dumper.add_representer(list, _represent_list)


def to_dict(cal: Calibration) -> dict:
    """The plain YAML-ready mapping of a calibration."""
    cams = {}
    for v in cal.views:
        c = cal.cameras[v]
        cams[v] = {
            "image_size": [int(c.image_size[0]), int(c.image_size[1])],
            "K": _mat(c.K), "dist": _mat(c.dist),
            "rotation": _mat(c.rotation), "center_m": _mat(c.center_m),
            "R": _mat(c.R), "P": _mat(c.P),
            "position_m": _num(c.position_m), "axis": c.axis,
            "rms_px": _num(c.rms_px),
            "extrinsic_rms_px": None if c.extrinsic_rms_px is None else _num(c.extrinsic_rms_px),
            "views": int(c.views),
        }
    return {
        "format": FORMAT, "version": int(cal.version), "id": cal.id, "date": cal.date,
        "rig_kind": cal.rig_kind, "board": cal.board, "reference": cal.reference,
        "views": cal.views, "image_size": list(cal.image_size),
        "rectified": {
            "size": [int(cal.rectified_size[0]), int(cal.rectified_size[1])],
            "K": _mat(cal.K_rect), "R_rect": _mat(cal.R_rect),
            "crop": [_num(v) for v in cal.crop], "focal_unscaled": _num(cal.focal_unscaled),
        },
        "baselines_m": {v: _num(b) for v, b in cal.baselines_m.items()},
        "cameras": cams,
        "extra": _plain(cal.extra),
    }


def _plain(obj):
    """numpy → plain Python for YAML."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _mat(obj) if obj.dtype.kind == "f" else obj.tolist()
    if isinstance(obj, (np.floating, float)):
        return _num(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def new_identity(cal: Calibration, now: _dt.datetime | None = None) -> tuple[str, str]:
    """(id, date) for a fresh calibration: UTC date + a hash of its numbers."""
    now = now or _dt.datetime.now(_dt.timezone.utc)
    body = to_dict(cal)
    body.pop("id"), body.pop("date")
    digest = hashlib.sha1(yaml.dump(body, Dumper=_Dumper, sort_keys=True).encode()).hexdigest()[:8]
    return f"calib-{now:%Y%m%dT%H%M%SZ}-{digest}", now.strftime("%Y-%m-%dT%H:%M:%SZ")


def dumps(cal: Calibration) -> str:
    head = "# rigd calibration — written by `rigd calibrate`; see calibration/calibfile.py\n"
    return head + yaml.dump(to_dict(cal), Dumper=_Dumper, sort_keys=False, allow_unicode=True,
                            width=120)


def save_calibration(cal: Calibration, path: str | Path) -> Path:
    """Write ``cal`` to ``path`` atomically (temporary file in the same folder, fsync, rename);
    gives it an id and date first when it has none. Returns the path."""
    p = Path(path)
    if not cal.id:
        cal.id, cal.date = new_identity(cal)
    if not p.parent.is_dir():
        raise DataError(f"calibration output {str(p)!r}: folder {str(p.parent)!r} does not exist")
    atomic_write(p, dumps(cal).encode("utf-8"))
    return p


def _get(d: dict, key: str, where: str, path: Path):
    if not isinstance(d, dict) or key not in d:
        raise DataError(f"calibration {str(path)!r}: missing '{where}{key}'; the file is "
                        f"incomplete — re-run `rigd calibrate`")
    return d[key]


def _array(value, shape, where: str, path: Path) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        a = None
    if a is None or a.shape != shape or not np.all(np.isfinite(a)):
        got = "non-numeric" if a is None else f"shape {a.shape}"
        raise DataError(f"calibration {str(path)!r}: '{where}' expected {shape} finite numbers, "
                        f"got {got}; re-run `rigd calibrate`")
    return a


def _size(value, where: str, path: Path) -> tuple[int, int]:
    a = _array(value, (2,), where, path)
    return int(a[0]), int(a[1])


def parse_calibration(data, path: Path) -> Calibration:
    """Build a Calibration from parsed YAML, or raise DataError naming the bad key."""
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise DataError(f"calibration {str(path)!r}: not a rigd calibration file (expected "
                        f"'format: {FORMAT}'); pass the file written by `rigd calibrate`")
    version = data.get("version")
    if version not in SUPPORTED_VERSIONS:
        raise DataError(f"calibration {str(path)!r}: format version {version!r}, this rigd reads "
                        f"{list(SUPPORTED_VERSIONS)}; upgrade rigd or re-run `rigd calibrate`")
    cams_d = _get(data, "cameras", "", path)
    if not isinstance(cams_d, dict) or len(cams_d) < 2:
        raise DataError(f"calibration {str(path)!r}: 'cameras' expected at least two cameras, "
                        f"got {cams_d!r:.60}")
    cameras = {}
    for v, c in cams_d.items():
        w = f"cameras.{v}."
        cameras[str(v)] = CameraCalibration(
            K=_array(_get(c, "K", w, path), (3, 3), w + "K", path),
            dist=_array(_get(c, "dist", w, path), (5,), w + "dist", path),
            rotation=_array(_get(c, "rotation", w, path), (3, 3), w + "rotation", path),
            center_m=_array(_get(c, "center_m", w, path), (3,), w + "center_m", path),
            image_size=_size(_get(c, "image_size", w, path), w + "image_size", path),
            R=_array(_get(c, "R", w, path), (3, 3), w + "R", path),
            P=_array(_get(c, "P", w, path), (3, 4), w + "P", path),
            position_m=float(_array(_get(c, "position_m", w, path), (), w + "position_m", path)),
            axis=str(c.get("axis", "x")),
            rms_px=float(c.get("rms_px") if c.get("rms_px") is not None else float("nan")),
            extrinsic_rms_px=c.get("extrinsic_rms_px"),
            views=int(c.get("views") or 0),
        )
    rect = _get(data, "rectified", "", path)
    reference = str(_get(data, "reference", "", path))
    if reference not in cameras:
        raise DataError(f"calibration {str(path)!r}: reference {reference!r} is not one of the "
                        f"cameras {sorted(cameras)}")
    return Calibration(
        rig_kind=str(data.get("rig_kind", "multi-eye")),
        reference=reference,
        cameras=cameras,
        rectified_size=_size(_get(rect, "size", "rectified.", path), "rectified.size", path),
        K_rect=_array(_get(rect, "K", "rectified.", path), (3, 3), "rectified.K", path),
        R_rect=_array(_get(rect, "R_rect", "rectified.", path), (3, 3), "rectified.R_rect", path),
        crop=tuple(_array(_get(rect, "crop", "rectified.", path), (4,), "rectified.crop", path)),
        focal_unscaled=float(rect.get("focal_unscaled") or 0.0),
        board=str(data.get("board", "")),
        id=str(_get(data, "id", "", path)),
        date=str(data.get("date", "")),
        version=int(version),
        extra=data.get("extra") or {},
    )


def _fmt_size(s) -> str:
    return f"{s[0]}×{s[1]}"


def load_calibration(
    path: str | Path,
    views=None,
    image_size: tuple[int, int] | dict[str, tuple[int, int]] | None = None,
) -> Calibration:
    """Read a calibration file and check that it fits the rig.

    views: the rig's view names (the camera set must match exactly).
    image_size: raw (width, height) of every camera, or view → (width, height).
    Raises DataError (one line) for a missing or malformed file, an unknown format version, or
    a calibration made for other cameras or another resolution.
    """
    p = Path(path)
    if not p.is_file():
        raise DataError(f"calibration {str(p)!r} not found; run `rigd calibrate` to make one "
                        f"or fix the path")
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark else ""
        raise DataError(f"calibration {str(p)!r}:{where}: malformed YAML; re-run "
                        f"`rigd calibrate`") from None
    except UnicodeDecodeError:
        raise DataError(f"calibration {str(p)!r}: not UTF-8 text") from None
    cal = parse_calibration(data, p)
    if views is not None and set(views) != set(cal.cameras):
        raise DataError(
            f"calibration {str(p)!r}: made for {len(cal.cameras)} cameras "
            f"({', '.join(cal.views)}), the rig has {len(set(views))} "
            f"({', '.join(rig_order(set(views)))}); calibrate this rig with `rigd calibrate`"
        )
    if image_size is not None:
        sizes = image_size if isinstance(image_size, dict) else {v: image_size for v in cal.cameras}
        for v, size in sizes.items():
            if v in cal.cameras and tuple(int(x) for x in size) != tuple(cal.cameras[v].image_size):
                raise DataError(
                    f"calibration {str(p)!r}: camera {v!r} was calibrated at "
                    f"{_fmt_size(cal.cameras[v].image_size)}, it now delivers {_fmt_size(size)}; "
                    f"re-calibrate at this resolution or set the camera's width/height back"
                )
    return cal


def load_for_rig(cfg) -> Calibration:
    """Load ``cfg.calibration`` (a rig file: :class:`capture.source.RigSpec` with ``calibration``) and check it fits that rig:
    its camera names (multi-eye, sim), stop count (moving-eye) and raw image sizes."""
    if not cfg.calibration:
        raise DataError(f"rig {cfg.name!r} has no calibration file; run `rigd calibrate` and set "
                        f"`calibration: FILE` in the rig file")
    if cfg.kind == "multi-eye":
        sizes = {v: (c.width, c.height) for v, c in cfg.cameras.items()}
        return load_calibration(cfg.calibration, views=list(cfg.cameras), image_size=sizes)
    if cfg.kind == "sim":
        # the sim source renders raw frames at the rig file's sim.raw_width × sim.raw_height
        return load_calibration(cfg.calibration, views=list(cfg.sim.views),
                                image_size=(cfg.sim.raw_width, cfg.sim.raw_height))
    (cam,) = cfg.cameras.values()  # moving-eye: one camera, validated by the rig loader
    cal = load_calibration(cfg.calibration, image_size=(cam.width, cam.height))
    stops = len(cfg.rail.stops_mm) if cfg.rail is not None else len(cal.cameras)
    if len(cal.cameras) != stops:
        raise DataError(
            f"calibration {cfg.calibration!r}: made for {len(cal.cameras)} rail stops "
            f"({', '.join(cal.views)}), the rail has {stops}; re-calibrate after changing "
            f"rail.stops_mm"
        )
    return cal

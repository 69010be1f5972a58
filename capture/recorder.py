"""Scenes on disk: an atomic writer and a reader for our layout and the paper's released one.

Our layout, one folder per scene::

    DIR/<scene id>/<view>.png            RGB views (PNG, lossless)
    DIR/<scene id>/disparity.png         ground truth of the center view, uint16 = disparity × 256, 0 = unknown
    DIR/<scene id>/occlusion_<view>.png  uint8, 255 where the center pixel is hidden in <view>
    DIR/<scene id>/meta.json             written last: timestamps, ids, baselines, focal, settings, version

A scene is built in ``DIR/.tmp-<scene id>/``: every file is fsynced, then the folder is renamed
into place and ``DIR`` is fsynced, so a crash at any moment (even ``kill -9``) leaves either a
complete scene or a ``.tmp-`` folder that the reader ignores. A scene is reported written only
after that rename is durable.

The paper's layout (``<scene>/view0.png view1.png view2.png``, left to right) is read too.
"""

from __future__ import annotations

import errno
import hashlib
import json
import logging
import os
import shutil
import time
from pathlib import Path

import cv2
import numpy as np

from capture.multiview import Multiview
from rig import __version__
from rig.atomic import fsync_dir as _fsync_dir
from rig.atomic import write_durably as _write_bytes
from rig.errors import DataError
from rig.views import rig_order

META = "meta.json"
GT_NAME = "disparity.png"
TMP_PREFIX = ".tmp-"
PAPER_VIEWS = ("left", "center", "right")  # view0, view1, view2
FORMAT_VERSION = 1
HASH_KEY = "center_hash"

log = logging.getLogger("rigd.capture.recorder")


def image_hash(image: np.ndarray) -> str:
    """A content hash of an image's pixels (shape and dtype included): equal images, equal
    hashes, however they were encoded on disk."""
    img = np.ascontiguousarray(image)
    h = hashlib.blake2b(f"{img.shape}|{img.dtype}|".encode(), digest_size=16)
    h.update(img.data)
    return h.hexdigest()


def read_image_rgb(path: str | Path) -> np.ndarray | None:
    """A PNG/JPEG as written by rigd (RGB for colour), or None when unreadable."""
    if not Path(path).is_file():
        return None
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is not None and img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return img


def hash_view(views) -> str:
    """The view a scene's content hash is taken of: the center, else the middle one."""
    views = list(views)
    return "center" if "center" in views else views[len(views) // 2]


def _png(image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise DataError(f"could not encode a {image.shape} {image.dtype} image as PNG")
    return buf.tobytes()


def encode_disparity(disp: np.ndarray) -> np.ndarray:
    """(H, W) float disparity in px → uint16 (× 256, rounded), 0 where unknown or ≤ 0."""
    d = np.nan_to_num(np.asarray(disp, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    return np.clip(np.round(d * 256.0), 0, 65535).astype(np.uint16)


def decode_disparity(raw: np.ndarray) -> np.ndarray:
    """uint16 (× 256) → float32 px; 0 stays 0 (unknown)."""
    return raw.astype(np.float32) / 256.0


def scene_meta(mv: Multiview) -> dict:
    """The meta.json content of a Multiview (everything but the pixels)."""
    h, w = mv.size
    return {
        "format_version": FORMAT_VERSION,
        "software": f"rigd {__version__}",
        "seq": mv.seq,
        "wall_time": mv.wall_time,
        "wall_time_iso": time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(mv.wall_time)),
        "rig_kind": mv.rig_kind,
        "views": mv.views,
        "size": [h, w],
        "rectified": mv.rectified,
        "focal_px": mv.focal_px,
        "calibration_id": mv.calibration_id,
        "positions_m": {v: float(mv.positions_m[v]) for v in mv.views if v in mv.positions_m},
        "timestamps_ns": {v: int(t) for v, t in mv.timestamps_ns.items()},
        "camera_ids": dict(mv.camera_ids),
        "camera_settings": mv.camera_settings,
        "has_gt": mv.gt_disparity is not None,
        "occlusion_views": sorted(mv.occlusion),
        "extra": mv.extra,
        HASH_KEY: image_hash(mv.images[hash_view(mv.views)]),
    }


def encode_scene(mv: Multiview) -> list[tuple[str, bytes]]:
    """The files of a scene folder as (name, bytes), meta.json last."""
    files = [(f"{v}.png", _png(cv2.cvtColor(mv.images[v], cv2.COLOR_RGB2BGR))) for v in mv.views]
    if mv.gt_disparity is not None:
        files.append((GT_NAME, _png(encode_disparity(mv.gt_disparity))))
    for v, mask in sorted(mv.occlusion.items()):
        files.append((f"occlusion_{v}.png", _png(np.where(mask, 255, 0).astype(np.uint8))))
    files.append((META, json.dumps(scene_meta(mv), indent=1, default=_json_default).encode()))
    return files


class SceneWriter:
    """Writes Multiviews as scene folders under ``out_dir``, atomically.

    Raises DataError when ``out_dir`` is a file, cannot be created or written, or the disk fills
    up; the scene being written is then removed and every scene reported before stays intact.

    dedupe: a scene whose center view is identical (content hash) to one already in ``out_dir``
    (or written by this writer) is not written: :meth:`write` returns None and counts it in
    ``duplicates``, with a warning the first time.
    """

    def __init__(self, out_dir: str | Path, dedupe: bool = False):
        self.out_dir = Path(out_dir)
        self.written = 0
        self.bytes_written = 0
        self.duplicates = 0
        self._hashes: dict[str, str] | None = None
        if self.out_dir.exists() and not self.out_dir.is_dir():
            raise DataError(f"--out {str(self.out_dir)!r} is a file, not a folder; choose a folder path")
        try:
            self.out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise DataError(
                f"--out {str(self.out_dir)!r}: cannot create the folder ({e.strerror}); choose a writable path"
            ) from None
        if not os.access(self.out_dir, os.W_OK | os.X_OK):
            raise DataError(f"--out {str(self.out_dir)!r} is not writable; fix its permissions or choose another folder")
        self._sweep_stale_tmp()
        if dedupe:
            self._hashes = self._existing_hashes()

    def _existing_hashes(self) -> dict[str, str]:
        """center-view hash → scene name, of the scenes already in ``out_dir`` (from meta.json,
        else by reading the center view)."""
        hashes: dict[str, str] = {}
        for p in sorted(self.out_dir.iterdir()):
            if not is_scene(p):
                continue
            digest = None
            try:
                meta = json.loads((p / META).read_text(encoding="utf-8"))
                digest = meta.get(HASH_KEY) if isinstance(meta, dict) else None
                views = meta.get("views") if isinstance(meta, dict) else None
                if not digest and isinstance(views, list) and views:
                    img = read_image_rgb(p / f"{hash_view(views)}.png")
                    digest = image_hash(img) if img is not None else None
            except (OSError, ValueError):
                img = read_image_rgb(p / "view1.png")  # the paper's layout: view1 is the center
                digest = image_hash(img) if img is not None else None
            if digest:
                hashes.setdefault(digest, p.name)
        return hashes

    def _sweep_stale_tmp(self) -> None:
        # Leftovers of a killed run: never complete, never reported, safe to drop.
        for p in self.out_dir.glob(TMP_PREFIX + "*"):
            shutil.rmtree(p, ignore_errors=True)

    def scene_id(self, mv: Multiview) -> str:
        stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(mv.wall_time))
        ms = int((mv.wall_time % 1) * 1000)
        return f"{stamp}-{ms:03d}-{mv.seq:06d}"

    def write(self, mv: Multiview) -> Path | None:
        """Write one scene; return its final folder once it is durable on disk (None: a
        duplicate, not written; only with ``dedupe``)."""
        if self._hashes is not None:
            digest = image_hash(mv.images[hash_view(mv.views)])
            same = self._hashes.get(digest)
            if same is not None:
                self.duplicates += 1
                (log.warning if self.duplicates == 1 else log.debug)(
                    "scene identical to %s already in %s (same center view): not written%s",
                    same, self.out_dir, "; further duplicates are counted in the summary"
                    if self.duplicates == 1 else "")
                return None
        sid = self.scene_id(mv)
        final = self.out_dir / sid
        n = 1
        while final.exists():  # two scenes within a millisecond with the same seq: keep both
            final = self.out_dir / f"{sid}-{n}"
            n += 1
        tmp = self.out_dir / (TMP_PREFIX + final.name)
        files = encode_scene(mv)
        try:
            tmp.mkdir()
            for name, data in files:
                _write_bytes(tmp / name, data)
            _fsync_dir(tmp)
            os.rename(tmp, final)
            _fsync_dir(self.out_dir)
        except OSError as e:
            shutil.rmtree(tmp, ignore_errors=True)
            if e.errno in (errno.ENOSPC, errno.EDQUOT):
                raise DataError(
                    f"disk full while writing scene {final.name} to {str(self.out_dir)!r}: free space or "
                    f"choose another --out; the {self.written} scene(s) written before are complete"
                ) from None
            raise DataError(
                f"cannot write scene {final.name} to {str(self.out_dir)!r} ({e.strerror}); "
                f"the {self.written} scene(s) written before are complete"
            ) from None
        self.written += 1
        self.bytes_written += sum(len(d) for _, d in files)
        if self._hashes is not None:
            self._hashes[digest] = final.name
        return final


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def is_scene(path: Path) -> bool:
    """True for a complete scene folder of either layout (never a ``.tmp-`` one)."""
    if path.name.startswith(TMP_PREFIX) or not path.is_dir():
        return False
    if (path / META).is_file():
        return True
    return all((path / f"view{i}.png").is_file() for i in range(3))


def find_scenes(root: str | Path) -> list[Path]:
    """All complete scenes at or below ``root``, sorted by path."""
    root = Path(root)
    if not root.exists():
        raise DataError(f"--data {str(root)!r} not found; pass a folder of recorded scenes")
    if is_scene(root):
        return [root]
    found = []
    for dirpath, dirnames, _ in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith(TMP_PREFIX))
        p = Path(dirpath)
        if p != root and is_scene(p):
            found.append(p)
            dirnames[:] = []  # a scene's folder holds no scenes
    return sorted(found)


def _read_rgb(path: Path) -> np.ndarray:
    if not path.is_file():
        raise DataError(f"scene file {str(path)!r} is missing; the scene is incomplete")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DataError(f"scene image {str(path)!r} cannot be decoded; the file is corrupt or not an image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _read_gray(path: Path, flags: int) -> np.ndarray:
    img = cv2.imread(str(path), flags)
    if img is None:
        raise DataError(f"scene file {str(path)!r} cannot be decoded; the file is corrupt")
    return img


def read_scene(path: str | Path) -> Multiview:
    """Load one scene folder (our layout or the paper's) as a Multiview."""
    path = Path(path)
    if not is_scene(path):
        raise DataError(
            f"{str(path)!r} is not a scene folder (expected meta.json and <view>.png, or view0.png view1.png view2.png)"
        )
    meta_path = path / META
    if not meta_path.is_file():
        return _read_paper_scene(path)
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as e:
        raise DataError(f"scene metadata {str(meta_path)!r} is unreadable ({e}); the scene is corrupt") from None
    if meta.get("format_version", 0) > FORMAT_VERSION:
        raise DataError(
            f"scene {str(path)!r} has format version {meta.get('format_version')}, this rigd reads ≤ {FORMAT_VERSION}; upgrade rigd"
        )
    _check_meta(meta, meta_path)
    try:
        views = rig_order(meta["views"])
    except (ValueError, TypeError) as e:
        raise DataError(f"scene metadata {str(meta_path)!r}: expected rigd view names, found "
                        f"{meta['views']!r} ({e}); the scene is not rigd's") from None
    images = {v: _read_rgb(path / f"{v}.png") for v in views}
    gt = None
    if meta.get("has_gt") and (path / GT_NAME).is_file():
        gt = decode_disparity(_read_gray(path / GT_NAME, cv2.IMREAD_UNCHANGED))
    sizes = {v: im.shape[:2] for v, im in images.items()}
    if len(set(sizes.values())) != 1:
        raise DataError(f"scene {str(path)!r}: expected one size for all views, found {sizes}; "
                        "the scene is corrupt")
    size = next(iter(sizes.values()))
    if gt is not None and gt.shape[:2] != size:
        raise DataError(f"scene {str(path)!r}: expected ground truth {GT_NAME} of the views' size "
                        f"{size[0]}×{size[1]}, found {gt.shape[0]}×{gt.shape[1]}; the scene is corrupt")
    occ = {
        v: _read_gray(path / f"occlusion_{v}.png", cv2.IMREAD_GRAYSCALE) > 127
        for v in meta.get("occlusion_views", [])
        if (path / f"occlusion_{v}.png").is_file()
    }
    return Multiview(
        images=images,
        timestamps_ns={v: int(t) for v, t in meta.get("timestamps_ns", {}).items()},
        positions_m={v: float(x) for v, x in meta["positions_m"].items()},
        rig_kind=meta.get("rig_kind", "unknown"),
        rectified=bool(meta.get("rectified", True)),
        focal_px=meta.get("focal_px"),
        calibration_id=meta.get("calibration_id"),
        camera_ids=meta.get("camera_ids", {}),
        camera_settings=meta.get("camera_settings", {}),
        gt_disparity=gt,
        occlusion=occ,
        seq=int(meta.get("seq", 0)),
        wall_time=float(meta.get("wall_time", 0.0)),
        extra={**meta.get("extra", {}), "path": str(path)},
    )


def _check_meta(meta, meta_path: Path) -> None:
    """A meta.json that rigd did not write (another tool's, hand-edited) → one DataError, not a
    KeyError deep in the reader."""
    if not isinstance(meta, dict):
        raise DataError(f"scene metadata {str(meta_path)!r}: expected a JSON object written by "
                        f"`rigd capture`, found a {type(meta).__name__}; the folder is not a rigd scene")
    missing = [k for k in ("views", "positions_m") if k not in meta]
    if missing:
        raise DataError(f"scene metadata {str(meta_path)!r}: expected rigd's keys, found no "
                        f"{' or '.join(missing)}; the folder is not a rigd scene (another tool's "
                        "meta.json?): move it out of the data folder")
    if not isinstance(meta["views"], list) or not isinstance(meta["positions_m"], dict):
        raise DataError(f"scene metadata {str(meta_path)!r}: expected a list of views and a mapping "
                        "of positions; the folder is not a rigd scene")
    unknown = [v for v in meta["views"] if v not in meta["positions_m"]]
    if unknown:
        raise DataError(f"scene metadata {str(meta_path)!r}: expected a position for every view, "
                        f"found none for {unknown}; the scene is corrupt")


def screen_scenes(paths: list[Path], log=None) -> tuple[list[Path], list[tuple[Path, str]]]:
    """Read every scene once: (the good ones, [(bad one, why)]). A command reading a folder
    skips the bad ones with one counted warning each, instead of stopping at the first."""
    good, bad = [], []
    for p in paths:
        try:
            read_scene(p)
            good.append(p)
        except DataError as e:
            bad.append((p, str(e)))
            if log is not None:
                log.warning("skipping bad scene %d: %s", len(bad), e)
    return good, bad


def _read_paper_scene(path: Path) -> Multiview:
    # The paper's synthetic set: three equally spaced views, metric baseline not given, so
    # positions are in units of the baseline (only the ratios matter for training).
    images = {v: _read_rgb(path / f"view{i}.png") for i, v in enumerate(PAPER_VIEWS)}
    return Multiview(
        images=images,
        timestamps_ns={v: 0 for v in PAPER_VIEWS},
        positions_m={"left": -1.0, "center": 0.0, "right": 1.0},
        rig_kind="paper-dataset",
        rectified=True,
        extra={"path": str(path), "baseline_unit": "baseline"},
    )

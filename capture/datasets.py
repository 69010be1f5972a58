"""Real multi-view benchmark sets (Middlebury 2001/2003, KITTI 2015 and 2012) as Multiviews.

The Middlebury multi-view sets are rectified, collinear and equally spaced, numbered left to
right: a pixel at x in a reference view appears at x − d·k in the view k steps to its right.
:func:`load_middlebury` picks three views ``step`` apart around a view with ground truth, so the
triplet is exactly the multiscopic geometry rigd assumes. Ground truth is converted to pixels for
that spacing; unknown pixels are 0. Occlusion masks are derived from the center ground truth by a
z-buffered forward warp (:func:`occlusion_from_disparity`), since the sets ship none (teddy's
``nonocc.png`` excepted, which covers one side only).

Positions are in units of the adjacent-view spacing (the metric baseline is not given), so only
the ratios between views matter — which is all that training and evaluation use.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from capture.multiview import Multiview
from rig.errors import DataError


@dataclass(frozen=True)
class MiddleburySet:
    """How one folder layout names its views and scales its ground truth."""

    view_name: str  # format string over the view index
    gt_name: str  # format string over the reference view index
    gt_views: tuple[int, ...]  # views that have ground truth
    n_views: int
    per_step_divisor: float  # stored value / this = disparity per adjacent step (px)


SETS = {
    "middlebury2001": MiddleburySet("im{}.ppm", "disp{}.pgm", (2, 6), 9, 32.0),
    "middlebury2003": MiddleburySet("im{}.ppm", "disp{}.pgm", (2, 6), 9, 16.0),
    "tsukuba": MiddleburySet("scene1.row3.col{}.ppm", "truedisp.row3.col{}.pgm", (3,), 5, 16.0),
}


def _imread_rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DataError(f"image {str(path)!r} is missing or unreadable")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def occlusion_from_disparity(disp: np.ndarray, scale: float, tol: float = 0.5) -> np.ndarray:
    """Center pixels hidden in a side view, from the center view's disparity alone.

    disp: (H, W) px for the reference baseline, 0 = unknown. scale: signed s_k·direction, i.e.
    the side view sees center pixel u at ``u − scale·disp`` (scale > 0 for a view to the right,
    < 0 for one to the left). A center pixel is occluded when another center pixel with a larger
    disparity lands on the same side-view pixel (it is in front), or it falls outside the frame.
    Returns (H, W) bool, True = occluded (never where the disparity is unknown).
    """
    h, w = disp.shape
    x = np.arange(w, dtype=np.float64)[None, :] - scale * disp
    col = np.round(x).astype(np.int64)
    inside = (col >= 0) & (col < w) & (disp > 0)
    # z-buffer: the largest disparity that lands on each side-view pixel, row by row.
    front = np.full((h, w), -np.inf)
    rows = np.broadcast_to(np.arange(h)[:, None], (h, w))
    np.maximum.at(front, (rows[inside], col[inside]), disp[inside])
    seen = np.zeros((h, w), bool)
    seen[inside] = disp[inside] >= front[rows[inside], col[inside]] - tol
    return ~seen & (disp > 0)  # unknown pixels are not claimed occluded


def load_middlebury(scene_dir: str | Path, step: int = 1, set_name: str | None = None) -> Multiview:
    """Three views ``step`` apart around the first ground-truth view that allows it.

    Returns a rectified Multiview (left, center, right) whose ``gt_disparity`` is in px for the
    ``step``-view spacing and whose positions are ±step (units of the adjacent spacing).
    """
    scene_dir = Path(scene_dir)
    if set_name is None:
        set_name = "tsukuba" if scene_dir.name == "tsukuba" else scene_dir.parent.name
    if set_name not in SETS:
        raise DataError(f"{str(scene_dir)!r}: unknown data set {set_name!r}, expected one of {sorted(SETS)}")
    spec = SETS[set_name]
    first = 1 if set_name == "tsukuba" else 0
    last = first + spec.n_views - 1
    for ref in spec.gt_views:
        if ref - step >= first and ref + step <= last and (scene_dir / spec.view_name.format(ref + step)).exists():
            break
    else:
        raise DataError(f"{str(scene_dir)!r}: no ground-truth view has views {step} steps to both sides")
    raw = cv2.imread(str(scene_dir / spec.gt_name.format(ref)), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise DataError(f"ground truth {str(scene_dir / spec.gt_name.format(ref))!r} is missing or unreadable")
    gt = raw.astype(np.float32) / spec.per_step_divisor * step
    images = {
        "left": _imread_rgb(scene_dir / spec.view_name.format(ref - step)),
        "center": _imread_rgb(scene_dir / spec.view_name.format(ref)),
        "right": _imread_rgb(scene_dir / spec.view_name.format(ref + step)),
    }
    return Multiview(
        images=images,
        timestamps_ns=dict.fromkeys(images, 0),
        positions_m={"left": -float(step), "center": 0.0, "right": float(step)},
        rig_kind="dataset",
        rectified=True,
        gt_disparity=gt,
        occlusion={
            "left": occlusion_from_disparity(gt, -1.0),
            "right": occlusion_from_disparity(gt, 1.0),
        },
        extra={"dataset": set_name, "scene": scene_dir.name, "reference_view": ref, "step": step},
    )


def middlebury_scenes(data_root: str | Path) -> list[Path]:
    """Every Middlebury multi-view scene folder under the shared data root (map has 2 views: left out)."""
    root = Path(data_root)
    out = []
    for set_name in ("middlebury2001", "middlebury2003"):
        d = root / set_name
        if d.is_dir():
            out += sorted(p for p in d.iterdir() if p.is_dir() and p.name != "map")
    return out


#: KITTI folder layouts under ``<set>/training``: left colour, right colour, ground truth
#: (16-bit, value / 256 px, 0 = unknown, occluded pixels included) of the left view.
KITTI_LAYOUTS = {
    "kitti2015": ("image_2", "image_3", "disp_occ_0"),
    "kitti2012": ("colored_0", "colored_1", "disp_occ"),
}


def kitti_frames(data_root: str | Path, set_name: str = "kitti2015") -> list[Path]:
    """The KITTI left images (``<set_name>/training/<left>/*_10.png``, KITTI_LAYOUTS) under a
    data root that have a right image and ground truth."""
    left, right, gt = KITTI_LAYOUTS[set_name]
    d = Path(data_root) / set_name / "training"
    if not d.is_dir():
        return []
    return sorted(p for p in (d / left).glob("*_10.png")
                  if (d / right / p.name).is_file() and (d / gt / p.name).is_file())


def load_kitti(left_path: str | Path, scale: float = 1.0) -> Multiview:
    """One KITTI 2015 or 2012 stereo pair (the layout from the left image's folder name,
    KITTI_LAYOUTS) as a two-view Multiview: the left camera is the reference (``center``), the
    right one ``right``; ground truth from ``disp_occ_0`` / ``disp_occ`` (16-bit, value/256
    px, 0 = unknown), all resized by ``scale`` (disparities scaled with the width; unknown
    pixels stay unknown: nearest-neighbour for the ground truth)."""
    left_path = Path(left_path)
    root = left_path.parent.parent
    layout = {v[0]: (k, v) for k, v in KITTI_LAYOUTS.items()}.get(left_path.parent.name)
    if layout is None:
        raise DataError(f"{str(left_path)!r}: expected a KITTI left image in one of the folders "
                        f"{sorted(v[0] for v in KITTI_LAYOUTS.values())}, found it in "
                        f"{left_path.parent.name!r}")
    set_name, (_, right_dir, gt_dir) = layout
    raw = cv2.imread(str(root / gt_dir / left_path.name), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise DataError(f"KITTI ground truth for {str(left_path)!r} is missing or unreadable")
    gt = raw.astype(np.float32) / 256.0
    images = {"center": _imread_rgb(left_path), "right": _imread_rgb(root / right_dir / left_path.name)}
    images, gt = _resized(images, gt, scale)
    return _pair_multiview(images, gt, {"dataset": set_name, "scene": left_path.stem,
                                        "scale": scale})


def _resized(images: dict[str, np.ndarray], gt: np.ndarray,
             scale: float) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Views area-resized by ``scale``, ground truth nearest-neighbour (unknown stays unknown)
    and multiplied by it (disparities scale with the width)."""
    if scale == 1.0:
        return images, gt
    h, w = gt.shape
    size = (int(round(w * scale)), int(round(h * scale)))
    images = {k: cv2.resize(v, size, interpolation=cv2.INTER_AREA) for k, v in images.items()}
    return images, cv2.resize(gt, size, interpolation=cv2.INTER_NEAREST) * scale


def _pair_multiview(images: dict[str, np.ndarray], gt: np.ndarray | None,
                    extra: dict) -> Multiview:
    """A rectified two-view Multiview: ``center`` (the left camera, the reference) and
    ``right`` one baseline to its right; with a ``left`` image too, a three-view one (``left``
    one baseline to the left of ``center``: a collinear, equally spaced set)."""
    return Multiview(
        images=images,
        timestamps_ns=dict.fromkeys(images, 0),
        positions_m={v: VIEW_POSITIONS[v] for v in images},
        rig_kind="dataset",
        rectified=True,
        gt_disparity=gt,
        occlusion={},
        extra=extra,
    )


#: positions (in baselines) of the views of an unlabelled set
VIEW_POSITIONS = {"left": -1.0, "center": 0.0, "right": 1.0}


#: file stems of an unlabelled rectified pair's folder
PAIR_STEMS = ("left", "right")
#: image files the loaders here (and the evaluation-image check of benchmarks.common) read
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp", ".tif", ".tiff")


def _pair_file(folder: Path, stem: str) -> Path | None:
    hits = sorted(p for p in folder.glob(f"{stem}.*") if p.suffix.lower() in IMAGE_SUFFIXES)
    return hits[0] if hits else None


def pair_folders(root: str | Path) -> list[Path]:
    """Every folder under ``root`` (recursively, sorted) that holds a rectified pair:
    ``left.<ext>`` (the reference camera) and ``right.<ext>``."""
    root = Path(root)
    if not root.is_dir():
        raise DataError(f"pair folder {str(root)!r} does not exist: pass a folder of "
                        f"<pair>/left.png + right.png folders")
    return sorted(d for d in [root, *root.rglob("*")] if d.is_dir()
                  and all(_pair_file(d, s) is not None for s in PAIR_STEMS))


def load_pair(folder: str | Path, width: int | None = None) -> Multiview:
    """An unlabelled rectified stereo pair (``folder/left.*``, ``folder/right.*``) as a two-view
    Multiview (left = ``center``, the reference), area-resized to ``width`` px wide (the
    height keeps the aspect; disparities scale with the width). A folder that also holds
    ``center.*`` is a collinear three-view set, the cameras equally spaced: ``center`` is the
    reference, ``left`` and ``right`` one baseline to either side (a light-field row, a rail).
    No ground truth: for self-supervised training only."""
    folder = Path(folder)
    paths = {s: _pair_file(folder, s) for s in PAIR_STEMS}
    if any(p is None for p in paths.values()):
        raise DataError(f"pair folder {str(folder)!r}: expected left.<ext> and right.<ext>")
    middle = _pair_file(folder, "center")
    if middle is None:
        images = {"center": _imread_rgb(paths["left"]), "right": _imread_rgb(paths["right"])}
    else:
        images = {"left": _imread_rgb(paths["left"]), "center": _imread_rgb(middle),
                  "right": _imread_rgb(paths["right"])}
    sizes = {v: im.shape[:2] for v, im in images.items()}
    if len(set(sizes.values())) > 1:
        raise DataError(f"pair folder {str(folder)!r}: the views' sizes {sizes} differ; a "
                        f"rectified set has one size")
    mv = _pair_multiview(images, None, {"dataset": "pairs", "scene": folder.name, "scale": 1.0})
    return pair_at_width(mv, width) if width else mv


def pair_at_width(mv: Multiview, width: int) -> Multiview:
    """A :func:`load_pair` pair area-resized to ``width`` px wide (the height keeps the aspect;
    disparities scale with the width), from the images in memory: one file read serves every
    width a caller wants."""
    h, w = mv.images["center"].shape[:2]
    if width == w:
        return mv
    scale = width / w
    size = (int(width), max(8, int(round(h * scale))))
    images = {k: cv2.resize(v, size, interpolation=cv2.INTER_AREA) for k, v in mv.images.items()}
    return _pair_multiview(images, None, {**mv.extra, "scale": mv.extra["scale"] * scale})


def mirrored_pair(mv: Multiview) -> Multiview:
    """A two-view pair seen in a mirror: the right image flipped left–right is the reference
    ``center`` and the flipped left image its ``right``. That is a rectified pair again, with
    the right view's own disparities (≥ 0, the same scale): every pair gives a second
    reference view, its occlusions on the other side of each object, and the very pair the
    left–right check matches in reverse (online/consistency.py). Ground truth, where there is
    any, is the other view's and is not carried."""
    if set(mv.images) != {"center", "right"}:
        raise ValueError(f"mirrored_pair: expected a two-view pair (center, right), got "
                         f"{sorted(mv.images)}")
    images = {"center": np.ascontiguousarray(mv.images["right"][:, ::-1]),
              "right": np.ascontiguousarray(mv.images["center"][:, ::-1])}
    return _pair_multiview(images, None, {**mv.extra, "mirrored": True})


def read_pfm(path: str | Path) -> np.ndarray:
    """A one-channel PFM image (``Pf``) as float32 (H, W), top row first; inf stays inf.

    Parsed here, not with OpenCV: its reader divides by the header's scale, which some
    published copies set to 1/255 (values would come out 255× too large)."""
    path = Path(path)
    with path.open("rb") as f:
        kind = f.readline().strip()
        dims = f.readline().split()
        scale = float(f.readline())
        if kind != b"Pf" or len(dims) != 2:
            raise DataError(f"{str(path)!r}: expected a one-channel PFM ('Pf'), found {kind!r}")
        w, h = int(dims[0]), int(dims[1])
        raw = f.read(4 * w * h)
        data = np.frombuffer(raw[:len(raw) // 4 * 4], "<f4" if scale < 0 else ">f4")
    if data.size != w * h:
        raise DataError(f"{str(path)!r}: truncated PFM ({data.size} of {w * h} values)")
    return np.ascontiguousarray(data.reshape(h, w)[::-1]).astype(np.float32)


def middlebury2014_scenes(data_root: str | Path) -> list[Path]:
    """Scene folders of ``<root>/middlebury2014/`` (MiddEval3 layout: im0, im1, disp0GT.pfm)."""
    d = Path(data_root) / "middlebury2014"
    if not d.is_dir():
        return []
    return sorted(p for p in d.iterdir() if (p / "im0.png").is_file()
                  and (p / "im1.png").is_file() and (p / "disp0GT.pfm").is_file())


def load_middlebury2014(scene_dir: str | Path, scale: float = 1.0) -> Multiview:
    """A Middlebury 2014 / MiddEval3 scene (``im0.png`` left = ``center``, ``im1.png`` right,
    ground truth ``disp0GT.pfm`` of the left view, inf = unknown → 0) as a two-view Multiview,
    resized by ``scale`` as :func:`load_kitti`."""
    d = Path(scene_dir)
    gt = read_pfm(d / "disp0GT.pfm")
    gt[~np.isfinite(gt)] = 0.0
    images = {"center": _imread_rgb(d / "im0.png"), "right": _imread_rgb(d / "im1.png")}
    images, gt = _resized(images, gt, scale)
    return _pair_multiview(images, gt, {"dataset": "middlebury2014", "scene": d.name,
                                        "scale": scale})

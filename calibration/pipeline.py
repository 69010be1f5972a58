"""From board detections to a rig calibration: intrinsics → extrinsics → collinear rectification.

The glue of ``rigd calibrate`` as a library function, free of file I/O, so tests and the live
``--collect`` mode run exactly what the command runs.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from calibration.board import BoardDetection, BoardDetector, BoardSpec, align_order
from calibration.calibfile import Calibration, CameraCalibration
from calibration.collinear import CameraGeometry, CollinearRectification, collinear_rectify
from calibration.extrinsics import (
    Extrinsics,
    choose_reference,
    correspondences,
    moving_eye_extrinsics,
    multi_eye_extrinsics,
    refine_jointly,
)
from calibration.intrinsics import MIN_VIEWS, Intrinsics, calibrate_intrinsics
from rig.errors import DataError
from rig.views import rig_order

log = logging.getLogger("rigd.calibration.pipeline")

RIG_KINDS = ("multi-eye", "moving-eye")


@dataclass
class CalibrationResult:
    """Everything a calibration run produced (the file keeps ``calibration``; the report uses
    the rest)."""

    calibration: Calibration
    detections: dict[str, dict[str, BoardDetection]]
    intrinsics: dict[str, Intrinsics]
    extrinsics: Extrinsics
    rectification: CollinearRectification


def detect_views(
    board: BoardSpec,
    frames: Iterable[tuple[str, str, Callable[[], np.ndarray]]],
) -> tuple[dict[str, dict[str, BoardDetection]], dict[str, tuple[int, int]], dict[str, int]]:
    """Detect the board in every image.

    frames: (view, frame name, loader returning (H, W, 3) RGB or (H, W) gray uint8).
    Returns (view → frame → detection for the images where the board was found,
    view → image (width, height), view → number of images seen). Raises DataError when the
    images do not all share one size (one rig, one resolution).
    """
    detector = BoardDetector(board)
    detections: dict[str, dict[str, BoardDetection]] = {}
    sizes: dict[str, tuple[int, int]] = {}
    seen: dict[str, int] = {}
    first: tuple[str, str, tuple[int, int]] | None = None
    for view, frame, load in frames:
        image = load()
        size = (int(image.shape[1]), int(image.shape[0]))
        if first is None:
            first = (view, frame, size)
        elif size != first[2]:
            raise DataError(
                f"image {view}/{frame} is {size[0]}×{size[1]}, but {first[0]}/{first[1]} is "
                f"{first[2][0]}×{first[2][1]}; all calibration images must come from the rig at "
                f"one resolution"
            )
        sizes[view] = size
        seen[view] = seen.get(view, 0) + 1
        detections.setdefault(view, {})
        det = detector.detect(image)
        if det is not None:
            detections[view][frame] = det
    return detections, sizes, seen


def calibrate_rig(
    board: BoardSpec,
    detections: dict[str, dict[str, BoardDetection]],
    image_sizes: dict[str, tuple[int, int]],
    size: tuple[int, int],
    margin: float = 0.0,
    rig_kind: str = "multi-eye",
    reference: str | None = None,
    min_views: int = MIN_VIEWS,
    fix_k3: bool = False,
    refine: bool = True,
) -> CalibrationResult:
    """Calibrate a rig from board detections.

    detections: view → frame → detection (same frame name = same moment / board placement).
    image_sizes: view → raw (width, height). size: working (width, height) of the rectified views.
    margin: crop margin fraction. rig_kind: ``multi-eye`` (a camera per view) or ``moving-eye``
    (one camera, a view per rail stop). reference: default :func:`choose_reference`.
    refine: multi-eye only — follow the pairwise stereo calibration with a joint bundle
    adjustment of all cameras (:func:`calibration.extrinsics.refine_jointly`).
    """
    if rig_kind not in RIG_KINDS:
        raise DataError(f"rig kind {rig_kind!r}: expected one of {list(RIG_KINDS)}")
    views = rig_order(detections)
    if len(views) < 2:
        raise DataError(f"calibration needs at least two views (cameras or rail stops), got "
                        f"{views}; lay the images out as DIR/<view>/<frame>.png")
    for v in views:
        if not detections[v]:
            raise DataError(
                f"view {v!r}: the board {board.spec()} was never found; check --board "
                f"(a checkerboard's COLSxROWS counts inner corners, a ChArUco's squares) and "
                f"that the whole board is in sharp view"
            )
    ref = reference or choose_reference(views)
    detections = {
        v: {f: (align_order(board, detections[ref][f], d) if f in detections[ref] else d)
            for f, d in detections[v].items()}
        for v in views
    }
    obj_img = {
        v: {f: correspondences(board, d) for f, d in detections[v].items()} for v in views
    }
    if rig_kind == "multi-eye":
        intr = {v: calibrate_intrinsics(obj_img[v], image_sizes[v], v, min_views, fix_k3)
                for v in views}
        # A view the intrinsic fit rejected as an outlier (blur, a bad corner) stays out of the
        # stereo fit and the report as well.
        detections = {v: {f: d for f, d in detections[v].items() if f not in intr[v].dropped}
                      for v in views}
        ext = multi_eye_extrinsics(board, detections, intr, ref)
        if refine:
            intr, ext, _ = refine_jointly(board, detections, intr, ext, fix_k3=fix_k3)
    else:
        pooled = {f"{v}/{f}": oi for v in views for f, oi in obj_img[v].items()}
        shared = calibrate_intrinsics(pooled, image_sizes[ref], "moving-eye camera",
                                      min_views, fix_k3)
        intr = {v: shared for v in views}
        detections = {v: {f: d for f, d in detections[v].items()
                          if f"{v}/{f}" not in shared.dropped} for v in views}
        ext = moving_eye_extrinsics(board, detections, shared, ref)
    geoms = {
        v: CameraGeometry(intr[v].K, intr[v].dist, ext.rotations[v], ext.center_m(v),
                          image_sizes[v])
        for v in views
    }
    rect = collinear_rectify(geoms, ref, size, margin)
    cameras = {
        v: CameraCalibration(
            K=intr[v].K, dist=intr[v].dist, rotation=ext.rotations[v],
            center_m=ext.center_m(v), image_size=image_sizes[v], R=rect.rotations[v],
            P=rect.projections[v], position_m=rect.positions_m[v], axis=rect.axes[v],
            rms_px=intr[v].rms_px, extrinsic_rms_px=ext.rms_px.get(v),
            views=len(detections[v]),
        )
        for v in views
    }
    extra = {
        "offaxis_mm": {v: o * 1000 for v, o in rect.offaxis_m.items()},
        "square_size_given": board.square_given,
        "dropped_views": {v: intr[v].dropped for v in views if intr[v].dropped},
    }
    if ext.rail_direction is not None:
        extra["rail_direction"] = ext.rail_direction
        extra["stop_spread_mm"] = {v: s * 1000 for v, s in ext.position_spread_m.items()}
    calib = Calibration(
        rig_kind=rig_kind, reference=ref, cameras=cameras, rectified_size=rect.size,
        K_rect=rect.K, R_rect=rect.R_rect, crop=rect.crop, focal_unscaled=rect.focal_unscaled,
        board=board.spec(), extra=extra,
    )
    return CalibrationResult(calib, detections, intr, ext, rect)


def calibration_from_geometry(geoms: dict[str, CameraGeometry], reference: str,
                              size: tuple[int, int], margin: float, board: str,
                              calib_id: str, rig_kind: str = "multi-eye") -> Calibration:
    """A Calibration for cameras whose geometry is already known (a simulator's true cameras, a
    benchmark's synthetic rig): collinear rectification to ``size`` (W, H), no board fit."""
    rect = collinear_rectify(geoms, reference, size, margin)
    cameras = {
        v: CameraCalibration(K=g.K, dist=g.dist, rotation=g.R, center_m=g.center_m,
                             image_size=g.image_size, R=rect.rotations[v], P=rect.projections[v],
                             position_m=rect.positions_m[v], axis=rect.axes[v])
        for v, g in geoms.items()
    }
    return Calibration(rig_kind, reference, cameras, rect.size, rect.K, rect.R_rect, rect.crop,
                       rect.focal_unscaled, board, id=calib_id)

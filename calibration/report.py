"""Calibration quality report: numbers a person can judge, and a picture to look at.

- reprojection RMS per camera (intrinsic) and per side camera (stereo / rail);
- rectified misalignment of board corners across views: for every board corner seen by the
  reference and a side view in the same frame, |Δy| between the two rectified positions (|Δx| for
  the top/bottom views of a cross), median and max in px — 0 for a perfect rectification;
- baseline ratios ``s_k = b_k / b_ref`` (the loss's disparity scale per view) and the distance of
  each centre from the rig axis;
- a PNG of the rectified views side by side with horizontal guide lines.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from calibration.board import BoardDetection
from calibration.calibfile import Calibration
from calibration.collinear import _UNDISTORT_CRIT
from rig.atomic import atomic_write
from rig.views import reference_view


@dataclass
class QualityReport:
    """Numbers of one calibration (px unless named otherwise)."""

    calibration_id: str
    rig_kind: str
    reference: str
    rectified_size: tuple[int, int]
    focal_px: float
    rms_px: dict[str, float]
    extrinsic_rms_px: dict[str, float]
    views_used: dict[str, int]
    misalignment_median_px: dict[str, float]
    misalignment_max_px: dict[str, float]
    positions_mm: dict[str, float]
    baseline_ratios: dict[str, float]
    offaxis_mm: dict[str, float] = field(default_factory=dict)
    rail_direction: list[float] | None = None
    stop_spread_mm: dict[str, float] = field(default_factory=dict)

    @property
    def worst_misalignment_px(self) -> float:
        return max(self.misalignment_max_px.values(), default=0.0)


def rectify_detection(calib: Calibration, view: str, det: BoardDetection) -> np.ndarray:
    """(N, 2) rectified working-size pixel positions of a detection's corners in ``view``."""
    c = calib.cameras[view]
    pts = det.corners.reshape(-1, 1, 2).astype(np.float64)
    return cv2.undistortPoints(pts, c.K, c.dist, None, c.R, calib.K_rect,
                               _UNDISTORT_CRIT).reshape(-1, 2)


def misalignment(calib: Calibration, detections: dict[str, dict[str, BoardDetection]]
                 ) -> dict[str, np.ndarray]:
    """side view → (M,) |Δy| (|Δx| for a vertical view) in px between its rectified corners and
    the reference view's, over every corner both saw in the same frame."""
    ref = calib.reference
    out = {}
    for v in calib.views:
        if v == ref or v not in detections:
            continue
        axis = 1 if calib.cameras[v].axis == "x" else 0  # rows must agree for an x-axis view
        diffs = []
        for frame, det in detections[v].items():
            det_ref = detections.get(ref, {}).get(frame)
            if det_ref is None:
                continue
            shared, i_ref, i_v = np.intersect1d(det_ref.ids, det.ids, return_indices=True)
            if not len(shared):
                continue
            p_ref = rectify_detection(calib, ref, det_ref)[i_ref]
            p_v = rectify_detection(calib, v, det)[i_v]
            diffs.append(np.abs(p_v[:, axis] - p_ref[:, axis]))
        out[v] = np.concatenate(diffs) if diffs else np.zeros(0)
    return out


def baseline_ratios(calib: Calibration) -> dict[str, float]:
    """side view → b_k / b_ref with the Multiview convention's reference baseline."""
    sides = [v for v in calib.views if v != calib.reference]
    ref_side = reference_view(sides)
    b_ref = abs(calib.cameras[ref_side].position_m)
    return {v: abs(calib.cameras[v].position_m) / b_ref for v in sides}


def build_report(calib: Calibration, detections: dict[str, dict[str, BoardDetection]]
                 ) -> QualityReport:
    mis = misalignment(calib, detections)
    return QualityReport(
        calibration_id=calib.id,
        rig_kind=calib.rig_kind,
        reference=calib.reference,
        rectified_size=tuple(calib.rectified_size),
        focal_px=calib.focal_px,
        rms_px={v: c.rms_px for v, c in calib.cameras.items()},
        extrinsic_rms_px={v: c.extrinsic_rms_px for v, c in calib.cameras.items()
                          if c.extrinsic_rms_px is not None},
        views_used={v: c.views for v, c in calib.cameras.items()},
        misalignment_median_px={v: float(np.median(d)) if len(d) else float("nan")
                                for v, d in mis.items()},
        misalignment_max_px={v: float(d.max()) if len(d) else float("nan") for v, d in mis.items()},
        positions_mm={v: c.position_m * 1000 for v, c in calib.cameras.items()},
        baseline_ratios=baseline_ratios(calib),
        offaxis_mm=dict(calib.extra.get("offaxis_mm", {})),
        rail_direction=(list(map(float, calib.extra["rail_direction"]))
                        if "rail_direction" in calib.extra else None),
        stop_spread_mm=dict(calib.extra.get("stop_spread_mm", {})),
    )


def format_report(rep: QualityReport) -> str:
    """A table for the terminal."""
    w, h = rep.rectified_size
    lines = [
        f"calibration {rep.calibration_id}  ({rep.rig_kind}, reference {rep.reference!r}, "
        f"rectified {w}×{h}, f = {rep.focal_px:.2f} px)",
        f"{'view':<8} {'views':>5} {'RMS px':>7} {'ext RMS':>8} {'pos mm':>8} {'ratio':>6} "
        f"{'off mm':>7} {'|Δ| med':>8} {'|Δ| max':>8}",
    ]
    for v in rep.rms_px:
        ext = rep.extrinsic_rms_px.get(v)
        lines.append(
            f"{v:<8} {rep.views_used.get(v, 0):>5} {rep.rms_px[v]:>7.3f} "
            f"{'' if ext is None else f'{ext:.3f}':>8} {rep.positions_mm[v]:>+8.2f} "
            f"{'' if v not in rep.baseline_ratios else f'{rep.baseline_ratios[v]:.4f}':>6} "
            f"{rep.offaxis_mm.get(v, 0.0):>7.3f} "
            f"{'' if v not in rep.misalignment_median_px else f'{rep.misalignment_median_px[v]:.3f}':>8} "
            f"{'' if v not in rep.misalignment_max_px else f'{rep.misalignment_max_px[v]:.3f}':>8}"
        )
    if rep.rail_direction is not None:
        d = ", ".join(f"{x:+.4f}" for x in rep.rail_direction)
        spread = ", ".join(f"{v} {s:.3f}" for v, s in rep.stop_spread_mm.items())
        lines.append(f"rail direction in the camera frame: [{d}]; stop position spread over "
                     f"sweeps (mm): {spread}")
    lines.append("|Δ|: rectified row (column for top/bottom) misalignment of board corners "
                 "against the reference; ratio: baseline / reference baseline")
    return "\n".join(lines)


def report_paths(calib_path: str | Path) -> tuple[Path, Path, Path]:
    """(text, json, png) paths beside a calibration file ``X.yaml``: X.report.txt, …"""
    p = Path(calib_path)
    stem = p.with_suffix("")
    return (stem.with_name(stem.name + ".report.txt"), stem.with_name(stem.name + ".report.json"),
            stem.with_name(stem.name + ".preview.png"))


def save_report(rep: QualityReport, calib_path: str | Path,
                preview: np.ndarray | None = None) -> list[Path]:
    """Write the text and JSON report (and the preview PNG) beside the calibration file."""
    txt, js, png = report_paths(calib_path)
    atomic_write(txt, (format_report(rep) + "\n").encode())
    atomic_write(js, json.dumps(asdict(rep), indent=2, default=float).encode())
    written = [txt, js]
    if preview is not None:
        ok, buf = cv2.imencode(".png", cv2.cvtColor(preview, cv2.COLOR_RGB2BGR))
        if ok:
            atomic_write(png, buf.tobytes())
            written.append(png)
    return written


def preview_image(views: dict[str, np.ndarray], order: list[str], every_px: int = 24
                  ) -> np.ndarray:
    """Rectified (H, W, 3) RGB views side by side with horizontal guide lines every
    ``every_px`` rows, across all views — a matching feature must sit on the same line."""
    row = np.concatenate([views[v] for v in order], axis=1).copy()
    h = row.shape[0]
    for i in range(1, len(order)):  # a dark separator between the views
        x = i * views[order[0]].shape[1]
        row[:, max(0, x - 1):x + 1] = 0
    for y in range(every_px // 2, h, every_px):  # unbroken across every view
        row[y, :, :] = (0, 255, 0) if (y // every_px) % 2 == 0 else (255, 0, 255)
    return row

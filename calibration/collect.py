"""`rigd calibrate --collect`: capture board views live from the rig into DIR/<view>/<frame>.png.

A view set is accepted when the board is found in every view and its corners in the reference
view sit far enough from every accepted view's (a new position, distance or tilt), so that
holding the board still does not fill the set with copies. A running line shows the accepted
count, how often each camera found the board, and which ninths of the image no accepted view has
covered yet — where to move the board next.

The simulated rig shows no board in its scenes, so for ``kind: sim`` a board-showing sim source
(:class:`SimBoardSource`, the rig's raw cameras) stands in for a person waving the board.
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from calibration.board import BoardDetection, BoardDetector, BoardSpec
from calibration.extrinsics import choose_reference
from capture.factory import make_source, sim_config
from capture.multiview import Multiview
from capture.recorder import image_hash, read_image_rgb
from capture.sim_source import SimSource
from capture.source import RigSource
from rig.errors import DataError

log = logging.getLogger("rigd.calibration.collect")

#: Accept a view set only if its reference corners moved by this fraction of the image diagonal
#: (mean over corners) from every accepted one.
MIN_NOVELTY = 0.04
_CELL_NAMES = [["top-left", "top", "top-right"], ["left", "middle", "right"],
               ["bottom-left", "bottom", "bottom-right"]]


class SimBoardSource(SimSource):
    """The sim rig's raw cameras looking at a calibration board in random poses: the rig's own
    SimSource (same raw cameras, all camera fields from the rig file) with an empty scene."""

    def __init__(self, cfg, board: BoardSpec, seed: int | None = None):
        super().__init__(sim_config(cfg), output="raw", n_surfaces=0)
        self.board = board
        self.seed = cfg.sim.seed if seed is None else seed
        self._poses: list = []

    def capture(self) -> Multiview:
        from capture.sim.board import random_board_poses, render_board

        if self.rig is None:
            self.open()
        b = self.board
        if not self._poses:
            # Distances at which the board spans about 25–60 % of the image width, like a person
            # holding it, whatever the simulated lens.
            cam = self.rig.raw_cameras["center"] if "center" in self.rig.raw_cameras \
                else next(iter(self.rig.raw_cameras.values()))
            extent = (b.cols + 3) * b.square_m * cam.K[0, 0] / cam.width
            self._poses = random_board_poses(
                8, self.seed * 1000 + self.captured, cameras=self.rig.raw_cameras, kind=b.kind,
                cols=b.cols, rows=b.rows, square_m=b.square_m,
                distance_m=(extent / 0.6, extent / 0.25))
        rvec, tvec = self._poses.pop()
        images = {v: render_board(c, b.kind, b.cols, b.rows, b.square_m, rvec, tvec,
                                  marker_m=b.marker_m, dictionary=b.dictionary or "DICT_4X4_50")
                  for v, c in self.rig.raw_cameras.items()}
        stamp = self.captured
        self.captured += 1
        return Multiview(images=images, timestamps_ns={v: stamp for v in images},
                         positions_m={v: 0.0 for v in images}, rig_kind="sim", seq=stamp)

def make_board_source(cfg, board: BoardSpec) -> RigSource:
    """The source ``--collect`` reads: the rig's own, or for the sim a board-showing stand-in."""
    if cfg.kind == "sim":
        return SimBoardSource(cfg, board)
    return make_source(cfg)


class Coverage:
    """Which ninths of the reference image accepted board corners have touched."""

    def __init__(self):
        self.hits = np.zeros((3, 3), dtype=int)

    def add(self, corners: np.ndarray, size: tuple[int, int]) -> None:
        w, h = size
        cx = np.clip((corners[:, 0] * 3 / w).astype(int), 0, 2)
        cy = np.clip((corners[:, 1] * 3 / h).astype(int), 0, 2)
        for i, j in set(zip(cy.tolist(), cx.tolist(), strict=True)):
            self.hits[i, j] += 1

    def hint(self) -> str:
        empty = [_CELL_NAMES[i][j] for i in range(3) for j in range(3) if self.hits[i, j] == 0]
        if not empty:
            return "coverage good; also tilt the board"
        return "move the board to: " + ", ".join(empty)


def _write_png(path: Path, image_rgb: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise DataError(f"cannot encode image for {str(path)!r}")
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(buf.tobytes())
    os.replace(tmp, path)


def collect(cfg, board: BoardSpec, out_dir: Path, count: int = 20, max_frames: int = 500,
            source: RigSource | None = None,
            progress: Callable[[str], None] | None = None) -> int:
    """Capture until ``count`` view sets are accepted (or ``max_frames`` captures); write them to
    ``out_dir/<view>/<NNN>.png``. Returns the number accepted; DataError if too few for a
    calibration. A view set whose reference image is identical (content hash) to one already in
    ``out_dir`` is never appended (warned once, counted on the progress line)."""
    if count < 1 or max_frames < 1:
        raise DataError(f"--collect: expected --count and --max-frames ≥ 1, got {count}, {max_frames}")
    source = source if source is not None else make_board_source(cfg, board)
    detector = BoardDetector(board)
    out_dir.mkdir(parents=True, exist_ok=True)
    start = len(list(out_dir.glob("*/*.png")))
    found: dict[str, int] = {}
    accepted_corners: list[np.ndarray] = []
    coverage = Coverage()
    say = progress or (lambda s: (sys.stderr.write("\r" + s), sys.stderr.flush()))
    frames = 0
    known: dict[str, str] | None = None  # reference-image hash → frame already in out_dir
    duplicates = 0
    with source:
        while len(accepted_corners) < count and frames < max_frames:
            mv = source.capture()
            frames += 1
            if mv.rectified:
                raise DataError("--collect: the rig delivers rectified images (ideal sim); "
                                "calibration needs raw ones — set sim.output: raw")
            ref = choose_reference(mv.views)
            if known is None:
                known = _known_hashes(out_dir / ref)
            digest = image_hash(mv.images[ref])
            if digest in known:
                duplicates += 1
                if duplicates == 1:
                    log.warning("frame identical to %s already in %s: not appended (further "
                                "identical frames are counted)", known[digest], out_dir / ref)
                continue
            dets: dict[str, BoardDetection | None] = {v: detector.detect(mv.images[v])
                                                      for v in mv.views}
            for v, d in dets.items():
                found[v] = found.get(v, 0) + (d is not None)
            if all(d is not None for d in dets.values()) and _novel(
                    dets[ref], accepted_corners, mv.images[ref].shape):
                accepted_corners.append(dets[ref].corners)
                h, w = mv.images[ref].shape[:2]
                coverage.add(dets[ref].corners, (w, h))
                name = f"{start + len(accepted_corners) - 1:03d}"
                for v, im in mv.images.items():
                    (out_dir / v).mkdir(exist_ok=True)
                    _write_png(out_dir / v / f"{name}.png", im)
                known[digest] = f"{name}.png"
            per_cam = ", ".join(f"{v} {found.get(v, 0)}" for v in mv.views)
            dup = f", {duplicates} identical to earlier ones skipped" if duplicates else ""
            say(f"collect: accepted {len(accepted_corners)}/{count} of {frames} frames{dup} — "
                f"board found: {per_cam} — {coverage.hint()}")
    if progress is None:
        sys.stderr.write("\n")
    if duplicates:
        log.warning("--collect: %d frame(s) identical to images already in %s were not appended",
                    duplicates, out_dir)
    if not accepted_corners and duplicates and start:
        return 0  # nothing new, but the folder's own frames are there to calibrate on
    if not accepted_corners:
        raise DataError(f"--collect: the board was never seen by all cameras in {frames} frames; "
                        f"check --board and hold the board where every camera sees it whole")
    return len(accepted_corners)


def _known_hashes(folder: Path) -> dict[str, str]:
    """Content hash → file name of the images already in ``folder``."""
    out: dict[str, str] = {}
    for f in sorted(folder.glob("*.png")) if folder.is_dir() else []:
        img = read_image_rgb(f)
        if img is not None:
            out.setdefault(image_hash(img), f.name)
    return out


def _novel(det: BoardDetection, accepted: list[np.ndarray], shape) -> bool:
    diag = float(np.hypot(shape[0], shape[1]))
    for prev in accepted:
        if len(prev) == len(det.corners) and \
                np.mean(np.linalg.norm(prev - det.corners, axis=1)) < MIN_NOVELTY * diag:
            return False
    return True

"""Calibration boards: the ``--board`` spec, their 3-D corner layout, and corner detection.

Spec strings (``parse_board``):

- ``checkerboard:COLSxROWS[:SQUARE_MM]`` — COLS×ROWS *inner* corners (OpenCV's pattern size),
  square side in mm (default 25 mm; the file then records that the size was assumed, and every
  metric length — baselines, positions — scales with it; ratios and pixels do not).
- ``charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT`` — COLS×ROWS *squares* (OpenCV's CharucoBoard
  size, so (COLS−1)×(ROWS−1) inner corners), square and marker side in mm, an ArUco dictionary
  name such as ``DICT_4X4_50``.

Board frame: x along columns, y along rows, z = 0 on the board, in metres; origin at the first
inner corner (checkerboard) or the outer top-left corner of the squares (ChArUco, as OpenCV). Every detection carries corner *ids* into that layout, so views that see different parts
of a ChArUco board can be matched corner by corner.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import cv2
import numpy as np

from rig.errors import ConfigError

DEFAULT_SQUARE_MM = 25.0
KINDS = ("checkerboard", "charuco")
#: A ChArUco view needs this many interpolated corners to constrain a pose (and not be a line).
MIN_CHARUCO_CORNERS = 6


@dataclass(frozen=True)
class BoardSpec:
    """A calibration board.

    kind: ``checkerboard`` or ``charuco``.
    cols, rows: inner corners (checkerboard) or squares (charuco), as in the spec string.
    square_m: side of one square (m). marker_m: ArUco marker side (m, charuco only).
    dictionary: ArUco dictionary name (charuco only).
    square_given: False when the spec left the square size out and the default was assumed.
    """

    kind: str
    cols: int
    rows: int
    square_m: float
    marker_m: float | None = None
    dictionary: str | None = None
    square_given: bool = True

    @property
    def corner_grid(self) -> tuple[int, int]:
        """(cols, rows) of inner corners."""
        if self.kind == "checkerboard":
            return self.cols, self.rows
        return self.cols - 1, self.rows - 1

    @property
    def n_corners(self) -> int:
        c, r = self.corner_grid
        return c * r

    def spec(self) -> str:
        """The spec string that parses back to this board."""
        size = f"{self.cols}x{self.rows}:{self.square_m * 1000:g}"
        if self.kind == "checkerboard":
            return f"checkerboard:{size}"
        return f"charuco:{size}:{self.marker_m * 1000:g}:{self.dictionary}"

    def object_points(self) -> np.ndarray:
        """(n_corners, 3) float32 board-frame corner positions (m), indexed by corner id.

        Ids run along a row first (id = row·cols_inner + col), which is both OpenCV's checkerboard
        order and its ChArUco corner order. The checkerboard's origin is its first inner corner;
        a ChArUco board's is the outer corner of its squares (OpenCV's CharucoBoard frame)."""
        if self.kind == "charuco":
            return np.asarray(charuco_board(self).getChessboardCorners(), np.float32).reshape(-1, 3)
        c, r = self.corner_grid
        xs, ys = np.meshgrid(np.arange(c), np.arange(r))
        pts = np.stack([xs.ravel(), ys.ravel(), np.zeros(c * r)], axis=1) * self.square_m
        return pts.astype(np.float32)


def _usage(spec: str, why: str) -> ConfigError:
    return ConfigError(
        f"--board {spec!r}: {why}; expected checkerboard:COLSxROWS[:SQUARE_MM] "
        f"(inner corners) or charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT (squares), "
        f"e.g. checkerboard:9x6:25 or charuco:8x6:30:22:DICT_4X4_50"
    )


def _number(spec: str, text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise _usage(spec, f"{what} {text!r} is not a number") from None
    if not np.isfinite(value) or value <= 0:
        raise _usage(spec, f"{what} must be positive, got {text}")
    return value


def parse_board(spec: str) -> BoardSpec:
    """Parse a ``--board`` spec string (see the module docstring) or raise ConfigError."""
    parts = str(spec).strip().split(":")
    kind = parts[0].lower()
    if kind not in KINDS:
        raise _usage(spec, f"unknown board kind {parts[0]!r}")
    if len(parts) < 2:
        raise _usage(spec, "the board size is missing")
    m = re.fullmatch(r"(\d+)[xX×](\d+)", parts[1])
    if not m:
        raise _usage(spec, f"size {parts[1]!r} is not COLSxROWS")
    cols, rows = int(m.group(1)), int(m.group(2))
    if kind == "checkerboard":
        if len(parts) > 3:
            raise _usage(spec, f"a checkerboard takes at most 3 fields, got {len(parts)}")
        if cols < 2 or rows < 2 or cols == rows:
            # A square pattern has a 90° ambiguity: corner order would differ between cameras.
            raise _usage(spec, f"inner corners must be ≥ 2 each and cols ≠ rows, got {cols}x{rows}")
        given = len(parts) == 3
        square = _number(spec, parts[2], "square size (mm)") if given else DEFAULT_SQUARE_MM
        return BoardSpec("checkerboard", cols, rows, square / 1000.0, square_given=given)
    if len(parts) != 5:
        raise _usage(spec, f"a charuco board takes 5 fields, got {len(parts)}")
    if cols < 3 or rows < 3:
        raise _usage(spec, f"a charuco board needs at least 3x3 squares, got {cols}x{rows}")
    square = _number(spec, parts[2], "square size (mm)")
    marker = _number(spec, parts[3], "marker size (mm)")
    if marker >= square:
        raise _usage(spec, f"marker size {marker:g} mm must be smaller than the square {square:g} mm")
    dictionary = parts[4].upper()
    if not dictionary.startswith("DICT_") or not hasattr(cv2.aruco, dictionary):
        raise _usage(spec, f"unknown ArUco dictionary {parts[4]!r}")
    n_markers = (cols * rows) // 2
    dict_size = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)).bytesList.shape[0]
    if n_markers > dict_size:
        raise _usage(spec, f"{dictionary} has {dict_size} markers, the board needs {n_markers}")
    return BoardSpec("charuco", cols, rows, square / 1000.0, marker / 1000.0, dictionary)


@dataclass
class BoardDetection:
    """Board corners found in one image.

    ids: (N,) int32 corner ids into ``BoardSpec.object_points()``.
    corners: (N, 2) float32 sub-pixel corner positions (px, pixel (0, 0) = centre of top-left).
    """

    ids: np.ndarray
    corners: np.ndarray

    def __len__(self) -> int:
        return len(self.ids)


def charuco_board(board: BoardSpec) -> cv2.aruco.CharucoBoard:
    """The OpenCV board object of a ChArUco spec (for detection and for drawing)."""
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, board.dictionary))
    return cv2.aruco.CharucoBoard((board.cols, board.rows), board.square_m, board.marker_m,
                                  dictionary)


def _gray(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        return image
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


def _subpix_window(corners: np.ndarray, cols: int) -> int:
    """Half-size of the cornerSubPix window: under half the spacing of neighbouring corners,
    so the window never reaches the next corner (which would pull the estimate off)."""
    grid = corners.reshape(-1, cols, 2)
    spacing = np.linalg.norm(np.diff(grid, axis=1), axis=2).min()
    return int(np.clip(spacing * 0.4, 2, 11))


class BoardDetector:
    """Finds a board's corners in RGB or gray images; ``detect(image) -> BoardDetection | None``."""

    def __init__(self, board: BoardSpec):
        self.board = board
        if board.kind == "charuco":
            params = cv2.aruco.CharucoParameters()
            dparams = cv2.aruco.DetectorParameters()
            dparams.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
            self._charuco = cv2.aruco.CharucoDetector(charuco_board(board), params, dparams)

    def detect(self, image: np.ndarray) -> BoardDetection | None:
        """Corners of the board in ``image`` ((H, W, 3) RGB or (H, W) gray uint8), or None."""
        gray = _gray(image)
        if self.board.kind == "checkerboard":
            return self._detect_checkerboard(gray)
        return self._detect_charuco(gray)

    def _detect_checkerboard(self, gray: np.ndarray) -> BoardDetection | None:
        cols, rows = self.board.corner_grid
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
        found, corners = cv2.findChessboardCorners(gray, (cols, rows), flags=flags)
        if not found:
            return None
        corners = corners.reshape(-1, 2)
        # NB: a plain checkerboard looks alike under a half turn, so the order may start at
        # either end; align_order() makes the views of one frame agree.
        win = _subpix_window(corners, cols)
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-3)
        refined = cv2.cornerSubPix(gray, corners.reshape(-1, 1, 2).astype(np.float32),
                                   (win, win), (-1, -1), crit)
        return BoardDetection(np.arange(cols * rows, dtype=np.int32),
                              refined.reshape(-1, 2).astype(np.float32))

    def _detect_charuco(self, gray: np.ndarray) -> BoardDetection | None:
        corners, ids, _, _ = self._charuco.detectBoard(gray)
        if ids is None or len(ids) < MIN_CHARUCO_CORNERS:
            return None
        ids = ids.reshape(-1).astype(np.int32)
        corners = corners.reshape(-1, 2).astype(np.float32)
        # Corners on one board row or column give no pose: require a 2-D spread of ids.
        cols, _ = self.board.corner_grid
        if len(set(ids // cols)) < 2 or len(set(ids % cols)) < 2:
            return None
        order = np.argsort(ids)
        return BoardDetection(ids[order], corners[order])


def align_order(board: BoardSpec, reference: BoardDetection, det: BoardDetection
                ) -> BoardDetection:
    """``det`` with its checkerboard corner order matching ``reference``'s (another view of the
    same board at the same moment, from a nearly parallel camera).

    A checkerboard's corner order is ambiguous under a half turn, and two cameras may resolve it
    differently; corner i must be the same physical corner in both for stereo calibration. The
    board's row and diagonal directions point the same way in both images of a parallel rig, so a
    negative dot product means the order is reversed. ChArUco ids are unique: returned as is."""
    if board.kind != "checkerboard" or len(det) != len(reference):
        return det
    cols = board.corner_grid[0]
    a, b = reference.corners, det.corners
    score = (a[-1] - a[0]) @ (b[-1] - b[0]) + (a[cols - 1] - a[0]) @ (b[cols - 1] - b[0])
    if score >= 0:
        return det
    return BoardDetection(det.ids, det.corners[::-1].copy())

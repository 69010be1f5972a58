"""Board specs and detection: parsing, sub-pixel corners against the sim's exact projection."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.board import BoardDetection, BoardDetector, align_order, parse_board
from capture.sim.board import board_object_points, random_board_poses, render_board
from rig.errors import ConfigError
from tests.calib_sim_helpers import board_world_points, collinear_rig


def test_parse_checkerboard_and_charuco():
    b = parse_board("checkerboard:9x6:25")
    assert (b.kind, b.cols, b.rows, b.square_m, b.square_given) == ("checkerboard", 9, 6, 0.025, True)
    assert b.corner_grid == (9, 6) and b.n_corners == 54
    d = parse_board("checkerboard:7x5")
    assert not d.square_given and d.square_m == 0.025
    c = parse_board("charuco:8x6:30:22:dict_4x4_50")
    assert (c.corner_grid, c.marker_m, c.dictionary) == ((7, 5), 0.022, "DICT_4X4_50")
    for spec in ("checkerboard:9x6:25", "charuco:8x6:30:22:DICT_4X4_50", "checkerboard:11x8:12.5"):
        assert parse_board(spec).spec() == spec


def test_object_points_match_the_sim_board_layout():
    for spec, kind in (("checkerboard:9x6:30", "checkerboard"), ("charuco:6x5:40:30:DICT_4X4_50", "charuco")):
        b = parse_board(spec)
        np.testing.assert_allclose(b.object_points(),
                                   board_object_points(kind, b.cols, b.rows, b.square_m), atol=1e-7)


@pytest.mark.parametrize("spec, match", [
    ("chessboard:9x6", "unknown board kind"),
    ("checkerboard", "size is missing"),
    ("checkerboard:9by6", "not COLSxROWS"),
    ("checkerboard:6x6:25", "cols ≠ rows"),
    ("checkerboard:9x6:-3", "must be positive"),
    ("checkerboard:9x6:abc", "not a number"),
    ("charuco:8x6:30:22", "5 fields"),
    ("charuco:8x6:30:35:DICT_4X4_50", "smaller than the square"),
    ("charuco:8x6:30:22:DICT_9X9_1", "unknown ArUco dictionary"),
    ("charuco:20x20:30:22:DICT_4X4_50", "has 50 markers"),
])
def test_bad_specs_are_one_line_config_errors(spec, match):
    with pytest.raises(ConfigError, match=match) as e:
        parse_board(spec)
    msg = str(e.value)
    assert "\n" not in msg and spec in msg and "e.g." in msg


@pytest.fixture(scope="module")
def camera():
    return collinear_rig().raw_cameras["center"]


@pytest.mark.parametrize("spec", ["checkerboard:9x6:30", "charuco:7x5:40:30:DICT_4X4_50"])
def test_detected_corners_match_the_true_projection(camera, spec):
    b = parse_board(spec)
    det = BoardDetector(b)
    poses = random_board_poses(3, 5, cameras=camera, kind=b.kind, cols=b.cols, rows=b.rows,
                               square_m=b.square_m, distance_m=(0.35, 0.8))
    errs = []
    for rvec, tvec in poses:
        im = render_board(camera, b.kind, b.cols, b.rows, b.square_m, rvec, tvec,
                          marker_m=b.marker_m, dictionary=b.dictionary or "DICT_4X4_50")
        d = det.detect(im)
        assert d is not None
        truth = camera.project(board_world_points(b, rvec, tvec))[d.ids]
        if b.kind == "checkerboard" and np.linalg.norm(d.corners[0] - truth[0]) > 5:
            truth = truth[::-1]  # the half-turn ambiguity, resolved across views by align_order
        else:
            assert len(d) >= 0.8 * b.n_corners  # ChArUco: ids are the physical corners
        errs.append(np.linalg.norm(d.corners - truth, axis=1))
    errs = np.concatenate(errs)
    assert np.sqrt(np.mean(errs ** 2)) < 0.1  # sub-pixel
    assert errs.max() < 0.3


def test_no_board_gives_none():
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 255, (200, 300, 3), dtype=np.uint8)
    assert BoardDetector(parse_board("checkerboard:9x6:25")).detect(noise) is None
    assert BoardDetector(parse_board("charuco:8x6:30:22:DICT_4X4_50")).detect(noise) is None


def test_align_order_reverses_a_half_turned_order():
    b = parse_board("checkerboard:4x3:25")
    grid = b.object_points()[:, :2] * 4000 + 50  # an upright board image
    ref = BoardDetection(np.arange(12, dtype=np.int32), grid.astype(np.float32))
    flipped = BoardDetection(ref.ids, ref.corners[::-1].copy() + 7)  # other view, other order
    fixed = align_order(b, ref, flipped)
    np.testing.assert_allclose(fixed.corners, ref.corners + 7)
    same = BoardDetection(ref.ids, ref.corners + 7)
    assert align_order(b, ref, same) is same

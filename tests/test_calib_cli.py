"""`rigd calibrate` end to end on image folders (sim renders, the real stereo set) and live
``--collect`` from the sim rig; bad input gives one-line errors."""

from __future__ import annotations

import argparse
import json
import shutil

import cv2
import numpy as np
import pytest

from calibration.calibfile import load_calibration
from calibration.pipeline import calibrate_rig, detect_views
from calibration.report import report_paths
from rig.app.commands import calibrate as cmd
from rig.errors import ConfigError, DataError, RigdError
from tests.calib_sim_helpers import collinear_board_views
from tests.conftest import shared_data_dir


def _run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="rigd")
    cmd.add_parser(parser.add_subparsers())
    args = parser.parse_args(["calibrate", *argv])
    return args.func(args)


@pytest.fixture(scope="module")
def sim_images(tmp_path_factory):
    """DIR/<view>/<frame>.png of 8 board views of a collinear raw sim triplet."""
    rig, _, _, images, _ = collinear_board_views()  # the session's renders, 8 of them
    root = tmp_path_factory.mktemp("calib_images")
    for v, frames in images.items():
        (root / v).mkdir()
        for f, im in sorted(frames.items())[:8]:
            cv2.imwrite(str(root / v / f"{f}.png"), cv2.cvtColor(im, cv2.COLOR_RGB2BGR))
    return root, rig


def test_calibrate_folders_writes_file_report_and_preview(sim_images, tmp_path, capsys):
    root, rig = sim_images
    out = tmp_path / "calib.yaml"
    assert _run(["--images", str(root), "--board", "checkerboard:9x6:30", "-o", str(out),
                 "--size", "480x270"]) == 0
    cal = load_calibration(out, views=["left", "center", "right"], image_size=(640, 360))
    assert cal.rectified_size == (480, 270) and cal.reference == "center"
    assert cal.cameras["center"].K[0, 0] == pytest.approx(rig.raw_cameras["center"].K[0, 0],
                                                          rel=0.005)
    txt, js, png = report_paths(out)
    printed = capsys.readouterr().out
    assert txt.read_text().strip() in printed
    rep = json.loads(js.read_text())
    assert rep["calibration_id"] == cal.id
    assert rep["misalignment_median_px"]["left"] < 0.1
    assert rep["baseline_ratios"]["left"] == pytest.approx(1.0, abs=0.01)
    preview = cv2.imread(str(png))
    assert preview.shape == (270, 3 * 480, 3)
    green = (preview[..., 1] == 255) & (preview[..., 0] == 0) & (preview[..., 2] == 0)
    rows = np.flatnonzero(green.all(axis=1))
    assert len(rows) >= 4  # guide lines run across all three views


def test_plain_stereo_pair_without_center(sim_images, tmp_path):
    root, _ = sim_images
    pair = tmp_path / "pair"
    for v in ("left", "right"):
        shutil.copytree(root / v, pair / v)
    out = tmp_path / "pair.yaml"
    assert _run(["--images", str(pair), "--board", "checkerboard:9x6:30", "-o", str(out)]) == 0
    cal = load_calibration(out)
    assert cal.views == ["left", "right"] and cal.reference == "left"
    assert cal.positions_m["left"] == 0.0
    assert cal.positions_m["right"] == pytest.approx(0.080, abs=1e-3)
    assert cal.rectified_size == (640, 360)  # no --size, no rig: the raw size


def test_collect_from_the_sim_rig_then_calibrate(tmp_path, capsys):
    rig_file = tmp_path / "rig.yaml"
    rig_file.write_text("kind: sim\nsim: {views: [left, center, right], output: raw}\n"
                        "rectify: {width: 640, height: 360}\n")
    images, out = tmp_path / "views", tmp_path / "calib.yaml"
    assert _run(["--rig", str(rig_file), "--images", str(images), "--board",
                 "checkerboard:9x6:30", "-o", str(out), "--collect", "--count", "6"]) == 0
    assert sorted(p.name for p in images.iterdir()) == ["center", "left", "right"]
    assert len(list((images / "left").glob("*.png"))) == 6
    err = capsys.readouterr().err
    assert "accepted 6/6" in err and "left 6" in err and ("move the board" in err or "coverage" in err)
    cal = load_calibration(out, views=["left", "center", "right"], image_size=(960, 540))
    assert cal.rectified_size == (640, 360)
    assert cal.positions_m["right"] == pytest.approx(0.04, abs=2e-3)
    # the rig with its calibration now records rectified scenes
    rig_file.write_text(rig_file.read_text() + f"calibration: {out}\n")
    from capture.recorder import find_scenes, read_scene
    from rig.app.cli import main

    scenes = tmp_path / "scenes"
    assert main(["capture", "--rig", str(rig_file), "--out", str(scenes), "--scenes", "1", "--quiet"]) == 0
    (scene,) = find_scenes(scenes)
    mv = read_scene(scene)
    assert mv.rectified and mv.size == (360, 640) and mv.calibration_id
    assert mv.positions_m["right"] == pytest.approx(cal.positions_m["right"])


def test_bad_input_gives_one_line_errors(sim_images, tmp_path):
    root, _ = sim_images
    out = str(tmp_path / "c.yaml")
    cases = [
        (["--images", str(tmp_path / "none"), "--board", "checkerboard:9x6:30"], DataError,
         "folder not found"),
        (["--images", str(root), "--board", "checkerboard:9x6:0"], ConfigError, "must be positive"),
        (["--images", str(root), "--board", "checkerboard:9x6:30", "--size", "big"], ConfigError,
         "WIDTHxHEIGHT"),
    ]
    one = tmp_path / "one"
    shutil.copytree(root / "left", one / "left")
    cases.append((["--images", str(one), "--board", "checkerboard:9x6:30"], DataError,
                  "need at least two"))
    few = tmp_path / "few"
    for v in ("left", "right"):
        (few / v).mkdir(parents=True)
        for f in sorted((root / v).iterdir())[:3]:
            shutil.copy(f, few / v / f.name)
    cases.append((["--images", str(few), "--board", "checkerboard:9x6:30"], DataError,
                  r"found the board in 3 view\(s\), need at least 4"))
    wrong = tmp_path / "wrong"
    shutil.copytree(few, wrong)
    cases.append((["--images", str(wrong), "--board", "checkerboard:7x5:30"], DataError,
                  "was never found"))
    mixed = tmp_path / "mixed"
    shutil.copytree(few, mixed)
    im = cv2.imread(str(next((mixed / "right").iterdir())))
    cv2.imwrite(str(mixed / "right" / "zzz.png"), cv2.resize(im, (320, 180)))
    cases.append((["--images", str(mixed), "--board", "checkerboard:9x6:30"], DataError,
                  r"320×180.*640×360|640×360.*320×180"))
    corrupt = tmp_path / "corrupt"
    shutil.copytree(few, corrupt)
    (corrupt / "left" / "000.png").write_bytes(b"not a png")
    cases.append((["--images", str(corrupt), "--board", "checkerboard:9x6:30"], DataError,
                  r"000.png.*cannot be read"))
    for argv, exc, match in cases:
        with pytest.raises(exc, match=match) as e:
            _run([*argv, "-o", out])
        assert isinstance(e.value, RigdError) and "\n" not in str(e.value)


def test_real_stereo_board_images(tmp_path):
    """The Learning OpenCV 3 stereo set: 14 left/right 640×480 views of a 9×6 checkerboard."""
    data = shared_data_dir()
    src = data / "calibration" / "learning_opencv3_stereoData" if data else None
    if src is None or not src.is_dir():
        pytest.skip("real stereo board images not found (set RIGD_DATA or ../shared/data)")
    jobs = []
    for v in ("left", "right"):
        for p in sorted(src.glob(f"{v}[0-9][0-9].jpg")):
            jobs.append((v, p.stem[len(v):], lambda p=p: cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)))
    from calibration.board import parse_board

    board = parse_board("checkerboard:9x6")
    dets, sizes, seen = detect_views(board, jobs)
    assert seen == {"left": 14, "right": 14} and sizes["left"] == (640, 480)
    res = calibrate_rig(board, dets, sizes, (640, 480))
    cal = res.calibration
    for v in ("left", "right"):
        assert cal.cameras[v].rms_px < 0.35, v
    assert cal.cameras["right"].extrinsic_rms_px < 0.4
    from calibration.report import misalignment

    mis = misalignment(cal, res.detections)["right"]
    assert np.median(mis) < 0.2


def test_collect_sim_source_has_the_rig_sources_raw_cameras():
    """A calibration collected from the board-showing sim must fit the frames the sim rig's own
    raw source delivers later: the same TRUE cameras."""
    from calibration.board import parse_board
    from calibration.collect import SimBoardSource
    from capture.factory import sim_config
    from capture.sim_source import SimSource
    from rig.app.config import parse_rig

    cfg = parse_rig({"kind": "sim", "sim": {"output": "raw", "seed": 4, "raw_width": 480, "raw_height": 270}})
    rig_src, board_src = SimSource(sim_config(cfg)), SimBoardSource(cfg, parse_board("checkerboard:9x6:30"))
    rig_src.open()
    board_src.open()
    for v, cam in rig_src.rig.raw_cameras.items():
        other = board_src.rig.raw_cameras[v]
        for name in ("K", "dist", "R", "t"):
            np.testing.assert_array_equal(getattr(cam, name), getattr(other, name))


def test_coverage_hint_names_the_empty_ninths():
    from calibration.collect import Coverage

    cov = Coverage()
    cov.add(np.array([[10.0, 10.0], [50.0, 40.0]]), (300, 150))  # top-left ninth only
    hint = cov.hint()
    assert hint.startswith("move the board to:") and "top-left" not in hint
    assert all(c in hint for c in ("top-right", "bottom-left", "middle", "bottom-right"))
    xs, ys = np.meshgrid(np.linspace(1, 299, 7), np.linspace(1, 149, 7))
    cov.add(np.stack([xs.ravel(), ys.ravel()], 1), (300, 150))
    assert "coverage good" in cov.hint()

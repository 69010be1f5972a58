"""Calibration file: human-readable YAML, atomic save, round trip, refusals that fit the rig."""

from __future__ import annotations

import os

import numpy as np
import pytest
import yaml

from calibration.calibfile import (
    Calibration,
    CameraCalibration,
    dumps,
    load_calibration,
    save_calibration,
)
from calibration.collinear import collinear_rectify
from rig.errors import DataError
from tests.test_calib_collinear import SIZE, TRIPLET, make_rig


def _calibration() -> Calibration:
    cams = make_rig(TRIPLET)
    rect = collinear_rectify(cams, "center", (320, 180))
    cc = {v: CameraCalibration(K=c.K, dist=c.dist, rotation=c.R, center_m=c.center_m,
                               image_size=SIZE, R=rect.rotations[v], P=rect.projections[v],
                               position_m=rect.positions_m[v], axis=rect.axes[v], rms_px=0.1,
                               extrinsic_rms_px=None if v == "center" else 0.12, views=12)
          for v, c in cams.items()}
    return Calibration("multi-eye", "center", cc, rect.size, rect.K, rect.R_rect, rect.crop,
                       rect.focal_unscaled, "checkerboard:9x6:25",
                       extra={"offaxis_mm": {v: 0.0 for v in cams}})


def test_round_trip_and_readable(tmp_path):
    cal = _calibration()
    path = save_calibration(cal, tmp_path / "calib.yaml")
    assert cal.id.startswith("calib-") and cal.date.endswith("Z")
    text = path.read_text()
    data = yaml.safe_load(text)
    assert data["format"] == "rigd-calibration" and data["version"] == 1
    assert data["views"] == ["left", "center", "right"]
    assert data["baselines_m"] == pytest.approx({"left": 0.04, "right": 0.04})
    assert "K:\n    - [" in text  # one matrix row per line, readable
    back = load_calibration(path, views=["left", "center", "right"], image_size=SIZE)
    assert back.id == cal.id and back.board == cal.board and back.reference == "center"
    assert back.rectified_size == (320, 180)
    np.testing.assert_allclose(back.K_rect, cal.K_rect, rtol=1e-11)
    for v in cal.views:
        a, b = cal.cameras[v], back.cameras[v]
        for name in ("K", "dist", "rotation", "center_m", "R", "P"):
            np.testing.assert_allclose(getattr(b, name), getattr(a, name), rtol=1e-10, atol=1e-14)
        assert b.position_m == pytest.approx(a.position_m) and b.image_size == SIZE
    assert back.baselines_m == pytest.approx(cal.baselines_m)


def test_id_changes_with_content(tmp_path):
    a, b = _calibration(), _calibration()
    b.cameras["left"].K[0, 0] += 1.0
    save_calibration(a, tmp_path / "a.yaml")
    save_calibration(b, tmp_path / "b.yaml")
    assert a.id.split("-")[-1] != b.id.split("-")[-1]


def test_save_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "calib.yaml"
    save_calibration(_calibration(), path)
    before = path.read_text()

    def boom(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
        save_calibration(_calibration(), path)
    assert path.read_text() == before  # the old file is untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["calib.yaml"]  # no temp file left


def _write(tmp_path, mutate):
    data = yaml.safe_load(dumps(_calibration()))
    data["id"] = "calib-x"
    mutate(data)
    p = tmp_path / "c.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


@pytest.mark.parametrize(
    "mutate, kwargs, match",
    [
        (lambda d: None, {"image_size": (1920, 1080)}, r"calibrated at 640×360, it now delivers 1920×1080"),
        (lambda d: None, {"views": ["center", "right"]}, r"made for 3 cameras .* the rig has 2"),
        (lambda d: d.update(version=7), {}, r"format version 7"),
        (lambda d: d.update(format="other"), {}, "not a rigd calibration file"),
        (lambda d: d["cameras"]["left"].pop("K"), {}, r"missing 'cameras.left.K'"),
        (lambda d: d["cameras"]["left"].update(dist=[1, 2]), {}, r"cameras.left.dist' expected \(5,\)"),
    ],
)
def test_refusals(tmp_path, mutate, kwargs, match):
    p = _write(tmp_path, mutate)
    with pytest.raises(DataError, match=match) as e:
        load_calibration(p, **kwargs)
    assert "\n" not in str(e.value) and str(p) in str(e.value)


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(DataError, match="not found; run `rigd calibrate`"):
        load_calibration(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("format: [unclosed\n")
    with pytest.raises(DataError, match="malformed YAML"):
        load_calibration(bad)


def test_load_for_rig_checks_cameras_and_sizes(tmp_path):
    from calibration.calibfile import load_for_rig
    from rig.app.config import parse_rig

    path = save_calibration(_calibration(), tmp_path / "calib.yaml")
    cams = {v: {"source": f"/dev/video{i}", "width": 640, "height": 360}
            for i, v in enumerate(["left", "center", "right"])}
    cfg = parse_rig({"kind": "multi-eye", "cameras": cams, "calibration": str(path)})
    assert load_for_rig(cfg).views == ["left", "center", "right"]
    cams["left"]["width"], cams["left"]["height"] = 1280, 720
    with pytest.raises(DataError, match=r"'left' was calibrated at 640×360, it now delivers 1280×720"):
        load_for_rig(parse_rig({"kind": "multi-eye", "cameras": cams, "calibration": str(path)}))
    two = {v: c for v, c in cams.items() if v != "left"}
    with pytest.raises(DataError, match="made for 3 cameras"):
        load_for_rig(parse_rig({"kind": "multi-eye", "cameras": two, "calibration": str(path)}))


def test_load_for_rig_checks_a_sim_rig_against_its_own_raw_size(tmp_path):
    """A sim rig's raw frames are rendered at its sim.raw_width × raw_height, so a calibration
    made at that size fits it (it used to be checked against SimConfig's default 960×540)."""
    from calibration.calibfile import load_for_rig
    from rig.app.config import parse_rig

    path = save_calibration(_calibration(), tmp_path / "calib.yaml")  # calibrated at 640×360
    w, h = SIZE
    sim = {"output": "raw", "raw_width": w, "raw_height": h}
    cfg = parse_rig({"kind": "sim", "sim": sim, "calibration": str(path)})
    assert load_for_rig(cfg).cameras["center"].image_size == (w, h)
    other = parse_rig({"kind": "sim", "sim": {**sim, "raw_width": 2 * w, "raw_height": 2 * h},
                       "calibration": str(path)})
    with pytest.raises(DataError, match=rf"calibrated at {w}×{h}, it now delivers {2 * w}×{2 * h}"):
        load_for_rig(other)

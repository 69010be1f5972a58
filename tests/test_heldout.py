"""The evaluation split and its yardstick: training reads no evaluation scene, the KITTI 2012
loader, benchmarks/heldout_eval.py and benchmarks/adapt_heldout.py's pieces."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from benchmarks import heldout_eval, train_default
from benchmarks.adapt_heldout import criteria, export_scenes
from benchmarks.common import eval_data_dir, shared_data_dir
from capture.datasets import kitti_frames, load_kitti
from capture.recorder import find_scenes, read_scene
from online.checkpoint import DEFAULT_WEIGHTS
from rig.app.cli import main
from rig.errors import DataError

torch.set_num_threads(1)


def test_training_reads_no_evaluation_scene_without_the_flag(monkeypatch):
    def looked(*_):
        raise AssertionError("real_triplets looked for the shared data without --read-eval-data")

    monkeypatch.setattr(train_default, "shared_data_dir", looked)
    assert train_default.real_triplets(1) == [] and train_default.real_triplets(2) == []


@pytest.mark.skipif(shared_data_dir() is None, reason="no shared data (../shared/data, $RIGD_DATA)")
def test_the_flag_that_contaminates_the_evaluation_reads_the_shared_triplets():
    scenes = train_default.real_triplets(2, read_eval_data=True)
    assert len(scenes) >= 3 and all(s.name.startswith("mb-") for s in scenes)


def _fake_kitti2012(root: Path, h: int = 20, w: int = 40) -> Path:
    d = root / "kitti2012" / "training"
    rng = np.random.default_rng(0)
    for sub in ("colored_0", "colored_1", "disp_occ"):
        (d / sub).mkdir(parents=True)
    img = rng.integers(0, 255, (h, w, 3), np.uint8)
    cv2.imwrite(str(d / "colored_0" / "000000_10.png"), img)
    cv2.imwrite(str(d / "colored_1" / "000000_10.png"), np.roll(img, -3, axis=1))
    gt = np.zeros((h, w), np.uint16)
    gt[:, : w // 2] = 3 * 256  # the right half unknown (0), as KITTI's sparse laser truth
    cv2.imwrite(str(d / "disp_occ" / "000000_10.png"), gt)
    cv2.imwrite(str(d / "colored_0" / "000001_10.png"), img)  # no right image: left out
    return d


def test_kitti2012_layout_loads_as_a_two_view_set(tmp_path):
    d = _fake_kitti2012(tmp_path)
    frames = kitti_frames(tmp_path, "kitti2012")
    assert [f.name for f in frames] == ["000000_10.png"]
    mv = load_kitti(frames[0], 0.5)
    assert mv.views == ["center", "right"] and mv.extra["dataset"] == "kitti2012"
    assert mv.images["center"].shape == (10, 20, 3)
    np.testing.assert_array_equal(np.unique(mv.gt_disparity), [0.0, 1.5])  # 3 px at half size
    assert kitti_frames(tmp_path, "kitti2015") == []
    with pytest.raises(DataError, match="colored_0"):
        load_kitti(d / "disp_occ" / "000000_10.png")


def test_training_pairs_leave_out_copies_of_evaluation_images(tmp_path, monkeypatch):
    # a repository's sample pair can be a held-out frame under another name, re-encoded or
    # resized: train_default's pairs leave it out, by picture, not by file bytes
    d = _fake_kitti2012(tmp_path / "eval", h=96, w=200)
    monkeypatch.setenv("RIGD_EVAL_DATA", str(tmp_path / "eval"))
    left = cv2.imread(str(d / "colored_0" / "000000_10.png"))
    right = cv2.imread(str(d / "colored_1" / "000000_10.png"))
    copy, other = tmp_path / "pairs" / "copy", tmp_path / "pairs" / "other"
    for folder in (copy, other):
        folder.mkdir(parents=True)
    cv2.imwrite(str(copy / "left.jpg"), cv2.resize(left, (400, 192)), [cv2.IMWRITE_JPEG_QUALITY, 90])
    cv2.imwrite(str(copy / "right.jpg"), cv2.resize(right, (400, 192)))
    rng = np.random.default_rng(5)
    img = cv2.GaussianBlur(rng.integers(0, 255, (192, 400, 3), np.uint8), (5, 5), 0)
    cv2.imwrite(str(other / "left.png"), img)
    cv2.imwrite(str(other / "right.png"), np.roll(img, -4, axis=1))
    scenes = train_default.real_pairs([str(tmp_path / "pairs")], [400], (160, 320))
    assert [s.name for s in scenes] == ["pair-pairs-other-w400"]


def test_training_reads_three_view_sets_beside_pairs_and_draws_them_apart(tmp_path):
    from online.adapt import sample_batch

    rng = np.random.default_rng(6)
    img = cv2.GaussianBlur(rng.integers(0, 255, (192, 400, 3), np.uint8), (5, 5), 0)
    pair, row = tmp_path / "real" / "pair", tmp_path / "real" / "row"
    for folder in (pair, row):
        folder.mkdir(parents=True)
    cv2.imwrite(str(pair / "left.png"), img)
    cv2.imwrite(str(pair / "right.png"), np.roll(img, -4, axis=1))
    for view, shift in (("left", 6), ("center", 0), ("right", -6)):
        cv2.imwrite(str(row / f"{view}.png"), np.roll(img, shift, axis=1))
    pairs, three = train_default.split_by_views(
        train_default.real_pairs([str(tmp_path / "real")], [400], (160, 320)))
    assert [s.name for s in pairs] == ["pair-real-pair-w400"]
    assert [s.name for s in three] == ["pair-real-row-w400"]
    # the set's proxy is the three-view cross-check: 6 px, from both side views
    (s,) = three
    assert set(s.images) == {"left", "center", "right"}
    assert abs(float(np.median(s.proxy[s.keep])) - 6.0) < 0.5
    batch = sample_batch(three, 2, (160, 320), rng)
    assert batch["images"]["left"].shape == batch["images"]["right"].shape == (2, 3, 160, 320)


@pytest.mark.skipif(eval_data_dir() is None, reason="no $RIGD_EVAL_DATA")
def test_the_brought_in_kitti2012_frames_have_real_ground_truth():
    frames = kitti_frames(eval_data_dir(), "kitti2012")
    assert len(frames) >= 3  # frames 0-2, and 70 since 2026-12-20
    for f in frames:
        mv = load_kitti(f)
        known = mv.gt_disparity > 0
        assert 0.1 < known.mean() < 0.8  # sparse laser ground truth
        assert 1.0 < mv.gt_disparity[known].mean() < 100.0


@pytest.fixture(scope="module")
def sim_scenes():
    sim = pytest.importorskip("capture.sim")
    return [sim.SimRig(sim.SimConfig(width=128, height=96, focal_px=112.0, seed=s,
                                     supersample=1)).render() for s in (0, 1)]


def test_heldout_eval_scores_every_method_and_the_hint_holes(sim_scenes):
    res = heldout_eval.evaluate_set("sim", sim_scenes, {"default": DEFAULT_WEIGHTS})
    ms = res["methods"]
    assert set(ms) == {"sgbm", "proxy_fill", "default", "default_lr", "default_guided",
                       "default_both", "default_both_guided"}
    # the net's own left–right check fills the occlusions it bleeds the foreground into
    lr = ms["default_lr"]["mean"]
    assert lr["holes_occluded_bad2"] < ms["default"]["mean"]["holes_occluded_bad2"]
    # both side pairs (a three-view set): a pixel hidden in the right view is matched in the
    # left one, so where the right view is blind the fused map is the better one
    both, one = ms["default_both"]["mean"], ms["default"]["mean"]
    assert both["holes_occluded_epe"] < one["holes_occluded_epe"]
    assert ms["proxy_fill"]["mean"]["all_epe"] < ms["sgbm"]["mean"]["all_epe"]
    assert 0.0 < res["holes_share"] < 0.5
    for method in ms.values():
        for row in method["scenes"]:
            # the holes and the kept pixels split the pixels with ground truth
            parts = sum(row[f"{p}_n"] for p in heldout_eval.HOLE_PARTS[1:])
            assert parts == row["holes_n"] < row["all_n"]
    table = heldout_eval.table_all([res])
    assert "no network: proxy + row fill" in table and "default, guided" in table
    assert "default, unguided, both side pairs (rigd infer with LEFT)" in table
    assert "default, unguided, own left–right check (rigd infer --no-guide)" in table
    holes = heldout_eval.table_holes([res])
    assert "row fill of the hint" in holes and "StereoSGBM" not in holes
    (line,) = heldout_eval.verdict([res])
    assert line.startswith("sim: in the holes") and line.split(": ")[-1] in (
        "the guided stage wins", "mixed", "the row fill wins")


def test_adapt_heldout_exports_without_ground_truth_and_judges_by_the_issue_bars(
        sim_scenes, tmp_path):
    assert export_scenes(sim_scenes, tmp_path / "scenes") == 2
    paths = find_scenes(tmp_path / "scenes")
    assert len(paths) == 2
    for p in paths:
        assert not (p / "disparity.png").exists()
        mv = read_scene(p)
        assert mv.gt_disparity is None
    np.testing.assert_array_equal(read_scene(paths[0]).images["center"],
                                  sim_scenes[0].images["center"])

    def res(b0, b1, g0, g1):
        return {"methods": {"start": {"mean": {"all_bad2": b0}},
                            "adapted": {"mean": {"all_bad2": b1}},
                            "start_guided": {"mean": {"all_bad2": g0}},
                            "adapted_guided": {"mean": {"all_bad2": g1}}}}

    ok = criteria(res(10.0, 6.0, 2.0, 2.0))
    assert ok[0].endswith(": met") and "-40 %" in ok[0] and ok[1].endswith(": met")
    bad = criteria(res(10.0, 8.0, 2.0, 2.1))
    assert bad[0].endswith("not met") and bad[1].endswith("not met") and len(bad) == 2
    three = res(10.0, 8.0, 2.0, 2.0)
    three["methods"].update({"start_both": {"mean": {"all_bad2": 9.0}},
                             "adapted_both": {"mean": {"all_bad2": 5.0}}})
    lines = criteria(three)
    assert lines[2].startswith("unguided, both side pairs Bad-2 9.00 → 5.00 %")
    assert lines[2].endswith(": met") and len(lines) == 3


def test_adapt_heldout_passes_the_rig_file_to_the_finetune_command(tmp_path, monkeypatch):
    import json

    import rig.app.cli as cli
    from benchmarks import adapt_heldout

    seen = []

    def fake_main(argv):
        seen.append(argv)
        Path(argv[argv.index("--summary-json") + 1]).write_text(json.dumps({"steps_run": 3}))
        return 0

    monkeypatch.setattr(cli, "main", fake_main)
    args = (tmp_path / "scenes", tmp_path / "ckpt", 3, tmp_path / "start.pt", 4)
    assert adapt_heldout.finetune(*args, tmp_path / "a.json") == {"steps_run": 3}
    assert "--rig" not in seen[0]  # the built-in sim's settings: fine-tuning's defaults
    adapt_heldout.finetune(*args, tmp_path / "b.json", rig="my-rig.yaml")
    assert seen[1][seen[1].index("--rig") + 1] == "my-rig.yaml"
    # a failing command is named, not swallowed
    monkeypatch.setattr(cli, "main", lambda argv: 2)
    with pytest.raises(DataError, match="exited with status 2"):
        adapt_heldout.finetune(*args, tmp_path / "c.json")


def test_finetune_refuses_a_holdout_period_below_two(tmp_path, capsys):
    assert main(["finetune", "--data", str(tmp_path), "--steps", "1",
                 "--holdout-every", "1"]) == 2
    err = capsys.readouterr().err
    assert "--holdout-every" in err and "at least 2" in err and "Traceback" not in err


def test_the_wide_range_sim_teaches_the_top_of_the_disparity_range():
    # the default sim's disparities stop near 36 px at 640 wide: a net trained on it alone
    # never answered more than ~32 on real scenes that go to 63 (Middlebury 2014)
    wide = train_default.sim_scenes(1, 640, 480, 560.0, seed=21, hard=False, **train_default.WIDE_SIM)
    base = train_default.sim_scenes(1, 640, 480, 560.0, seed=21, hard=False)
    top = [float(np.percentile(s.extra["gt"][s.extra["gt"] > 0], 99)) for s in (wide[0], base[0])]
    assert 45.0 < top[0] < 64.0 and top[1] < 40.0, top


def test_a_held_out_set_whose_data_is_absent_is_named_with_where_to_put_it(monkeypatch):
    from benchmarks.adapt_heldout import load_set
    from benchmarks.heldout_eval import SET_KEYS, heldout_set, heldout_sets
    from rig.errors import DataError

    monkeypatch.delenv("RIGD_EVAL_DATA", raising=False)
    assert heldout_set("kitti2012") is None
    assert all(not name.endswith("(RIGD_EVAL_DATA, half size)") for name, _ in heldout_sets(quick=True))
    with pytest.raises(DataError, match=r"--set kitti2012: .*\$RIGD_EVAL_DATA"):
        load_set("kitti2012")
    with pytest.raises(KeyError):
        heldout_set("middlebury2005")  # never a held-out set of this project: reserved
    assert "middlebury2005" not in SET_KEYS

"""Bad scenes among good ones (truncated PNG, missing view, foreign meta.json, ground truth of
the wrong size) are skipped once each with a counted warning by every command that reads scenes;
only a folder with no good scene left is an error."""

from __future__ import annotations

import json
import logging

import cv2
import numpy as np
import pytest

from capture.recorder import SceneWriter, read_scene
from capture.scene_source import SceneDirSource
from rig.app.cli import main
from rig.errors import DataError
from tests.conftest import make_multiview

N_GOOD = 3


@pytest.fixture
def mixed(tmp_path):
    root = tmp_path / "scenes"
    w = SceneWriter(root)
    paths = [w.write(make_multiview(h=48, w=64, seed=i, seq=i)) for i in range(N_GOOD + 4)]
    trunc, missing, foreign, wrong_gt = paths[N_GOOD:]
    data = (trunc / "center.png").read_bytes()
    (trunc / "center.png").write_bytes(data[: len(data) // 3])
    (missing / "right.png").unlink()
    (foreign / "meta.json").write_text(json.dumps({"frames": 3}))
    cv2.imwrite(str(wrong_gt / "disparity.png"), np.ones((10, 12), np.uint16))
    return root


def _skips(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if "skipping bad scene" in ln]


def test_wrong_size_ground_truth_is_a_bad_scene(mixed):
    wrong = sorted(mixed.iterdir())[-1]
    with pytest.raises(DataError, match="ground truth"):
        read_scene(wrong)


def test_eval_skips_each_bad_scene_once(mixed, capsys):
    assert main(["eval", "--data", str(mixed), "--method", "sgbm", "--max-disp", "16"]) == 0
    out, err = capsys.readouterr()
    assert len(_skips(err)) == 4
    assert f"{N_GOOD} scene(s) evaluated, 4 bad scene(s) skipped" in out


def test_train_skips_bad_scenes_before_the_loader(mixed, tmp_path, capsys):
    rc = main(["train", "--data", str(mixed), "--steps", "1", "--batch", "1", "--crop", "32", "64",
               "--workers", "0", "--threads", "1", "--out", str(tmp_path / "run")])
    out, err = capsys.readouterr()
    assert rc == 0 and len(_skips(err)) == 4
    assert f"on {N_GOOD} scenes" in out


def test_replay_skips_a_bad_scene_once_not_every_lap(mixed, caplog):
    caplog.set_level(logging.WARNING)
    src = SceneDirSource(mixed, fps=1e6)
    src.open()
    seen = [src.capture().extra["path"] for _ in range(3 * N_GOOD)]  # three laps
    skips = [r for r in caplog.records if "skipping bad scene" in r.getMessage()]
    assert len(set(seen)) == N_GOOD and len(skips) == 4
    assert src.stats()["bad_scenes"] == 4


def test_a_folder_of_only_bad_scenes_is_one_error(mixed, capsys):
    for p in sorted(mixed.iterdir())[:N_GOOD]:
        (p / "meta.json").write_text("{}")
    assert main(["eval", "--data", str(mixed), "--method", "sgbm", "--max-disp", "16"]) == 2
    assert "all 7 scene(s) are bad" in capsys.readouterr().err

"""rigd train / eval / infer end to end on tiny recorded sim scenes, and their faults."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from capture.recorder import SceneWriter
from online import checkpoint as ckpt_mod
from online.metrics import disparity_metrics
from online.sgbm import fill_invalid, sgbm_disparity
from rig.app.cli import main

torch.set_num_threads(1)
sim = pytest.importorskip("capture.sim")


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("scenes")
    w = SceneWriter(root)
    for seed in range(3):
        cfg = sim.SimConfig(width=96, height=48, focal_px=84.0, seed=seed, supersample=1)
        w.write(sim.SimRig(cfg).render())
    return root


TRAIN = ["--steps", "3", "--batch", "2", "--crop", "32", "64", "--max-disp", "16",
         "--workers", "0", "--threads", "1", "--log-every", "1", "--checkpoint-every", "2"]


@pytest.fixture(scope="module")
def trained(scenes, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    assert main(["train", "--data", str(scenes), "--out", str(out), *TRAIN]) == 0
    return out / "last.pt"


def test_train_writes_a_checkpoint_and_resumes(trained, scenes, capsys):
    payload = ckpt_mod.read_checkpoint(trained)
    assert payload["trainer"]["step"] == 3 and payload["preset"] == "small"
    assert payload["config"]["crop"] == (32, 64)
    out = trained.parent
    assert main(["train", "--data", str(scenes), "--out", str(out), "--resume", *TRAIN[:1],
                 "5", *TRAIN[2:]]) == 0
    text = capsys.readouterr().out
    assert "resumed" in text and "step 5/5" in text and "samples/s" in text
    assert ckpt_mod.read_checkpoint(out / "last.pt")["trainer"]["step"] == 5


def test_train_refuses_another_presets_checkpoint(trained, scenes, tmp_path, capsys):
    rc = main(["train", "--data", str(scenes), "--out", str(tmp_path), "--preset", "paper",
               "--resume", str(trained), *TRAIN])
    assert rc == 2
    assert "expected network preset 'paper', found 'small'" in capsys.readouterr().err


def test_train_without_scenes_is_a_one_line_error(tmp_path, capsys):
    assert main(["train", "--data", str(tmp_path), *TRAIN]) == 2
    err = capsys.readouterr().err
    assert "expected recorded scenes" in err and err.count("\n") == 1


def test_eval_checkpoint_and_sgbm_write_consistent_json(trained, scenes, tmp_path, capsys):
    j1, j2 = tmp_path / "net.json", tmp_path / "sgbm.json"
    assert main(["eval", "--data", str(scenes), "--checkpoint", str(trained), "--json", str(j1),
                 "--threads", "1"]) == 0
    assert main(["eval", "--data", str(scenes), "--method", "sgbm", "--max-disp", "16",
                 "--json", str(j2)]) == 0
    table = capsys.readouterr().out
    assert "epe_occ" in table and "mean" in table
    for j in (j1, j2):
        res = json.loads(j.read_text())
        assert len(res["scenes"]) == 3
        epes = [s["epe"] for s in res["scenes"]]
        assert res["mean"]["epe"] == pytest.approx(sum(epes) / 3)
    # the classical peer does its job on sim scenes: most pixels within 2 px
    assert json.loads(j2.read_text())["mean"]["bad2"] < 40.0


def test_infer_any_size_writes_all_outputs(trained, tmp_path):
    rig = sim.SimRig(sim.SimConfig(width=70, height=50, focal_px=60.0, seed=7, supersample=1))
    mv = rig.render()
    paths = {}
    for v in ("center", "right", "left"):
        paths[v] = tmp_path / f"{v}.png"
        cv2.imwrite(str(paths[v]), cv2.cvtColor(mv.images[v], cv2.COLOR_RGB2BGR))
    out = tmp_path / "out"
    assert main(["infer", "--checkpoint", str(trained), str(paths["center"]), str(paths["right"]),
                 str(paths["left"]), "-o", str(out), "--threads", "1"]) == 0
    d16 = cv2.imread(str(out / "disparity.png"), cv2.IMREAD_UNCHANGED)
    d = np.load(out / "disparity.npy")
    assert d16.dtype == np.uint16 and d16.shape == (50, 70) == d.shape
    assert np.abs(d16 / 256.0 - d).max() <= 1 / 512 + 1e-6
    assert cv2.imread(str(out / "disparity_color.png")).shape == (50, 70, 3)
    sigma = np.load(out / "uncertainty.npy")
    assert sigma.shape == (50, 70) and (sigma > 0).all()
    assert cv2.imread(str(out / "uncertainty.png"), cv2.IMREAD_UNCHANGED).shape == (50, 70)


def test_infer_without_weights_says_how_to_get_them(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(ckpt_mod, "DEFAULT_WEIGHTS", tmp_path / "none.pt")
    img = tmp_path / "c.png"
    cv2.imwrite(str(img), np.zeros((20, 20, 3), np.uint8))
    assert main(["infer", str(img), str(img), "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "no --checkpoint given" in err and "rigd train" in err and err.count("\n") == 1
    assert main(["infer", "--checkpoint", "x.pt", str(tmp_path / "missing.png"), str(img),
                 "-o", str(tmp_path / "o")]) == 2
    assert "missing.png' not found; expected a PNG or JPEG file" in capsys.readouterr().err


def test_sgbm_recovers_a_known_shift_and_fills_holes():
    rng = np.random.default_rng(0)
    tex = cv2.resize(rng.integers(0, 255, (40, 90, 3), dtype=np.uint8), (180, 80),
                     interpolation=cv2.INTER_LINEAR)
    center, right = tex[:, 10:170], tex[:, 17:177]  # I_c(u) = T(u + 10) = I_r(u − 7)
    d = sgbm_disparity(np.ascontiguousarray(center), np.ascontiguousarray(right), 16)
    m = disparity_metrics(d[:, 24:], np.full((80, 136), 7.0, np.float32))
    assert m["epe"] < 0.5 and m["bad1"] < 5.0
    holes = np.array([[0.0, 3.0, 0.0, 0.0, 5.0, 0.0]], np.float32)
    assert fill_invalid(holes).tolist() == [[3.0, 3.0, 3.0, 3.0, 5.0, 5.0]]


@pytest.mark.slow
def test_train_under_torchrun_uses_ddp_and_writes_one_checkpoint(scenes, tmp_path):
    # two CPU processes (gloo) through torch's own launcher: the distributed path really runs
    import os
    import subprocess
    import sys

    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("WORLD_SIZE", None)
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
           "--master_port", "29517", "-m", "rig.app.cli", "train", "--data", str(scenes),
           "--out", str(out), *TRAIN]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240,
                         cwd=os.path.dirname(os.path.dirname(__file__)))
    assert res.returncode == 0, res.stderr[-2000:]
    assert "batch 2×2" in res.stdout  # per-rank batch × world size
    assert res.stdout.count("saved ") == 1  # rank 0 only
    assert ckpt_mod.read_checkpoint(out / "last.pt")["trainer"]["step"] == 3


def test_infer_with_the_shipped_weights_is_guided_and_beats_the_net_alone(tmp_path, capsys):
    # the default weights take the views' multiscopic proxy as a hint (online/guide.py); on a
    # fresh sim scene that must bring the disparity closer to the truth than --no-guide
    mv = sim.SimRig(sim.SimConfig(width=320, height=240, focal_px=280.0, seed=4242)).render()
    paths = {}
    for v in ("center", "right", "left"):
        paths[v] = tmp_path / f"{v}.png"
        cv2.imwrite(str(paths[v]), cv2.cvtColor(mv.images[v], cv2.COLOR_RGB2BGR))
    gt = np.nan_to_num(mv.gt_disparity.astype(np.float32))
    epe = {}
    # the net alone: --lr-check 0 (its own left–right check, on by default without the hint,
    # is a fill of its own: tested below)
    for label, extra in (("guided", []), ("unguided", ["--no-guide", "--lr-check", "0"])):
        out = tmp_path / label
        assert main(["infer", str(paths["center"]), str(paths["right"]), str(paths["left"]),
                     "-o", str(out), "--threads", "1", *extra]) == 0
        epe[label] = disparity_metrics(np.load(out / "disparity.npy"), gt)["epe"]
    # (0.269 against 0.286 px with the 2026-12-22 step-12500 weights, 0.270 against 0.314 with
    # step 11500: the guided output stayed, the unguided net came nearer to it; unguided with
    # its left–right check, 0.256, it is below the guided output on this scene)
    assert epe["guided"] < epe["unguided"], epe


def test_infer_no_guide_checks_left_right_and_beats_the_unchecked_net(tmp_path, capsys):
    # unguided, `rigd infer` matches the pair both ways (online/consistency.py) and fills the
    # pixels the two directions disagree on, mostly background the right view cannot see
    mv = sim.SimRig(sim.SimConfig(width=320, height=240, focal_px=280.0, seed=4243)).render()
    paths = {}
    for v in ("center", "right"):
        paths[v] = tmp_path / f"{v}.png"
        cv2.imwrite(str(paths[v]), cv2.cvtColor(mv.images[v], cv2.COLOR_RGB2BGR))
    gt = np.nan_to_num(mv.gt_disparity.astype(np.float32))
    occ = np.asarray(mv.occlusion["right"], bool)
    got = {}
    for label, extra in (("checked", []), ("unchecked", ["--lr-check", "0"])):
        out = tmp_path / label
        assert main(["infer", str(paths["center"]), str(paths["right"]), "-o", str(out),
                     "--threads", "1", "--no-guide", *extra]) == 0
        d = np.load(out / "disparity.npy")
        got[label] = (disparity_metrics(d, gt)["bad2"],
                      disparity_metrics(d, gt, valid=(gt > 0) & occ)["bad2"])
    assert got["checked"][1] < 0.8 * got["unchecked"][1], got  # the occluded background
    assert got["checked"][0] < got["unchecked"][0], got
    with pytest.raises(SystemExit) as e:
        main(["infer", str(paths["center"]), str(paths["right"]), "-o", str(tmp_path / "x"),
              "--no-guide", "--lr-check", "-1"])
    assert e.value.code == 2
    assert "--lr-check: expected a threshold in px ≥ 0 (0: off), got '-1'" in capsys.readouterr().err


def test_eval_no_guide_applies_the_check_and_says_so(tmp_path, capsys):
    root = tmp_path / "scenes"
    w = SceneWriter(root)
    for seed in (4243, 4244):
        w.write(sim.SimRig(sim.SimConfig(width=320, height=240, focal_px=280.0, seed=seed)).render())
    res = {}
    for label, extra in (("checked", []), ("unchecked", ["--lr-check", "0"])):
        j = tmp_path / f"{label}.json"
        assert main(["eval", "--data", str(root), "--no-guide", "--json", str(j), "--threads", "1",
                     *extra]) == 0
        res[label] = json.loads(j.read_text())
    out = capsys.readouterr().out
    assert out.count("with its own left–right check (2 px)") == 1
    assert res["checked"]["lr_check_px"] == 2.0 and res["unchecked"]["lr_check_px"] == 0.0
    assert not res["checked"]["guided"]
    assert res["checked"]["mean"]["bad2"] < res["unchecked"]["mean"]["bad2"], res


def test_infer_min_width_upsamples_a_small_camera_to_the_weights_scale(tmp_path):
    """``--min-width 640`` runs the net on the views upsampled ×4 and brings the maps back at
    160×120. The shipped weights trained on scenes 320–820 px wide: at 160 px they no longer
    fail outright (the weights before 2026-12-20, trained at 640 alone, were over 4× worse)
    but the training scale still does better."""
    mv = sim.SimRig(sim.SimConfig(width=160, height=120, focal_px=140.0, seed=9001,
                                  supersample=1)).render()
    paths = {}
    for v in ("center", "right"):
        paths[v] = tmp_path / f"{v}.png"
        cv2.imwrite(str(paths[v]), cv2.cvtColor(mv.images[v], cv2.COLOR_RGB2BGR))
    gt = np.nan_to_num(mv.gt_disparity.astype(np.float32))
    epe = {}
    for label, extra in (("as given", []), ("upsampled", ["--min-width", "640"])):
        out = tmp_path / label.replace(" ", "_")
        assert main(["infer", str(paths["center"]), str(paths["right"]), "-o", str(out),
                     "--threads", "1", "--no-guide", *extra]) == 0
        d = np.load(out / "disparity.npy")
        assert d.shape == (120, 160)
        epe[label] = disparity_metrics(d, gt)["epe"]
    assert epe["upsampled"] < 0.6 and epe["upsampled"] < 0.7 * epe["as given"], epe

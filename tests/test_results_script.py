"""benchmarks/make_results.py in --quick mode on two tiny sim scenes, and its helpers.

Budget: about 10–20 s on the shared 2-core machine (two 160×96 scenes rendered, StereoSGBM, a
constant guess, and the default weights' forward pass when they are shipped).
"""

from __future__ import annotations

import json
import math

import cv2
import pytest
import torch

from benchmarks import make_results, plotting


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_quick_sim_section_writes_finite_metrics_and_sgbm_beats_a_constant(tmp_path):
    out = tmp_path / "docs"
    out.mkdir()
    (out / "RESULTS.md").write_text("intro stays\n<!-- table:sim -->\nold table\n"
                                    "<!-- /table:sim -->\nclosing prose stays\n")
    rc = make_results.main(["--quick", "--only", "sim", "--work", str(tmp_path / "work"),
                            "--out", str(out)])
    assert rc == 0
    data = json.loads((out / "results" / "sim_test.json").read_text())
    assert data["test_seed"] == make_results.TEST_SEED and list(data["scales"]) == ["160x96"]
    methods = data["scales"]["160x96"]["methods"]
    assert "StereoSGBM" in methods and "constant (median true disparity)" in methods
    for name, r in methods.items():
        assert len(r["scenes"]) == 2, name
        for k in ("epe", "bad0.5", "bad1", "bad2", "d1"):
            assert math.isfinite(r["mean"][k]), (name, k)
        assert 0 <= r["mean"]["bad2"] <= r["mean"]["bad1"] <= r["mean"]["bad0.5"] <= 100
    sgbm, const = methods["StereoSGBM"]["mean"], methods["constant (median true disparity)"]["mean"]
    # a real matcher must beat guessing one disparity everywhere on textured sim scenes
    assert sgbm["epe"] < const["epe"] and sgbm["bad2"] < const["bad2"]
    md = (out / "RESULTS.md").read_text()
    assert "old table" not in md and "| StereoSGBM |" in md
    assert md.startswith("intro stays\n") and md.endswith("closing prose stays\n")
    fig = cv2.imread(str(out / "figures" / "sim_example_160x96.png"))
    assert fig is not None and fig.shape[0] > 100 and fig.std() > 10  # drawn, not blank


def test_ablation_without_training_scenes_is_a_clear_error(tmp_path):
    from rig.errors import DataError

    with pytest.raises(DataError, match="--train-data"):
        make_results.main(["--only", "ablation", "--work", str(tmp_path), "--out", str(tmp_path)])


def test_unknown_section_is_refused(tmp_path):
    with pytest.raises(SystemExit):
        make_results.main(["--only", "sim,bogus", "--work", str(tmp_path), "--out", str(tmp_path)])


def test_train_log_parser_reads_rigd_train_progress_lines():
    text = ("training small ...\n"
            "step 10/400  total 1.2000 photo 0.4000 unc -0.0500 mutual 6.0000 smooth 20.0000  "
            "0.70 samples/s  eta 30m00s\n"
            "noise line\n"
            "step 20/400  total 0.9000 photo 0.3500 unc -0.0600 mutual 3.0000 smooth 10.0000  "
            "0.72 samples/s  eta 29m00s\n")
    d = make_results.parse_train_log(text)
    assert d["step"] == [10.0, 20.0] and d["total"] == [1.2, 0.9] and d["unc"] == [-0.05, -0.06]
    assert d["samples_per_s"] == [0.70, 0.72]


def test_line_chart_draws_each_series_where_its_values_are(tmp_path):
    p = plotting.line_chart(tmp_path / "c.png", {"down": ([0, 1, 2], [2.0, 1.0, 0.0])},
                            "t", "x", "y", size=(400, 300))
    img = cv2.imread(str(p))
    colour = plotting.PALETTE[0]
    mask = (abs(img.astype(int) - colour).sum(axis=2) < 30)
    ys, xs = mask.nonzero()
    # the falling series starts at the top left and ends at the bottom right of the plot area
    left, right = ys[xs < xs.min() + 10].mean(), ys[xs > xs.max() - 10].mean()
    assert right > left + 150
    with pytest.raises(ValueError, match="data points"):
        plotting.line_chart(tmp_path / "e.png", {"nan": ([0], [float("nan")])}, "t", "x", "y")

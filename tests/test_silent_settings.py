"""Item 5 of issue 13: settings are never silently ignored — an ideal sim with a calibration and
an empty rig file are refused on one line, and a command that falls back on the built-in sim
says so."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from rig.app.config import load_rig, parse_rig
from rig.errors import ConfigError
from tests.conftest import REPO
from tests.test_careless_user import careless


def test_ideal_sim_with_a_calibration_is_refused(tmp_path):
    (tmp_path / "garbage.yaml").write_text("not a calibration\n")
    with pytest.raises(ConfigError, match=r"^calibration: the ideal sim \(sim.output: ideal\)"):
        parse_rig({"kind": "sim", "calibration": "garbage.yaml"}, base=tmp_path)
    (tmp_path / "rig.yaml").write_text("kind: sim\ncalibration: garbage.yaml\n")
    line = careless(tmp_path, "capture", "--rig", "rig.yaml", "--out", "scenes", "--scenes", "1")
    assert "sim.output: ideal" in line and "calibration:" in line and "sim.output: raw" in line


@pytest.mark.parametrize("text", ["", "\n  \n", "# only a comment\n"])
def test_empty_rig_file_is_refused(tmp_path, text):
    (tmp_path / "rig.yaml").write_text(text)
    with pytest.raises(ConfigError, match=r"is empty; copy rig/examples/"):
        load_rig(tmp_path / "rig.yaml")
    if not text:
        line = careless(tmp_path, "capture", "--rig", "rig.yaml", "--out", "s", "--scenes", "1")
        assert "rig.yaml' is empty; copy rig/examples/sim.yaml" in line


def test_calibrate_collect_without_rig_says_it_uses_the_sim(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    p = subprocess.run([sys.executable, "-m", "rig.app.cli", "calibrate", "--collect",
                        "--images", "board", "--board", "checkerboard:9x6:30", "-o", "c.yaml",
                        "--count", "1", "--max-frames", "1"],
                       cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert "no --rig given: collecting from the built-in simulated rig" in p.stderr, p.stderr
    assert "sim seed" in p.stderr and "Traceback" not in p.stderr

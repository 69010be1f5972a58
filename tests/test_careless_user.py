"""The careless user: every mistake a person makes on the command line gets exit 2, exactly one
line on stderr, no traceback, and leaves nothing behind (no file or folder that was not there,
no child process).

Each case is a real ``python -m rig.app.cli`` subprocess. A marker in its environment is looked
for in every process's environment afterwards: a child left running (a viewer server, a loader
worker) would carry it.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import uuid
from pathlib import Path

import pytest
import torch

from capture.recorder import SceneWriter
from online.checkpoint import DEFAULT_WEIGHTS
from tests.conftest import REPO, make_multiview


def _snapshot(*roots: Path) -> set[str]:
    out = set()
    for root in roots:
        for dirpath, dirnames, filenames in os.walk(root):
            for n in dirnames + filenames:
                out.add(os.path.join(dirpath, n))
    return out


def _processes_with(marker: str) -> list[int]:
    found = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            with open(f"/proc/{pid}/environ", "rb") as f:
                if marker.encode() in f.read():
                    found.append(int(pid))
        except OSError:
            continue
    return found


def careless(tmp: Path, *args: str, watch: tuple[Path, ...] = ()) -> str:
    """Run ``rigd ARGS`` in ``tmp``; assert the careless-user contract; return the stderr line."""
    marker = f"RIGD_CARELESS_{uuid.uuid4().hex}"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO), marker: "1"}
    before = _snapshot(tmp, *watch)
    p = subprocess.run([sys.executable, "-m", "rig.app.cli", *args], cwd=tmp, env=env,
                       capture_output=True, text=True, timeout=300)
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 2, (p.returncode, p.stderr)
    assert "Traceback" not in p.stderr, p.stderr
    assert len(lines) == 1, p.stderr
    assert lines[0].startswith(f"rigd {args[0]}: error: "), lines
    assert _snapshot(tmp, *watch) == before, "something was left behind"
    assert _processes_with(marker) == [], "a child process outlived the command"
    return lines[0]


@pytest.fixture(scope="module")
def scenes(tmp_path_factory) -> Path:
    """Two small recorded scenes with ground truth."""
    root = tmp_path_factory.mktemp("scenes") / "good"
    w = SceneWriter(root)
    for i in range(2):
        w.write(make_multiview(h=48, w=64, seed=i, seq=i))
    return root


@pytest.fixture(scope="module")
def foreign(tmp_path_factory, scenes) -> Path:
    """A folder of one scene whose meta.json another tool wrote."""
    root = tmp_path_factory.mktemp("foreign")
    one = root / "a"
    one.mkdir()
    src = sorted(scenes.iterdir())[0]
    for f in src.glob("*.png"):
        (one / f.name).write_bytes(f.read_bytes())
    (one / "meta.json").write_text('{"camera": "someone else", "frames": 3}')
    return root


@pytest.fixture
def views(scenes) -> tuple[str, str]:
    s = sorted(scenes.iterdir())[0]
    return str(s / "center.png"), str(s / "right.png")


# -- outputs that cannot be written: refused before the work ------------------------------------

def test_infer_out_onto_an_existing_file(tmp_path, views):
    (tmp_path / "taken").write_text("mine")
    line = careless(tmp_path, "infer", *views, "-o", "taken")
    assert "is a file, not a folder" in line


def test_infer_out_under_a_file(tmp_path, views):
    (tmp_path / "afile").write_text("x")
    line = careless(tmp_path, "infer", *views, "-o", "afile/out")
    assert "is a file, not a folder" in line


def test_eval_json_unwritable(tmp_path, scenes):
    (tmp_path / "afile").write_text("x")
    line = careless(tmp_path, "eval", "--data", str(scenes), "--method", "sgbm",
                    "--json", "afile/r.json")
    assert "--json" in line


def test_finetune_rerun_save_unwritable(tmp_path):
    (tmp_path / "afile").write_text("x")
    line = careless(tmp_path, "finetune", "--live", "--steps", "1", "--rerun", "save",
                    "afile/x.rrd")
    assert "--rerun save" in line


def test_finetune_rerun_serve_onto_a_stale_server(tmp_path):
    """A server already on the viewer port (a stale one from a killed run) is reported by pid
    and port before anything starts, never silently reused."""
    from online.rerun_server import rerun_executable

    if rerun_executable() is None:
        pytest.skip("no rerun CLI installed")
    with socket.socket() as stale:
        stale.bind(("127.0.0.1", 0))
        stale.listen()
        port = stale.getsockname()[1]
        (tmp_path / "rig.yaml").write_text(f"kind: sim\nrerun: {{port: {port}}}\n")
        line = careless(tmp_path, "finetune", "--live", "--steps", "1", "--rig", "rig.yaml",
                        "--rerun", "serve")
    assert f"port 127.0.0.1:{port} is already taken by pid {os.getpid()}" in line, line
    assert f"kill {os.getpid()}" in line


def test_finetune_checkpoint_dir_unwritable(tmp_path):
    (tmp_path / "afile").write_text("x")
    line = careless(tmp_path, "finetune", "--live", "--steps", "1", "--rerun", "none",
                    "--checkpoint-dir", "afile/ck")
    assert "--checkpoint-dir" in line


# /proc passes every permission test for root, yet nothing can be created under it: these
# ended in a RuntimeError (rerun) and a FileNotFoundError after the start-up
def test_finetune_data_rerun_save_where_no_file_can_be_created(tmp_path, scenes):
    line = careless(tmp_path, "finetune", "--data", str(scenes), "--steps", "1",
                    "--checkpoint-dir", "ck", "--rerun", "save", "/proc/x.rrd", watch=(scenes,))
    assert "--rerun save '/proc/x.rrd'" in line and "choose another path" in line


def test_finetune_data_checkpoint_dir_where_no_folder_can_be_created(tmp_path, scenes):
    line = careless(tmp_path, "finetune", "--data", str(scenes), "--steps", "1",
                    "--rerun", "none", "--checkpoint-dir", "/proc/ck", watch=(scenes,))
    assert "--checkpoint-dir '/proc/ck'" in line and "choose another path" in line


def test_calibrate_output_where_no_file_can_be_created(tmp_path):
    (tmp_path / "board").mkdir()
    line = careless(tmp_path, "calibrate", "--images", "board", "--board", "checkerboard:9x6:25",
                    "-o", "/proc/calib.yaml")
    assert "-o '/proc/calib.yaml'" in line


def test_capture_out_onto_a_file(tmp_path):
    (tmp_path / "afile").write_text("x")
    line = careless(tmp_path, "capture", "--out", "afile", "--scenes", "1")
    assert "is a file" in line


# -- inputs that are not what they should be -----------------------------------------------------

def test_missing_image_says_not_found_without_opencv_warning(tmp_path, views):
    line = careless(tmp_path, "infer", "nothere.png", views[1], "-o", "out")
    assert "'nothere.png' not found" in line  # stderr had exactly this line: no [ WARN … ]


def test_infer_on_images_too_small_for_the_hints_matcher(tmp_path):
    # a 1×1 pair made OpenCV's SGBM ask for 18446744073709547109 bytes (and a 15-px wide one
    # crashes the process): refused, with the way out
    import cv2
    import numpy as np

    cv2.imwrite(str(tmp_path / "tiny.png"), np.full((1, 1, 3), 128, np.uint8))
    line = careless(tmp_path, "infer", "tiny.png", "tiny.png", "-o", "out")
    assert "(1×1 px)" in line and "at least 17 px" in line and "--no-guide" in line


def test_foreign_meta_json_in_eval(tmp_path, foreign):
    line = careless(tmp_path, "eval", "--data", str(foreign), "--method", "sgbm", watch=(foreign,))
    assert "not a rigd scene" in line


def test_foreign_meta_json_in_finetune(tmp_path, foreign):
    line = careless(tmp_path, "finetune", "--data", str(foreign), "--steps", "1",
                    "--rerun", "none", "--checkpoint-dir", "ck", watch=(foreign,))
    assert "not a rigd scene" in line


def test_train_crop_larger_than_the_images(tmp_path, scenes):
    line = careless(tmp_path, "train", "--data", str(scenes), "--steps", "1", "--workers", "1",
                    "--out", "run", watch=(scenes,))
    assert "--crop 256 512" in line and "48×64" in line


def test_train_resume_past_steps(tmp_path, scenes):
    if not DEFAULT_WEIGHTS.is_file():
        pytest.skip("no shipped weights")
    line = careless(tmp_path, "train", "--data", str(scenes), "--crop", "32", "64", "--steps", "1",
                    "--resume", str(DEFAULT_WEIGHTS), "--out", "run")
    assert "at or past --steps 1" in line


def test_rig_file_integer_message(tmp_path):
    (tmp_path / "r.yaml").write_text("kind: sim\nbuffer_capacity: 2.5\n")
    line = careless(tmp_path, "capture", "--rig", "r.yaml", "--out", "scenes", "--scenes", "1")
    assert "buffer_capacity: expected a positive integer, got 2.5" in line


def test_rig_file_list_entry_named(tmp_path):
    (tmp_path / "r.yaml").write_text("kind: sim\nsim:\n  views: [left, center, [right]]\n")
    line = careless(tmp_path, "capture", "--rig", "r.yaml", "--out", "scenes", "--scenes", "1")
    assert "sim.views[2]: expected a string, got list" in line


# -- checkpoints ------------------------------------------------------------------------------------

class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def test_checkpoint_with_code_is_refused_not_called_truncated(tmp_path, views):
    torch.save({"x": _Evil()}, tmp_path / "evil.pt")
    line = careless(tmp_path, "infer", *views, "-o", "out", "--checkpoint", "evil.pt")
    assert "refused unsafe content" in line and "truncated" not in line


def test_truncated_checkpoint(tmp_path, views):
    if not DEFAULT_WEIGHTS.is_file():
        pytest.skip("no shipped weights")
    data = DEFAULT_WEIGHTS.read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    line = careless(tmp_path, "infer", *views, "-o", "out", "--checkpoint", "cut.pt")
    assert "truncated" in line


def test_checkpoint_that_is_a_folder(tmp_path, views):
    (tmp_path / "ck").mkdir()
    line = careless(tmp_path, "infer", *views, "-o", "out", "--checkpoint", "ck")
    assert "is a folder" in line

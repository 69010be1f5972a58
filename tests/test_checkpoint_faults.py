"""Checkpoints that are not usable: named for what they are, moved aside, never overwritten;
``rigd train --init`` starts from weights alone."""

from __future__ import annotations

import os

import pytest
import torch

from capture.recorder import SceneWriter
from online.checkpoint import (
    DEFAULT_WEIGHTS,
    RefusedCheckpoint,
    TruncatedCheckpoint,
    read_checkpoint,
    set_aside_unusable,
)
from rig.app.cli import main
from tests.conftest import make_multiview


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def test_unsafe_junk_and_truncated_are_told_apart(tmp_path):
    torch.save({"x": _Evil()}, tmp_path / "evil.pt")
    (tmp_path / "junk.pt").write_bytes(b"\x80\x04garbage" * 50)
    (tmp_path / "empty.pt").write_bytes(b"")
    with pytest.raises(RefusedCheckpoint, match="refused unsafe content"):
        read_checkpoint(tmp_path / "evil.pt")
    with pytest.raises(RefusedCheckpoint, match="not a PyTorch file"):
        read_checkpoint(tmp_path / "junk.pt")
    with pytest.raises(TruncatedCheckpoint, match="empty"):
        read_checkpoint(tmp_path / "empty.pt")


def test_a_refused_latest_is_moved_aside_not_overwritten(tmp_path):
    torch.save({"x": _Evil()}, tmp_path / "latest.pt")
    evil = (tmp_path / "latest.pt").read_bytes()
    notes = set_aside_unusable(tmp_path, ("latest.pt", "last_good.pt"), "small")
    assert len(notes) == 1 and "refused unsafe content" in notes[0] and "moved aside" in notes[0]
    assert not (tmp_path / "latest.pt").exists()
    [aside] = tmp_path.glob("latest.pt.refused-*")
    assert aside.read_bytes() == evil


def test_a_usable_latest_stays(tmp_path):
    if not DEFAULT_WEIGHTS.is_file():
        pytest.skip("no shipped weights")
    (tmp_path / "latest.pt").write_bytes(DEFAULT_WEIGHTS.read_bytes())
    assert set_aside_unusable(tmp_path, ("latest.pt",), "small") == []
    assert (tmp_path / "latest.pt").is_file()


def test_train_init_starts_from_weights_at_step_zero(tmp_path, capsys):
    if not DEFAULT_WEIGHTS.is_file():
        pytest.skip("no shipped weights")
    w = SceneWriter(tmp_path / "scenes")
    for i in range(2):
        w.write(make_multiview(h=48, w=96, seed=i, seq=i))
    rc = main(["train", "--data", str(tmp_path / "scenes"), "--init", "--steps", "1",
               "--batch", "1", "--crop", "32", "64", "--workers", "0", "--threads", "1",
               "--out", str(tmp_path / "run")])
    out = capsys.readouterr().out
    assert rc == 0 and f"initialised from the weights of {DEFAULT_WEIGHTS}" in out
    ck = read_checkpoint(tmp_path / "run" / "last.pt")
    assert ck["trainer"]["step"] == 1  # one step from 0, not the shipped weights' step

"""benchmarks.rebuild_data: the training and held-out images rebuilt byte for byte from git
mirrors (a real git repository made here stands in for a fetched one)."""

from __future__ import annotations

import hashlib
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

from benchmarks import rebuild_data as rd

pytestmark = pytest.mark.skipif(shutil.which("git") is None, reason="needs git")

#: Middlebury 2005 / 2006 scenes (reserved for independent evaluation) and the held-out
#: scenes that public repositories also carry: no list may name them
FORBIDDEN = ("art", "books", "dolls", "laundry", "moebius", "reindeer", "raindeer", "aloe",
             "baby", "bowling", "cloth", "flowerpots", "lampshade", "midd", "monopoly", "plastic",
             "rocks", "wood", "teddy", "cones", "tsukuba", "venus", "sawtooth", "barn", "bull",
             "poster", "map", "motorcycle", "motorcyclee", "artl")


def _git(repo: Path, *args: str) -> str:
    return subprocess.run(["git", "-C", str(repo), *args], check=True, capture_output=True,
                          text=True).stdout.strip()


def _png(img: np.ndarray) -> bytes:
    return cv2.imencode(".png", img)[1].tobytes()


@pytest.fixture()
def mirror(tmp_path: Path) -> tuple[Path, str, dict[str, bytes]]:
    """A mirror folder with one repository, ``owner/pairs``, at one commit: a textured pair
    shifted by 5 px, the same pair shifted by 3 rows, and a Git LFS pointer."""
    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur((rng.random((120, 200)) * 255).astype(np.uint8), (3, 3), 0)
    files = {"a/left.png": _png(tex[:, 5:]), "a/right.png": _png(tex[:, :-5]),
             "b/left.png": _png(tex[3:, 5:]), "b/right.png": _png(tex[:-3, :-5]),
             "lfs/left.png": b"version https://git-lfs.github.com/spec/v1\noid sha256:0\n"}
    repo = tmp_path / "mirrors" / "owner+pairs" / "repo"
    for rel, data in files.items():
        (repo / rel).parent.mkdir(parents=True, exist_ok=True)
        (repo / rel).write_bytes(data)
    _git(repo, "init", "-q")
    _git(repo, "add", ".")
    _git(repo, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "data")
    return tmp_path / "mirrors", _git(repo, "rev-parse", "HEAD"), files


def test_git_bytes_are_the_committed_bytes_and_bad_input_is_named(mirror) -> None:
    mirrors, commit, files = mirror
    git = rd.mirror_dir(mirrors, "owner/pairs")
    assert rd.git_bytes(git, commit, "a/left.png") == files["a/left.png"]
    with pytest.raises(rd.RebuildError, match="LFS pointer"):
        rd.git_bytes(git, commit, "lfs/left.png")
    with pytest.raises(rd.RebuildError, match="is not there"):
        rd.git_bytes(git, commit, "a/missing.png")
    with pytest.raises(rd.RebuildError, match="fetch github:owner/other"):
        rd.mirror_dir(mirrors, "owner/other")


def test_rectification_check_tells_a_rectified_pair_from_a_row_shifted_one(mirror) -> None:
    mirrors, commit, _ = mirror
    git = rd.mirror_dir(mirrors, "owner/pairs")
    n, dy = rd.rectification_check(*(rd.decode(rd.git_bytes(git, commit, f"a/{s}.png"))
                                     for s in ("left", "right")))
    assert n >= 50 and dy <= 0.5
    n, dy = rd.rectification_check(*(rd.decode(rd.git_bytes(git, commit, f"b/{s}.png"))
                                     for s in ("left", "right")))
    assert n >= 50 and 2.5 <= dy <= 3.5


def test_shift_views_adds_k_to_every_disparity() -> None:
    rng = np.random.default_rng(1)
    tex = rng.integers(0, 255, (8, 300), dtype=np.uint8)
    d, k = -4, 6  # a negative disparity (a light field's far side) made positive
    # center(x) = tex(x + 20); right(x) = center(x + d); left(x) = center(x - d)
    views = {"center": tex[:, 20:220], "right": tex[:, 20 + d:220 + d],
             "left": tex[:, 20 - d:220 - d]}
    out = rd.shift_views(views, k)
    w = out["center"].shape[1]
    assert w == 200 - 2 * k and {v.shape for v in out.values()} == {(8, w)}
    dd = d + k
    assert np.array_equal(out["center"][:, dd:], out["right"][:, : w - dd])
    assert np.array_equal(out["center"][:, : w - dd], out["left"][:, dd:])
    assert rd.shift_views(views, 0)["center"] is views["center"]


def test_rebuild_writes_original_bytes_with_a_manifest_and_checksums(mirror, tmp_path,
                                                                      monkeypatch) -> None:
    mirrors, commit, files = mirror
    monkeypatch.setattr(rd, "EVAL_FILES", (rd.EvalFile("set/x/im0.png", "owner/pairs", commit,
                                                       "a/left.png"),))
    monkeypatch.setattr(rd, "CHECKSUMS", tmp_path / "no-lists")  # nothing to check against
    out = tmp_path / "data"
    assert rd.main(["--mirrors", str(mirrors), "--out", str(out), "--part", "eval"]) == 0
    written = out / "eval" / "set" / "x" / "im0.png"
    assert written.read_bytes() == files["a/left.png"]
    sums = (out / "eval" / "sha256sums.txt").read_text().split()
    assert sums == [hashlib.sha256(files["a/left.png"]).hexdigest(), "set/x/im0.png"]
    assert f"owner/pairs @ {commit} : a/left.png" in (out / "eval" / "MANIFEST.md").read_text()
    # a second run leaves the file alone (no rewrite, no temporary left over)
    mtime = written.stat().st_mtime_ns
    assert rd.main(["--mirrors", str(mirrors), "--out", str(out), "--part", "eval"]) == 0
    assert written.stat().st_mtime_ns == mtime
    assert not list(out.rglob("*.tmp*"))


def test_a_missing_mirror_is_one_line_that_says_what_to_fetch(tmp_path, capsys) -> None:
    assert rd.main(["--mirrors", str(tmp_path), "--out", str(tmp_path / "o"), "--part",
                    "eval"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "fetch github:" in err


def test_no_list_names_a_reserved_or_held_out_scene() -> None:
    paths = [p for s in rd.SOURCES for pair in s.pairs for p in (pair.left, pair.right)]
    paths += [lf.folder for lf in rd.HCI_ROWS]
    stems = {Path(p).stem.lower().removesuffix("_left").removesuffix("_right") for p in paths}
    stems |= {Path(p).parent.name.lower() for p in paths}
    for name in FORBIDDEN:
        assert not [s for s in stems if s == name or s.rstrip("0123456789") == name], name
    # the held-out sets come only from the eval list, and no training pair is one of them
    train = {(s.repo, pair.left) for s in rd.SOURCES for pair in s.pairs}
    assert not train & {(f.repo, f.path) for f in rd.EVAL_FILES}


def test_a_rebuilt_file_that_differs_from_the_committed_list_stops_the_rebuild(mirror, tmp_path,
                                                                               monkeypatch) -> None:
    mirrors, commit, files = mirror
    monkeypatch.setattr(rd, "EVAL_FILES", (rd.EvalFile("set/im0.png", "owner/pairs", commit,
                                                       "a/left.png"),))
    monkeypatch.setattr(rd, "CHECKSUMS", tmp_path / "lists")
    out = ["--mirrors", str(mirrors), "--out", str(tmp_path / "data"), "--part", "eval"]
    assert rd.main([*out, "--write-checksums"]) == 0
    assert rd.main(out) == 0  # the same bytes again: checked, fine
    # the list says other bytes (another commit, a corrupted mirror): named, non-zero
    listed = tmp_path / "lists" / "eval.txt"
    listed.write_text(listed.read_text().replace(listed.read_text()[:8], "00000000"))
    with pytest.raises(rd.RebuildError, match="eval/set/im0.png differs"):
        rd.check_sums("eval", {"set/im0.png": hashlib.sha256(files["a/left.png"]).hexdigest()},
                      tmp_path / "lists")
    assert rd.main(out) == 2
    with pytest.raises(rd.RebuildError, match="is missing"):
        rd.check_sums("eval", {}, tmp_path / "lists")


def test_ppm_bytes_decode_to_the_same_pixels() -> None:
    img = np.random.default_rng(2).integers(0, 255, (7, 11, 3), dtype=np.uint8)
    data = rd.ppm_bytes(img)
    assert data.startswith(b"P6\n11 7\n255\n")
    assert np.array_equal(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), img)


def test_a_light_field_row_becomes_a_three_view_set_with_positive_disparities(tmp_path,
                                                                                monkeypatch) -> None:
    # views 0 / 4 / 8 of row 0: a texture seen 3 px further left from each step to the right
    # (center→right disparity −3, which a matcher with d ≥ 0 cannot answer); k = 5 makes it +2
    from capture.datasets import load_pair

    rng = np.random.default_rng(3)
    tex = (rng.random((40, 140, 3)) * 255).astype(np.uint8)
    repo = tmp_path / "mirrors" / "lf+scene" / "repo"
    (repo / "s").mkdir(parents=True)
    for cam, x0 in ((0, 6), (4, 3), (8, 0)):  # left / center / right
        (repo / "s" / f"input_Cam{cam:03d}.png").write_bytes(_png(tex[:, x0:x0 + 120]))
    _git(repo, "init", "-q")
    _git(repo, "add", ".")
    _git(repo, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "lf")
    commit = _git(repo, "rev-parse", "HEAD")
    monkeypatch.setattr(rd, "EPINET", "lf/scene")
    monkeypatch.setattr(rd, "HCI_ROWS", (rd.LightFieldRow("scene", "s", commit, 0, 5),))
    monkeypatch.setattr(rd, "CHECKSUMS", tmp_path / "no-lists")
    out = tmp_path / "data"
    stale = out / "train_multi" / "hci4d" / "scene_row0" / "center.png"  # an older build's
    stale.parent.mkdir(parents=True)
    stale.write_bytes(_png(tex))
    assert rd.main(["--mirrors", str(tmp_path / "mirrors"), "--out", str(out), "--part",
                    "train_multi"]) == 0
    assert not stale.exists()
    mv = load_pair(stale.parent)
    c, r, le = (mv.images[v] for v in ("center", "right", "left"))
    assert c.shape[1] == 120 - 2 * 5
    d = 2  # −3 + 5: right(x − d) = center(x), left(x + d) = center(x)
    assert np.array_equal(c[:, d:], r[:, :-d]) and np.array_equal(c[:, :-d], le[:, d:])

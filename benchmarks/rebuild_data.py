"""Rebuild the data that the default weights' runs read, and the held-out sets, from git mirrors.

Every image the default weights trained on, and every held-out set outside the shared data,
comes from a public GitHub repository at a fixed commit (online/weights/README.md). The machine
that holds them is lost now and then; this rebuilds them byte for byte from local git mirrors
(``git --git-dir MIRROR show COMMIT:PATH``; a mirror is any clone or bare copy of the repository
that holds the commit), so a new machine is one command away from a run or a score:

    python -m benchmarks.rebuild_data --mirrors /work/.mirror --out /root/rigd_data

Layout under ``--out`` (what ``train_default --real-dir`` and ``$RIGD_EVAL_DATA`` read):
``train_real/<source>/<pair>/{left,right}.<ext>`` (original bytes), ``train_multi/hci4d/
<scene>_row<r>/{left,center,right}.ppm`` (three views of a light-field row, shifted by whole
pixels so every disparity is positive: new files, binary PPM so that their bytes do not depend
on a PNG encoder's version), ``eval/...`` (original bytes, the layout of
capture.datasets). Each part gets ``MANIFEST.md`` (source, commit, path of every file) and
``sha256sums.txt``, checked against the list committed in ``benchmarks/data_sha256/<part>.txt``
(the rebuild of 2026-12-22): a file that differs, is missing or is new stops the rebuild with
its name (``--write-checksums`` records a deliberate change of a list). The Middlebury 2005 / 2006 scenes are in no list (reserved for independent
evaluation), nor is any copy of a held-out frame.

A mirror folder is found as ``<mirrors>/<owner>+<name>/repo`` (or ``.../repo/.git``), the
layout of the tool library's ``fetch``.
"""

from __future__ import annotations

import argparse
import hashlib
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from rig.atomic import atomic_write

CHECKSUMS = Path(__file__).resolve().parent / "data_sha256"


class RebuildError(RuntimeError):
    """A mirror, commit or file that a rebuild needs is missing."""


@dataclass(frozen=True)
class Pair:
    """One rectified pair: ``left`` / ``right`` are paths inside the repository at the commit."""

    name: str
    left: str
    right: str


@dataclass(frozen=True)
class Source:
    """The pairs that one repository at one commit gives (``train_real/<folder>/``)."""

    folder: str
    repo: str
    commit: str
    what: str
    pairs: tuple[Pair, ...]


@dataclass(frozen=True)
class LightFieldRow:
    """Views 0, 4 and 8 of row ``row`` of an HCI 4D light-field scene (9×9 views, row-major
    ``input_CamNNN.png``), shifted by ``shift`` px so that every center→right disparity is
    positive (left' = left[:, :W-2k], center' = center[:, k:W-k], right' = right[:, 2k:])."""

    scene: str
    folder: str  # the scene's folder in the repository
    commit: str
    row: int
    shift: int


@dataclass(frozen=True)
class EvalFile:
    """One held-out file: ``dest`` under ``eval/``, ``path`` in the repository."""

    dest: str
    repo: str
    commit: str
    path: str


ETH3D = "files/stereo-datasets/ETH3D/two_view_training"
MIDDEVAL3 = "files/stereo-datasets/MiddleburyV3/trainingQ"
CCJ = ("ccj5351/ccj5351.github.io", "34f515936a401a585a307494e9237cf1a3aa6fd5")
#: MiddEval3 trainingQ scenes read in training. Not ArtL (Middlebury 2005), Teddy (2003, a
#: shared held-out triplet), Motorcycle / MotorcycleE (the Middlebury 2014 held-out scene).
MIDDEVAL3_TRAIN = ("Adirondack", "Jadeplant", "Piano", "PianoL", "Pipes", "Playroom", "Playtable",
                   "PlaytableP", "Recycle", "Shelves", "Vintage")
ETH3D_SCENES = ("delivery_area_1l", "delivery_area_1s", "delivery_area_2l", "delivery_area_2s",
                "delivery_area_3l", "delivery_area_3s", "electro_1l", "electro_1s", "electro_2l",
                "electro_2s", "electro_3l", "electro_3s", "facade_1s", "forest_1s", "forest_2s",
                "playground_1l", "playground_1s", "playground_2l", "playground_2s",
                "playground_3l", "playground_3s", "terrace_1s", "terrace_2s", "terrains_1l",
                "terrains_1s", "terrains_2l", "terrains_2s")
KARLSRUHE = "2010_03_09_drive_0023/2010_03_09_drive_0023_Images"


def _pairs(names, left, right) -> tuple[Pair, ...]:
    return tuple(Pair(n, left.format(n=n), right.format(n=n)) for n in names)


SOURCES: tuple[Source, ...] = (
    Source("eth3d", *CCJ, "ETH3D two-view training scenes (all 27; grey)",
           _pairs(ETH3D_SCENES, ETH3D + "/image_0/{n}.png", ETH3D + "/image_1/{n}.png")),
    Source("middeval3", *CCJ, "Middlebury 2014 MiddEval3 trainingQ (11 of 15)",
           _pairs(MIDDEVAL3_TRAIN, MIDDEVAL3 + "/image_0/{n}.png", MIDDEVAL3 + "/image_1/{n}.png")),
    Source("karlsruhe", "alexarmbr/Cuda-SGBM", "909212f7481144c88d1e5d82ec2e748c4626eed9",
           "Karlsruhe sequence 2010_03_09_drive_0023, every 5th of 112 frames (grey, 1344×372)",
           _pairs([f"{i:06d}" for i in range(0, 112, 5)], KARLSRUHE + "/I1_{n}.png",
                  KARLSRUHE + "/I2_{n}.png")),
    Source("backpack", "alexarmbr/Cuda-SGBM", "909212f7481144c88d1e5d82ec2e748c4626eed9",
           "Middlebury 2014 Backpack (700×480)", (Pair("backpack", "im0.png", "im1.png"),)),
    Source("cnnf", "feihuzhang/CNNF", "7ff692aed4c5e83aaa7c54ee534c9a33e710cbc4",
           "a KITTI pair (frame unknown); not data/left.png (KITTI 2012 training 000000, held out)",
           (Pair("L1", "data/L1.png", "data/R1.png"),)),
    Source("stereo_rcnn", "HKUST-Aerial-Robotics/Stereo-RCNN",
           "63c6ab98b7a5e36c7bcfdec4529804fc940ee900", "a KITTI pair (the Stereo R-CNN demo)",
           (Pair("demo", "demo/left.png", "demo/right.png"),)),
    Source("aanet", "haofeixu/aanet", "8d0d747e69bbdba43e2578b60ad7df63ba7fdac2",
           "KITTI 2015 frame 000151_10", (Pair("000151_10", "demo/left/000151_10.png",
                                               "demo/right/000151_10.png"),)),
    Source("foundationstereo", "NVlabs/FoundationStereo", "6e8806816b533e4d13ddbb95ffa907b797060a62",
           "an indoor pair (960×540; non-commercial)", (Pair("assets", "assets/left.png",
                                                           "assets/right.png"),)),
    Source("crestereo", "megvii-research/CREStereo", "ad3a1613bdedd88b93247e5f002cb7c80799762d",
           "an outdoor fence (1280×720)", (Pair("test", "img/test/left.png", "img/test/right.png"),)),
    Source("middlebury2014_more", "Jie-He/MStereoNet-Final", "f0fc56fd515b369470310ce95071726b417112fa",
           "Middlebury 2014 cable, mask, shopvac, sword2 (scenes not in MiddEval3)",
           _pairs(("cable", "mask", "shopvac", "sword2"), "stereo_images/left/{n}.png",
                  "stereo_images/right/{n}.png")),
    Source("karlsruhe_urban", "utiasASRL/libelas", "0e4efd3a",
           "Karlsruhe urban1–4 (grey); not aloe / cones / raindeer (Middlebury 2003–2006)",
           _pairs(("urban1", "urban2", "urban3", "urban4"), "img/{n}_left.pgm", "img/{n}_right.pgm")),
    Source("sidmini", "ibaiGorordo/SIDMini-Stereo-Dataset-Autonomous-Driving", "44a23cc2",
           "a ZED car pair (Campus_CCW_Clear_Day_002)",
           (Pair("Campus_CCW_Clear_Day_002", "Campus_CCW_Clear_Day_002/left.png",
                 "Campus_CCW_Clear_Day_002/right.png"),)),
)
RCCUBE = ("l-lattermann/Stereo-Dataset", "29f66e7a")
EPINET = "chshin10/epinet"
HCI_ROWS: tuple[LightFieldRow, ...] = (
    # k = ceil(-4 × the scene's lowest ground-truth disparity) + 1 where the repository has
    # it (antinous: −3.13 → 14; backgammon: −1.55 → 8); cotton and dino have none here, so
    # theirs come from SGBM's 1st percentile. (Until 2026-12-22 antinous had k = 0, which left
    # most of it at −10 px: a set the trainer could not use.)
    *(LightFieldRow("antinous", "hci_dataset/additional/antinous", "b60cf8ed", r, 14)
      for r in (0, 2, 4, 6, 8)),
    *(LightFieldRow("backgammon", "hci_dataset/stratified/backgammon", "15e0f934", r, 8)
      for r in (0, 2, 4, 6, 8)),
    # cotton and dino hold views 0/4/8 of rows 0, 4 and 8 only at this commit
    *(LightFieldRow("cotton", "hci_dataset/training/cotton", "b60cf8ed", r, 3) for r in (0, 4, 8)),
    *(LightFieldRow("dino", "hci_dataset/training/dino", "b60cf8ed", r, 6) for r in (0, 4, 8)),
)
STTR = ("mli0603/stereo-transformer", "44703b01d59c8accff1d396ec842c3d1b9a8fb9a")
MSTEREO = ("Jie-He/MStereoNet-Final", "f0fc56fd515b369470310ce95071726b417112fa")
ROB501 = ("eric-lefort/ROB501-computer-vision", "84887b5fb2fcac3fd187cfb8e794ac708af4edab")
EVAL_FILES: tuple[EvalFile, ...] = (
    *(EvalFile(f"kitti2015/training/{d}/000046_10.png", *STTR,
               f"sample_data/KITTI_2015/training/{d}/000046_10.png")
      for d in ("image_2", "image_3", "disp_occ_0")),
    *(EvalFile(f"middlebury2014/Motorcycle/{f}", *STTR,
               f"sample_data/MIDDLEBURY_2014/trainingQ/Motorcycle/{f}")
      for f in ("im0.png", "im1.png", "disp0GT.pfm", "mask0nocc.png")),
    *(EvalFile(f"kitti2012/training/{d}/{i:06d}_10.png", *MSTEREO,
               f"sample_datasets/KITTI_2012/training/{d}/{i:06d}_10.png")
      for d in ("colored_0", "colored_1", "disp_occ") for i in range(3)),
    *(EvalFile(f"kitti2012/training/{d}/000070_10.png", *ROB501,
               f"3-stereo-vision-depth/images/kitti/{d}/000070_10.png")
      for d in ("colored_0", "colored_1", "disp_occ")),
)


def mirror_dir(mirrors: Path, repo: str) -> Path:
    """The git directory of ``repo`` ("owner/name") under ``mirrors``."""
    base = mirrors / repo.replace("/", "+")
    for cand in (base / "repo" / ".git", base / "repo", base):
        if (cand / "HEAD").is_file() and (cand / "objects").is_dir():
            return cand
    raise RebuildError(f"no git mirror of {repo} under {base}: fetch github:{repo} first "
                       f"(or pass --mirrors where its clones are)")


def git_bytes(gitdir: Path, commit: str, path: str) -> bytes:
    """The bytes of ``path`` at ``commit`` in ``gitdir``."""
    r = subprocess.run(["git", "--git-dir", str(gitdir), "show", f"{commit}:{path}"],
                       capture_output=True)
    if r.returncode:
        raise RebuildError(f"{gitdir}: {commit}:{path} is not there "
                           f"({r.stderr.decode().strip()[:120]}); is the mirror up to date?")
    if r.stdout.startswith(b"version https://git-lfs"):
        raise RebuildError(f"{gitdir}: {commit}:{path} is a Git LFS pointer, not the image")
    return r.stdout


def git_ls(gitdir: Path, commit: str, folder: str) -> list[str]:
    """Every file path under ``folder`` at ``commit``."""
    r = subprocess.run(["git", "--git-dir", str(gitdir), "ls-tree", "-r", "--name-only", commit,
                        folder.rstrip("/") + "/"], capture_output=True, text=True, check=True)
    return r.stdout.split()


def decode(data: bytes, flags: int = cv2.IMREAD_COLOR) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if img is None:
        raise RebuildError("an image in the list does not decode")
    return img


def rectification_check(left: np.ndarray, right: np.ndarray) -> tuple[int, float]:
    """(SIFT matches kept by Lowe's ratio test, their median |Δy| in px) of a pair: a
    rectified pair has its matches on the same rows."""
    sift = cv2.SIFT_create(nfeatures=4000)
    gl, gr = (cv2.cvtColor(im, cv2.COLOR_BGR2GRAY) if im.ndim == 3 else im for im in (left, right))
    kl, dl = sift.detectAndCompute(gl, None)
    kr, dr = sift.detectAndCompute(gr, None)
    if dl is None or dr is None or len(kl) < 2 or len(kr) < 2:
        return 0, float("inf")
    good = [m for m, n in (p for p in cv2.BFMatcher().knnMatch(dl, dr, k=2) if len(p) == 2)
            if m.distance < 0.75 * n.distance]
    if not good:
        return 0, float("inf")
    dy = [abs(kl[m.queryIdx].pt[1] - kr[m.trainIdx].pt[1]) for m in good]
    return len(good), float(np.median(dy))


def rccube_pairs(gitdir: Path, commit: str, min_matches: int = 50) -> tuple[Pair, ...]:
    """The RC-Cube scenes (``dataset/<s>/<s>_{left,right}_img.png``) that pass
    :func:`rectification_check` (≥ ``min_matches``, median |dy| ≤ 0.5 px)."""
    out = []
    for p in git_ls(gitdir, commit, "dataset"):
        if not p.endswith("_left_img.png"):
            continue
        right = p.replace("_left_img.png", "_right_img.png")
        n, dy = rectification_check(decode(git_bytes(gitdir, commit, p)),
                                    decode(git_bytes(gitdir, commit, right)))
        if n >= min_matches and dy <= 0.5:
            out.append(Pair(p.split("/")[-2], p, right))
    return tuple(out)


def shift_views(views: dict[str, np.ndarray], k: int) -> dict[str, np.ndarray]:
    """Adds ``k`` px to every disparity of a collinear left/center/right set by cropping
    (see :class:`LightFieldRow`): W → W − 2k."""
    if k == 0:
        return dict(views)
    w = views["center"].shape[1]
    return {"left": views["left"][:, : w - 2 * k], "center": views["center"][:, k: w - k],
            "right": views["right"][:, 2 * k:]}


def ppm_bytes(bgr: np.ndarray) -> bytes:
    """A (H, W, 3) uint8 BGR image (OpenCV's order) as binary PPM (P6, RGB): the same bytes
    for the same pixels on every machine."""
    h, w = bgr.shape[:2]
    return f"P6\n{w} {h}\n255\n".encode() + np.ascontiguousarray(bgr[..., ::-1]).tobytes()


def _write(path: Path, data: bytes) -> str:
    """Writes ``data`` to ``path`` atomically (unless it is there already); its sha256."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if not (path.is_file() and path.read_bytes() == data):
        atomic_write(path, data)
    return hashlib.sha256(data).hexdigest()


def _sums_text(sums: dict[str, str]) -> str:
    return "".join(f"{h}  {p}\n" for p, h in sorted(sums.items()))


def check_sums(part: str, sums: dict[str, str], checksums: Path | None = None) -> None:
    """Raises :class:`RebuildError` naming the first file of ``part`` whose sha256 differs from
    the committed list (``checksums``/<part>.txt; none there: nothing to check)."""
    listed = (checksums or CHECKSUMS) / f"{part}.txt"
    if not listed.is_file():
        return
    want = dict(reversed(line.split(None, 1)) for line in listed.read_text().splitlines() if line)
    for rel in sorted(set(want) | set(sums)):
        if want.get(rel) != sums.get(rel):
            what = ("is missing" if rel not in sums else "is not in the list" if rel not in want
                    else "differs from the listed bytes")
            raise RebuildError(f"{part}/{rel} {what} ({listed}); check the mirror's commit, or "
                               f"record a deliberate change with --write-checksums")


def _finish(root: Path, title: str, lines: list[str], sums: dict[str, str]) -> None:
    text = "\n".join([f"# {title}", "", "Written by `python -m benchmarks.rebuild_data`; "
                      "never in the rigd repository.", "", *lines, ""])
    _write(root / "MANIFEST.md", text.encode())
    _write(root / "sha256sums.txt", _sums_text(sums).encode())


def rebuild_pairs(mirrors: Path, out: Path) -> tuple[int, dict[str, str]]:
    """``out/train_real``: every :data:`SOURCES` pair and the RC-Cube scenes; (the pair count,
    each file's sha256 by its path under the part)."""
    root = out / "train_real"
    sums: dict[str, str] = {}
    lines = ["| folder | what | repository @ commit | pairs |", "| --- | --- | --- | --- |"]
    rc_git = mirror_dir(mirrors, RCCUBE[0])
    sources = [*SOURCES, Source("rccube", *RCCUBE, "RC-Cube tabletop scenes passing the "
                                "rectification check", rccube_pairs(rc_git, RCCUBE[1]))]
    for src in sources:
        git = mirror_dir(mirrors, src.repo)
        for pair in src.pairs:
            for side, path in (("left", pair.left), ("right", pair.right)):
                rel = f"{src.folder}/{pair.name}/{side}{Path(path).suffix}"
                sums[rel] = _write(root / rel, git_bytes(git, src.commit, path))
        names = ", ".join(f"{p.name} ({p.left}, {p.right})" for p in src.pairs)
        lines.append(f"| {src.folder} | {src.what} | {src.repo} @ {src.commit} | "
                     f"{len(src.pairs)}: {names} |")
    _finish(root, "Real rectified pairs (self-supervised training)", lines, sums)
    return sum(len(s.pairs) for s in sources), sums


def rebuild_multi(mirrors: Path, out: Path) -> tuple[int, dict[str, str]]:
    """``out/train_multi/hci4d``: the :data:`HCI_ROWS` three-view sets; (their count, the
    sha256s)."""
    root = out / "train_multi"
    git = mirror_dir(mirrors, EPINET)
    sums: dict[str, str] = {}
    lines = [f"HCI 4D light-field scenes from {EPINET} (CC BY-NC-SA 4.0); views 0/4/8 of a row "
             f"as left/center/right, shifted by k px (center→right disparity + k).", "",
             "| set | folder @ commit | cameras | k |", "| --- | --- | --- | --- |"]
    for lf in HCI_ROWS:
        cams = [lf.row * 9 + c for c in (0, 4, 8)]
        views = {v: decode(git_bytes(git, lf.commit, f"{lf.folder}/input_Cam{c:03d}.png"))
                 for v, c in zip(("left", "center", "right"), cams, strict=True)}
        name = f"hci4d/{lf.scene}_row{lf.row}"
        for v, img in shift_views(views, lf.shift).items():
            sums[f"{name}/{v}.ppm"] = _write(root / name / f"{v}.ppm", ppm_bytes(img))
            for old in (root / name).glob(f"{v}.*"):
                if old.suffix != ".ppm":  # an older build's file would be read first (.png)
                    old.unlink()
        lines.append(f"| {name} | {lf.folder} @ {lf.commit} | {cams} | {lf.shift} |")
    _finish(root, "Collinear three-view sets (self-supervised training)", lines, sums)
    return len(HCI_ROWS), sums


def rebuild_eval(mirrors: Path, out: Path) -> tuple[int, dict[str, str]]:
    """``out/eval``: the held-out frames of :data:`EVAL_FILES`, original bytes; (their count,
    the sha256s)."""
    root = out / "eval"
    sums: dict[str, str] = {}
    lines = ["| file | repository @ commit : path |", "| --- | --- |"]
    for f in EVAL_FILES:
        sums[f.dest] = _write(root / f.dest, git_bytes(mirror_dir(mirrors, f.repo), f.commit, f.path))
        lines.append(f"| {f.dest} | {f.repo} @ {f.commit} : {f.path} |")
    _finish(root, "Held-out sets (RIGD_EVAL_DATA; evaluation only, no training run reads them)",
            lines, sums)
    return len(EVAL_FILES), sums


PARTS = {"train_real": rebuild_pairs, "train_multi": rebuild_multi, "eval": rebuild_eval}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mirrors", type=Path, default=Path("/work/.mirror"),
                    help="folder of git mirrors, <owner>+<name>/repo each")
    ap.add_argument("--out", type=Path, default=Path("/root/rigd_data"))
    ap.add_argument("--part", choices=sorted(PARTS), action="append",
                    help="rebuild only this part (repeatable; default: all three)")
    ap.add_argument("--write-checksums", action="store_true",
                    help=f"write each part's sha256 list to {CHECKSUMS} instead of checking it")
    args = ap.parse_args(argv)
    try:
        for part in args.part or list(PARTS):
            n, sums = PARTS[part](args.mirrors, args.out)
            if args.write_checksums:
                CHECKSUMS.mkdir(exist_ok=True)
                (CHECKSUMS / f"{part}.txt").write_text(_sums_text(sums))
            else:
                check_sums(part, sums)
            print(f"{part}: {n} written under {args.out / part}, checksums "
                  f"{'written' if args.write_checksums else 'checked'}", flush=True)
    except RebuildError as e:
        print(f"rebuild_data: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

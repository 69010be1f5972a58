"""`rigd calibrate`: calibrate a rig from board images and write its calibration file.

Images are laid out as ``DIR/<view>/<frame>.<png|jpg>``, the same frame names in every view
folder (a frame name = one moment for a multi-eye rig, one board placement swept by every stop for
a moving-eye rig). Without ``--rig`` the views are the folders, ordered left to right by their
names (left2, left, center, right, right2, then top, bottom, then any other names sorted); the reference is
``center``, else the middle folder of an odd count, else the leftmost (a plain stereo pair is
referenced to ``left``). ``--collect`` first captures board views live from the rig into DIR.
"""

from __future__ import annotations

import argparse
import logging
import re
import sys
from pathlib import Path

import cv2

from rig.app.commands.args import add_rig_arg
from rig.errors import ConfigError, DataError

log = logging.getLogger("rigd.app.commands.calibrate")

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def add_parser(sub) -> None:
    p = sub.add_parser(
        "calibrate",
        help="calibrate the rig from board images (DIR/<view>/<frame>.png) and write CALIB.yaml",
        description=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_rig_arg(p, "rig YAML file: its views, kind, working size and crop margin "
                "(default: views from the image folders, multi-eye)")
    p.add_argument("--images", required=True, metavar="DIR",
                   help="board images DIR/<view>/<frame>.png (--collect writes them here)")
    p.add_argument("--board", required=True, metavar="SPEC",
                   help="checkerboard:COLSxROWS[:SQUARE_MM] (inner corners) or "
                   "charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT (squares)")
    p.add_argument("-o", "--output", required=True, metavar="CALIB.yaml",
                   help="calibration file to write (report and preview PNG go beside it)")
    p.add_argument("--size", metavar="WxH", help="rectified working size (default: the rig "
                   "file's rectify size, else the raw image size)")
    p.add_argument("--margin", type=float, help="crop margin fraction per side (default: the "
                   "rig file's rectify.crop_margin, else 0)")
    p.add_argument("--moving-eye", action="store_true",
                   help="the folders are rail stops of one camera (implied by a moving-eye --rig)")
    p.add_argument("--fix-k3", action="store_true", help="hold the k3 distortion term at 0")
    p.add_argument("--min-views", type=int, default=None,
                   help="board views needed per camera (default 4)")
    p.add_argument("--collect", action="store_true",
                   help="first capture board views live from the rig into --images")
    p.add_argument("--count", type=int, default=20, help="--collect: views to accept (default 20)")
    p.add_argument("--max-frames", type=int, default=500,
                   help="--collect: give up after this many captures (default 500)")
    p.set_defaults(func=run)


def parse_size(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"\s*(\d+)\s*[xX×]\s*(\d+)\s*", text or "")
    if not m or int(m.group(1)) < 16 or int(m.group(2)) < 16:
        raise ConfigError(f"--size {text!r}: expected WIDTHxHEIGHT in px (each ≥ 16), e.g. 640x360")
    return int(m.group(1)), int(m.group(2))


def list_image_folders(root: str | Path) -> dict[str, dict[str, Path]]:
    """view → frame name (file stem) → image path, for ``root/<view>/<frame>.<png|jpg>``."""
    base = Path(root)
    if not base.is_dir():
        raise DataError(f"--images {str(base)!r}: folder not found; expected DIR/<view>/<frame>.png")
    out: dict[str, dict[str, Path]] = {}
    for sub in sorted(p for p in base.iterdir() if p.is_dir() and not p.name.startswith(".")):
        frames = {f.stem: f for f in sorted(sub.iterdir())
                  if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES}
        if frames:
            out[sub.name] = frames
    if len(out) < 2:
        raise DataError(
            f"--images {str(base)!r}: found {len(out)} view folder(s) with images "
            f"({', '.join(out) or 'none'}), need at least two; lay images out as "
            f"DIR/<view>/<frame>.png, e.g. DIR/left/000.png and DIR/right/000.png"
        )
    names = [set(f) for f in out.values()]
    common = set.intersection(*names)
    if not common:
        raise DataError(f"--images {str(base)!r}: no frame name appears in every view folder; "
                        f"name the images of one moment alike in each folder (000.png, …)")
    for v, f in out.items():
        extra = sorted(set(f) - common)
        if extra:
            log.warning("view %r: frames %s have no partner in every view (used for intrinsics "
                        "only)", v, extra[:5])
    return out


def _reader(path: Path, gray: bool = True):
    def load():
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR)
        if img is None:
            raise DataError(f"image {str(path)!r}: cannot be read (corrupt or not an image); "
                            f"delete or replace it")
        return img if gray else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return load


def _rig_views(cfg) -> list[str] | None:
    if cfg.kind == "sim":
        return list(cfg.sim.views)
    if cfg.kind == "multi-eye":
        return list(cfg.cameras)
    return None  # moving-eye: the stops are named by the capture sequence


def run(args: argparse.Namespace) -> int:
    from calibration.board import parse_board
    from calibration.calibfile import save_calibration
    from calibration.pipeline import calibrate_rig, detect_views
    from calibration.rectify import Rectifier
    from calibration.report import build_report, format_report, preview_image, save_report
    from rig.app.config import load_rig, log_sim_seed
    from rig.paths import check_output_dir, check_output_file
    from rig.views import rig_order

    board = parse_board(args.board)
    cfg = load_rig(args.rig) if args.rig else None
    # the outputs, before minutes of collection and detection (the report and the preview
    # go beside the calibration file)
    check_output_file(args.output, "-o")
    if args.collect:
        check_output_dir(args.images, "--images")
    if args.collect:
        from calibration.collect import collect

        if cfg is None:  # live capture needs a rig: the built-in sim (raw cameras, board shown)
            log.info("no --rig given: collecting from the built-in simulated rig (its raw "
                     "cameras showing the board); pass --rig FILE for your cameras")
            cfg = load_rig(None)
        if cfg.kind == "sim":
            log_sim_seed(cfg)
        collect(cfg, board, Path(args.images), count=args.count, max_frames=args.max_frames)
    folders = list_image_folders(args.images)
    kind = "moving-eye" if args.moving_eye or (cfg is not None and cfg.kind == "moving-eye") \
        else "multi-eye"
    if cfg is not None:
        want = _rig_views(cfg)
        if want is not None and set(want) != set(folders):
            raise DataError(f"--images {args.images!r}: view folders {rig_order(folders)} do not "
                            f"match the rig's cameras {rig_order(want)}; name one folder per "
                            f"camera")
        if kind == "moving-eye" and cfg.rail is not None and len(folders) != len(cfg.rail.stops_mm):
            raise DataError(f"--images {args.images!r}: {len(folders)} stop folders, the rail has "
                            f"{len(cfg.rail.stops_mm)} stops")
    if args.min_views is not None and args.min_views < 3:
        raise ConfigError(f"--min-views: expected at least 3, got {args.min_views}")
    margin = args.margin if args.margin is not None else (cfg.rectify.crop_margin if cfg else 0.0)
    if not 0 <= margin < 0.5:
        raise ConfigError(f"--margin: expected a fraction from 0 to 0.5, got {margin}")

    views = rig_order(folders)
    jobs = [(v, f, _reader(p)) for v in views for f, p in sorted(folders[v].items())]
    log.info("detecting %s in %d images of views %s", board.spec(), len(jobs), views)
    detections, sizes, seen = detect_views(board, jobs)
    for v in views:
        log.info("view %s: board found in %d of %d images", v, len(detections[v]), seen[v])
    if args.size:
        size = parse_size(args.size)
    elif cfg is not None:
        size = (cfg.rectify.width, cfg.rectify.height)
    else:
        size = sizes[views[0]]
    kwargs = {"min_views": args.min_views} if args.min_views else {}
    result = calibrate_rig(board, detections, sizes, size, margin, kind, fix_k3=args.fix_k3,
                           **kwargs)
    out = Path(args.output)
    out.parent.mkdir(parents=True, exist_ok=True)  # checked creatable at the start
    save_calibration(result.calibration, out)
    report = build_report(result.calibration, result.detections)
    preview = _preview(result.calibration, result.detections, folders, Rectifier, preview_image)
    written = save_report(report, out, preview)
    print(format_report(report))
    if not board.square_given:
        print(f"note: no square size in --board; assumed {board.square_m * 1000:g} mm — metric "
              f"baselines scale with it (pixels and ratios do not)")
    print(f"wrote {out} (id {result.calibration.id}) and {', '.join(str(p) for p in written)}")
    sys.stdout.flush()
    return 0


def _preview(calib, detections, folders, rectifier_cls, preview_image):
    """Rectified side-by-side of the frame in which the board was found in the most views."""
    frames = {f for d in detections.values() for f in d}
    if not frames:
        return None
    best = max(sorted(frames), key=lambda f: sum(f in d for d in detections.values()))
    if not all(best in folders[v] for v in calib.views):
        return None
    rect = rectifier_cls(calib, pool_size=0)
    views = {v: rect.remap_view(v, _reader(folders[v][best], gray=False)()) for v in calib.views}
    return preview_image(views, calib.views)

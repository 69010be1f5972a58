"""``rigd infer``: disparity and uncertainty of a center image from a right (and left) image.

Writes to OUT_DIR: ``disparity.png`` (16-bit, disparity × 256, the KITTI convention),
``disparity.npy`` (float32 px), ``disparity_color.png`` (turbo colour map, near = warm),
``uncertainty.png`` (8-bit, log σ mapped linearly from [-6, 6]) and ``uncertainty.npy``
(float32 σ). With a LEFT image both pairs are matched and each pixel keeps the estimate with
the smaller σ (the left pair is assumed to have the same baseline as the right one). Without the hint
(``--no-guide``) every pair is also matched the other way and the center pixels whose two
disparities disagree by more than ``--lr-check`` px, or that sit in a speckle (StereoSGBM's
filter: a region under 100 px), take the row's background fill (online/consistency.py).

The implementation: :mod:`rig.app.commands.infer` holds the parser, so that
``rigd infer --help`` imports no torch.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from online.checkpoint import load_network, resolve_checkpoint
from online.consistency import checked_match, net_matcher
from online.fusion import fuse_sides
from online.guide import scene_guides
from online.network import LOG_SIGMA_LIMIT, match_many
from online.sgbm import check_width
from online.trainer import resolve_device
from rig.app.commands.args import apply_threads
from rig.errors import DataError
from rig.paths import check_input_file, check_output_dir

OUTPUT_NAMES = ("disparity.png", "disparity.npy", "disparity_color.png", "uncertainty.png",
                "uncertainty.npy")



def read_rgb(path: str) -> np.ndarray:
    check_input_file(path, "image", "a PNG or JPEG file")  # before OpenCV warns about it
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DataError(f"image {str(path)!r} cannot be decoded; expected a PNG or JPEG file")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def colorize(disp: np.ndarray, max_disp: float) -> np.ndarray:
    """(H, W) px → (H, W, 3) uint8 BGR turbo image, 0 … max_disp."""
    x = np.clip(disp / max(max_disp, 1e-6), 0.0, 1.0)
    return cv2.applyColorMap((x * 255).astype(np.uint8), cv2.COLORMAP_TURBO)


def write_outputs(out: Path, disp: np.ndarray, log_sigma: np.ndarray, max_disp: float) -> None:
    created = not out.exists()
    try:
        out.mkdir(parents=True, exist_ok=True)
        _write_outputs(out, disp, log_sigma, max_disp)
    except (OSError, DataError) as e:
        for name in OUTPUT_NAMES:  # nothing half-written left behind
            (out / name).unlink(missing_ok=True)
        if created:
            try:
                out.rmdir()
            except OSError:
                pass
        if isinstance(e, DataError):
            raise
        raise DataError(f"-o {str(out)!r}: cannot write the outputs ({e.strerror or e}); choose a "
                        "writable folder") from None


def _write_outputs(out: Path, disp: np.ndarray, log_sigma: np.ndarray, max_disp: float) -> None:
    d16 = np.clip(np.round(disp * 256.0), 0, 65535).astype(np.uint16)
    for name, img in (("disparity.png", d16), ("disparity_color.png", colorize(disp, max_disp)),
                      ("uncertainty.png", ((log_sigma + LOG_SIGMA_LIMIT) / (2 * LOG_SIGMA_LIMIT)
                                           * 255).clip(0, 255).astype(np.uint8))):
        if not cv2.imwrite(str(out / name), img):
            raise DataError(f"output {out / name}: expected a writable folder, the write failed")
    np.save(out / "disparity.npy", disp.astype(np.float32))
    np.save(out / "uncertainty.npy", np.exp(log_sigma).astype(np.float32))


def run(args) -> int:
    apply_threads(args)
    check_output_dir(args.out, "-o")  # before inference, not after it
    paths = {"center": args.center, "right": args.right}
    if args.left:
        paths["left"] = args.left
    images = {v: read_rgb(p) for v, p in paths.items()}
    shapes = {v: im.shape for v, im in images.items()}
    if len(set(shapes.values())) != 1:
        raise DataError(f"images: expected one size for all views (rectified), found {shapes}")
    device = resolve_device(args.device)
    net = load_network(resolve_checkpoint(args.checkpoint), device, max_disp=args.max_disp)
    t = {v: torch.from_numpy(im).permute(2, 0, 1).float().div(255.0).contiguous()[None].to(device)
         for v, im in images.items()}
    guides = None
    if args.guide and net.guided:
        # the hint's SGBM searches at least 16 px (online/proxy.py), and narrower images make
        # OpenCV fail with a cv2.error, or crash outright
        h, w = next(iter(images.values())).shape[:2]
        check_width(w, 16, f"images {', '.join(paths.values())} ({w}×{h} px)",
                    "pass larger images, or --no-guide to run the network without its "
                    "StereoSGBM hint")
        guides = {v: g.to(device) for v, g in
                  scene_guides(images, {v: 1.0 for v in images if v != "center"}).items()}
    sides = {v: t[v] for v in ("right", "left") if v in t}
    with torch.no_grad():
        if guides is None and args.lr_check > 0:  # unguided: the net's own left–right check
            disp, log_sigma, _ = checked_match(net_matcher(net, args.min_width), t["center"], sides,
                                                   args.lr_check)
        else:
            out = match_many(net, t["center"], sides, guides, min_width=args.min_width)
            disp, log_sigma = fuse_sides(out)
    d = disp[0, 0].float().cpu().numpy()
    s = log_sigma[0, 0].float().cpu().numpy()
    write_outputs(Path(args.out), d, s, net.preset.max_disp)
    print(f"wrote {args.out}/disparity.png ({d.shape[1]}×{d.shape[0]}, {d.min():.1f}…{d.max():.1f} px)")
    return 0

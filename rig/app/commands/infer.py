"""``rigd infer``: disparity and uncertainty of a center image from a right (and left) image.

Writes to OUT_DIR: ``disparity.png`` (16-bit, disparity × 256, the KITTI convention),
``disparity.npy`` (float32 px), ``disparity_color.png`` (turbo colour map, near = warm),
``uncertainty.png`` (8-bit, log σ mapped linearly from [-6, 6]) and ``uncertainty.npy``
(float32 σ). With a LEFT image both pairs are matched and each pixel keeps the estimate with
the smaller σ (the left pair is assumed to have the same baseline as the right one). A guided
net (the default weights) also takes the views' multiscopic SGBM proxy as its hint
(online/guide.py; ``--no-guide`` skips it).
"""

from __future__ import annotations

from rig.app.commands.args import add_device_arg, add_guide_arg, add_min_width_arg


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "infer", help="disparity + uncertainty of CENTER from RIGHT (and LEFT) images",
        description="Run the network on one image set; any image size.",
    )
    p.add_argument("center")
    p.add_argument("right")
    p.add_argument("left", nargs="?", default=None)
    p.add_argument("-o", "--out", required=True, metavar="OUT_DIR")
    p.add_argument("--checkpoint", default=None, help="default: online/weights/small.pt")
    p.add_argument("--max-disp", type=int, default=None, help="override the checkpoint's")
    add_guide_arg(p)
    add_min_width_arg(p)
    add_device_arg(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from rig.app.commands.infer_run import run as run_infer

    return run_infer(args)

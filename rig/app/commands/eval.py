"""``rigd eval``: disparity metrics of a checkpoint, of StereoSGBM or of the no-network
multiscopic baseline (online/baseline.py) on scenes with ground truth.

The center–reference pair (center–right when there is a right view) is matched at full
resolution, as the paper evaluates (a guided net with the scene's multiscopic SGBM proxy as its
hint unless ``--no-guide``); metrics per scene, then the per-scene mean. Table on
stdout, JSON to ``--json``.
"""

from __future__ import annotations

from rig.app.commands.args import add_device_arg, add_guide_arg, add_min_width_arg


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "eval", help="EPE / Bad-0.5/1/2 / D1 of a checkpoint, StereoSGBM or the multiscopic proxy "
                     "on scenes with ground truth",
        description="Evaluate disparity against ground truth (all pixels, and occluded pixels "
                    "where masks exist).",
    )
    p.add_argument("--data", action="append", required=True, metavar="DIR",
                   help="folder of scenes with disparity.png ground truth; repeatable")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--checkpoint", help="network checkpoint (default: the project's weights)")
    g.add_argument("--method", choices=("net", "sgbm", "proxy"), default=None,
                   help="sgbm: OpenCV StereoSGBM instead of the network; proxy: the no-network "
                        "multiscopic baseline (SGBM center→right and center→left cross-checked, "
                        "holes filled by the row's background; on a pair: SGBM's left–right "
                        "check + the fill)")
    p.add_argument("--max-disp", type=int, default=None,
                   help="max disparity (net: the checkpoint's; sgbm, proxy: 64)")
    p.add_argument("--json", default=None, metavar="PATH", help="write the results as JSON here")
    add_guide_arg(p)
    add_min_width_arg(p)
    add_device_arg(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from rig.app.commands.eval_run import run as run_eval

    return run_eval(args)

"""`rigd capture`: record scenes from the rig (the sim rig by default) to disk, atomically."""

from __future__ import annotations

import argparse
import logging
import sys
import time

from rig.errors import ConfigError

log = logging.getLogger("rigd.capture")


def add_parser(sub) -> None:
    p = sub.add_parser(
        "capture",
        help="record scenes from the rig to DIR/<scene id>/ (sim rig when no --rig)",
        description="Capture view sets from the rig, rectify them when a calibration is configured, "
        "and write each scene atomically as DIR/<scene id>/<view>.png + meta.json.",
    )
    p.add_argument("--rig", help="rig YAML file (default: the built-in simulated rig)")
    p.add_argument("--out", required=True, help="output folder for scenes")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--scenes", type=int, help="stop after N scenes")
    g.add_argument("--duration", type=float, help="stop after S seconds")
    p.add_argument("--raw", action="store_true", help="record the raw (unrectified) frames")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.set_defaults(func=run)


def _progress(n: int, total: int | None, t0: float, nbytes: int, quiet: bool) -> None:
    if quiet:
        return
    dt = max(time.monotonic() - t0, 1e-9)
    of = f"/{total}" if total else ""
    sys.stderr.write(f"\rcapture: {n}{of} scenes  {n / dt:.2f} scenes/s  {nbytes / 1e6:.1f} MB")
    sys.stderr.flush()


def run(args: argparse.Namespace) -> int:
    from capture.recorder import SceneWriter
    from capture.source import make_source
    from rig.config import load_rig
    from rig.signals import GracefulStop

    if args.scenes is not None and args.scenes <= 0:
        raise ConfigError(f"--scenes: expected a positive number of scenes, got {args.scenes}")
    if args.duration is not None and args.duration <= 0:
        raise ConfigError(f"--duration: expected a positive number of seconds, got {args.duration}")
    cfg = load_rig(args.rig)
    if args.rig is None:
        log.info("no --rig given: using the built-in simulated rig")
    writer = SceneWriter(args.out)
    rectifier = _rectifier(cfg, args.raw)
    source = make_source(cfg)
    t0 = time.monotonic()
    with GracefulStop() as stop, source:
        while not stop.requested:
            if args.scenes is not None and writer.written >= args.scenes:
                break
            if args.duration is not None and time.monotonic() - t0 >= args.duration:
                break
            mv = source.capture()
            if rectifier is not None:
                mv = rectifier(mv)
            path = writer.write(mv)
            log.debug("scene written: %s", path)
            _progress(writer.written, args.scenes, t0, writer.bytes_written, args.quiet)
    if not args.quiet:
        sys.stderr.write("\n")
    dt = time.monotonic() - t0
    why = f" (stopped by {stop.signal_name})" if stop.signal_name else ""
    print(
        f"captured {writer.written} scene(s) to {args.out} in {dt:.1f} s "
        f"({writer.bytes_written / 1e6:.1f} MB, {writer.written / max(dt, 1e-9):.2f} scenes/s){why}"
    )
    return 0


def _rectifier(cfg, raw: bool):
    """The rectify stage for a raw source with a calibration; None where nothing is to be done."""
    if raw or cfg.kind == "sim" and cfg.sim.output == "ideal":
        return None
    if not cfg.calibration:
        log.warning(
            "rig %r has no calibration file: recording raw frames (run `rigd calibrate` and set "
            "`calibration:` in the rig file to record rectified scenes)",
            cfg.name,
        )
        return None
    from calibration.calibfile import load_calibration
    from calibration.rectify import Rectifier

    return Rectifier(load_calibration(cfg.calibration))

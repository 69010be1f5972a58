"""`rigd capture`: record scenes from the rig (the sim rig by default) to disk, atomically."""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from rig.app.commands.args import add_rig_arg
from rig.errors import ConfigError, DataError

log = logging.getLogger("rigd.app.commands.capture")


def add_parser(sub) -> None:
    p = sub.add_parser(
        "capture",
        help="record scenes from the rig to DIR/<scene id>/ (sim rig when no --rig)",
        description="Capture view sets from the rig, rectify them when a calibration is configured, "
        "and write each scene atomically as DIR/<scene id>/<view>.png + meta.json.",
    )
    add_rig_arg(p)
    p.add_argument("--out", required=True, help="output folder for scenes")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--scenes", type=int, help="stop after N scenes")
    g.add_argument("--duration", type=float, help="stop after S seconds")
    g.add_argument("--forever", action="store_true",
                   help="until stopped (SIGTERM/Ctrl-C) or a recording used as a camera ends: "
                   "the service unit's mode")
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


# captures in a row identical to recorded scenes after which nothing new is expected
MAX_REPEATS = 50


def run(args: argparse.Namespace) -> int:
    """Capture through the daemon's pipeline: source → rectify → recorder, one thread each, so
    a slow disk drops (and counts) scenes instead of stalling the cameras. Tells systemd
    READY=1 / STATUS= / WATCHDOG=1 / STOPPING=1 when run as a Type=notify service."""
    from capture.recorder import SceneWriter
    from rig.app.config import load_rig, log_sim_seed
    from rig.paths import check_output_dir

    if args.scenes is not None and args.scenes <= 0:
        raise ConfigError(f"--scenes: expected a positive number of scenes, got {args.scenes}")
    if args.duration is not None and args.duration <= 0:
        raise ConfigError(f"--duration: expected a positive number of seconds, got {args.duration}")
    cfg = load_rig(args.rig)
    check_output_dir(args.out, "--out")
    created = not Path(args.out).exists()
    if args.rig is None:
        log.info("no --rig given: using the built-in simulated rig")
    if cfg.kind == "sim":
        log_sim_seed(cfg)
    writer = SceneWriter(args.out, dedupe=True)
    try:
        return _capture(args, cfg, writer)
    finally:
        if created and writer.written == 0:
            _remove_if_empty(Path(args.out))  # a device error left no scene: leave no folder


def _remove_if_empty(folder: Path) -> None:
    try:
        folder.rmdir()  # only succeeds when empty
    except OSError:
        pass


def _capture(args: argparse.Namespace, cfg, writer) -> int:
    import threading

    from capture.factory import make_source
    from capture.pipeline import Pipeline
    from rig.app.sdnotify import Notifier
    from rig.app.signals import GracefulStop

    source = make_source(cfg)
    rectifier = _rectifier(cfg, source, args.raw)
    notifier = Notifier.from_env()
    enough = threading.Event()
    lock = threading.Lock()

    failure: list[DataError] = []  # the write that stopped the recording (a full disk)

    def record(mv):
        with lock:  # exactly --scenes N, however many the pipeline still holds at the end
            if failure or (args.scenes is not None and writer.written >= args.scenes):
                return
            try:
                path = writer.write(mv)
            except DataError as e:  # disk full, folder gone: every scene after would fail too
                failure.append(e)
                enough.set()
                return
        if path is None:  # identical to a scene already there (counted, warned once)
            repeats[0] += 1
            if repeats[0] >= MAX_REPEATS:  # a looping recording's later laps, a frozen scene:
                enough.set()  # nothing new will come, so --scenes N would never be reached
            return
        repeats[0] = 0
        log.debug("scene written: %s", path)
        _progress(writer.written, args.scenes, t0, writer.bytes_written, args.quiet)
        if args.scenes is not None and writer.written >= args.scenes:
            enough.set()

    repeats = [0]  # duplicates in a row

    pipe = Pipeline(source, rectifier=rectifier, record=record, record_queue=16,
                    require_rectified=False)
    t0 = time.monotonic()
    with GracefulStop() as stop:
        pipe.start()
        notifier.ready(f"recording to {args.out}")
        wd = notifier.watchdog_interval_s
        tick = min(1.0, wd) if wd else 1.0
        while (not stop.requested and not enough.is_set() and pipe.failed is None
               and not pipe.finished.is_set()):  # finished: a recording used as a camera ended
            if args.duration is not None and time.monotonic() - t0 >= args.duration:
                break
            stop.event.wait(tick)
            st = pipe.stats()
            notifier.status(
                f"{writer.written} scenes, capture {st['capture_rate']:.1f} fps, "
                f"dropped {int(st['dropped_before_record'] + st['dropped_before_rectify'])}, "
                f"capture errors {int(st['capture_errors'])}"
            )
            if wd and pipe.threads_alive() == 4:
                notifier.watchdog()  # only while every stage lives: a dead one gets us restarted
        notifier.stopping()
        stuck = pipe.stop(timeout_s=8.0)
    notifier.close()
    if not args.quiet:
        sys.stderr.write("\n")
    dt = time.monotonic() - t0
    st = pipe.stats()
    why = f" (stopped by {stop.signal_name})" if stop.signal_name else ""
    if failure:
        why = " (recording stopped: see the error)"
    elif pipe.ended and not stop.signal_name:
        why = f" (the recording ended: {pipe.ended})"
    elif repeats[0] >= MAX_REPEATS and not stop.signal_name:
        why = (f" (stopped: {MAX_REPEATS} captures in a row were identical to scenes already "
               "recorded — a looping recording or a frozen scene)")
    dropped = 0 if failure else int(st["dropped_before_record"] + st["dropped_before_rectify"])
    print(
        f"captured {writer.written} scene(s) to {args.out} in {dt:.1f} s "
        f"({writer.bytes_written / 1e6:.1f} MB, {writer.written / max(dt, 1e-9):.2f} scenes/s){why}"
        + (f"; {dropped} scene(s) dropped (the disk was slower than the rig)" if dropped else "")
        + (f"; {writer.duplicates} duplicate scene(s) not written (identical to one already "
           f"there)" if writer.duplicates else "")
    )
    if pipe.failed is not None:
        log.error("capture stopped: a pipeline stage failed (%s: %s)", type(pipe.failed).__name__,
                  pipe.failed)
    if failure:
        raise failure[0]  # one line, exit 2: the scenes written before it are complete
    return 1 if stuck or pipe.failed is not None else 0


def _rectifier(cfg, source, raw: bool):
    """The daemon's rectify stage, except that capture may record raw frames: with --raw, or
    (with a warning) when a raw rig has no calibration yet — e.g. to collect data to calibrate."""
    from calibration.rectify import rectifier_for

    if raw or source.rectified:
        return None
    if not cfg.calibration:
        log.warning(
            "rig %r has no calibration file: recording raw frames (run `rigd calibrate` and set "
            "`calibration:` in the rig file to record rectified scenes)",
            cfg.name,
        )
        return None
    return rectifier_for(cfg, source)

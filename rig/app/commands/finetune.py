"""`rigd finetune`: online fine-tuning on the live rig (sim by default) or on recorded scenes.

    rigd finetune --live [--rig FILE] [--checkpoint C] [--steps N | --duration S]
                  [--rerun save FILE.rrd | connect [URL] | serve] [--log-level L]
    rigd finetune --data DIR ...

Runs the daemon (:mod:`rig.app.daemon`) in the foreground — the systemd unit runs exactly this —
and ends with a summary of how the disparity error moved (on the sim rig, which knows the
ground truth).
"""

from __future__ import annotations

import argparse
import json
import logging
from dataclasses import replace
from pathlib import Path

from rig.app.commands.args import add_device_arg, add_rig_arg
from rig.errors import ConfigError, DataError

log = logging.getLogger("rigd.app.commands.finetune")


def add_parser(sub) -> None:
    p = sub.add_parser(
        "finetune",
        help="fine-tune the stereo network online on the live rig (sim rig when no --rig)",
        description="Capture → rectify → ring buffer → background fine-tuning with the "
        "self-supervised multiscopic loss, streaming to Rerun; checkpoints every N steps and "
        "at shutdown; SIGTERM/SIGINT stop cleanly, a second signal exits at once.",
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--live", action="store_true", help="train on the live rig")
    src.add_argument("--data", metavar="DIR", help="train on scenes recorded by `rigd capture`")
    add_rig_arg(p)
    p.add_argument("--checkpoint", help="starting weights when the checkpoint folder has none yet")
    p.add_argument("--checkpoint-dir", help="where latest.pt / last_good.pt live "
                   "(default: finetune.checkpoint_dir of the rig file)")
    bound = p.add_mutually_exclusive_group()
    bound.add_argument("--steps", type=int, help="stop after N training steps (of this run)")
    bound.add_argument("--duration", type=float, help="stop after S seconds of fine-tuning")
    p.add_argument(
        "--rerun", nargs="+", metavar="SINK",
        help="save FILE.rrd | connect [URL] | serve | none (default: the rig file's rerun section)",
    )
    p.add_argument("--record", metavar="DIR", help="also record the rectified scenes to DIR "
                   "(as `rigd capture` does; dropped, not waited for, when the disk is slow)")
    add_device_arg(p, threads=False)
    p.add_argument("--summary-json", metavar="FILE", help="also write the final summary as JSON")
    p.add_argument("--holdout-every", type=int, default=None, metavar="N",
                   help="hold every N-th scene back from training to guard it (the collapse "
                        "guard, and with --data the roll-back at the end; default 8; a --data "
                        "folder of fewer than 2·N scenes trains on all and has no guard)")
    p.set_defaults(func=run)


def stream_config(rerun_args: list[str] | None, cfg):
    """StreamConfig from ``--rerun`` words over the rig file's ``rerun`` section."""
    sc = cfg.rerun
    if not rerun_args:
        return sc
    kind, rest = rerun_args[0], rerun_args[1:]
    if kind == "save":
        if len(rest) != 1:
            raise ConfigError(f"--rerun save: expected one FILE.rrd, got {rest or 'nothing'}")
        if not rest[0].endswith(".rrd"):
            raise ConfigError(f"--rerun save: expected a file name ending in .rrd, got {rest[0]!r}")
        return replace(sc, sink="save", path=rest[0])
    if kind == "connect":
        if len(rest) > 1:
            raise ConfigError(f"--rerun connect: expected at most one URL, got {rest}")
        url = rest[0] if rest else sc.url
        if not url.startswith("rerun+http"):
            raise ConfigError(f"--rerun connect: expected rerun+http://HOST:PORT/proxy, got {url!r}")
        return replace(sc, sink="connect", url=url)
    if kind in ("serve", "none"):
        if rest:
            raise ConfigError(f"--rerun {kind}: takes no argument, got {rest}; set rerun.bind/port "
                              "in the rig file")
        return replace(sc, sink=kind)
    raise ConfigError(f"--rerun: expected save FILE.rrd, connect [URL], serve or none, got {kind!r}")


def run(args: argparse.Namespace) -> int:
    from rig.app.config import load_rig, log_sim_seed
    from rig.app.daemon import Daemon, DaemonOptions
    from rig.app.signals import GracefulStop

    if args.steps is not None and args.steps <= 0:
        raise ConfigError(f"--steps: expected a positive number of steps, got {args.steps}")
    if args.duration is not None and args.duration <= 0:
        raise ConfigError(f"--duration: expected a positive number of seconds, got {args.duration}")
    if args.holdout_every is not None and args.holdout_every < 2:
        raise ConfigError(f"--holdout-every: expected a period of at least 2 scenes, got "
                          f"{args.holdout_every}")
    cfg = load_rig(args.rig)
    stream = stream_config(args.rerun, cfg)
    preflight(args, cfg, stream)
    if args.rig is None and args.live:
        log.info("no --rig given: using the built-in simulated rig")
    if args.live and cfg.kind == "sim":
        log_sim_seed(cfg)
    opts = DaemonOptions(
        checkpoint=args.checkpoint, checkpoint_dir=args.checkpoint_dir, steps=args.steps,
        duration_s=args.duration, data_dir=args.data, record_dir=args.record, stream=stream,
        device=args.device,
    )
    if args.holdout_every is not None:
        opts = replace(opts, holdout_every=args.holdout_every)
    daemon = Daemon(cfg, opts)
    with GracefulStop() as stop:
        status = daemon.run(stop.event)
    print(format_summary(daemon.result), flush=True)
    if args.summary_json:
        path = Path(args.summary_json)
        try:  # its folder may be new (checked creatable before the run)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(daemon.result, indent=2, default=float), encoding="utf-8")
        except OSError as e:
            raise DataError(f"--summary-json {str(path)!r}: cannot write it ({e.strerror or e}); "
                            "the summary above holds the results") from None
    return status


def preflight(args: argparse.Namespace, cfg, stream) -> None:
    """Every path this run will write, checked before the rig, the network or a viewer starts."""
    from rig.paths import check_input_file, check_output_dir, check_output_file

    if args.checkpoint_dir:
        check_output_dir(args.checkpoint_dir, "--checkpoint-dir")
    else:
        check_output_dir(cfg.finetune.loop.checkpoint_dir, "finetune.loop.checkpoint_dir")
    if args.checkpoint:
        check_input_file(args.checkpoint, "--checkpoint", "a checkpoint file saved by rigd")
    if stream.sink == "save":
        check_output_file(stream.path, "--rerun save" if args.rerun else "rerun.path")
    if stream.sink == "serve":  # the binary, and no stale server on the ports
        from online.rerun_server import RerunServer

        RerunServer(stream.bind, stream.port, stream.web_port).check()
    if args.record:
        check_output_dir(args.record, "--record")
    if args.summary_json:
        check_output_file(args.summary_json, "--summary-json")


def cpu_line(result: dict) -> str:
    """Where the run's CPU time went (the daemon's ``cpu_s``), the live view's mode and the
    training rate; "" when per-thread times were not measured."""
    cpu = result.get("cpu_s")
    if not cpu:
        return ""
    total = sum(cpu.values()) or 1.0
    parts = [f"{k} {v:.0f} s ({100 * v / total:.0f} %)" for k, v in cpu.items()]
    rate = result.get("steps_per_s") or 0.0
    return (f"  CPU {total:.0f} s: " + ", ".join(parts)
            + f"; {result.get('torch_threads', '?')} torch thread(s), live view "
            f"{result.get('live_view', '?')}"
            + (f"; {rate:.3f} steps/s after the first step" if rate else ""))


def format_summary(result: dict) -> str:
    """The closing lines: steps, checkpoints, and how the disparity error moved (sim rig)."""
    kept = bool(result.get("kept_start_weights"))
    reached = result.get("adapted_step") if kept else result.get("end_step")
    lines = [
        f"fine-tuned {result.get('steps_run', 0)} step(s): step {result.get('start_step')} → "
        f"{reached} ({result.get('skipped_steps', 0)} skipped, "
        f"{result.get('rollbacks', 0)} rollback(s))"
        + (", then kept the start weights" if kept else "")
        + f"; stopped: {result.get('stop_reason')}",
        f"  {result.get('started_from', '')}",
        f"  capture errors {int(result.get('capture_errors', 0))}, "
        + (f"bad scenes skipped {int(result['source_bad_scenes'])}, "
           if result.get("source_bad_scenes") else "")
        + f"source reopens "
        f"{int(result.get('source_reopens', 0))}, stream frames dropped "
        f"{int(result.get('stream_dropped_queue', 0) + result.get('stream_dropped_offline', 0))}"
        f" of {int(result.get('stream_submitted', 0))}",
    ]
    hb = result.get("heldback_loss") or {}
    if kept and "before" in hb and "after" in hb:
        lines.append(f"  kept the start weights (step {result.get('start_step')}): the run made "
                     f"the held-back photometric loss worse, {hb['before']:.4f} → "
                     f"{hb['after']:.4f}; latest.pt holds the start weights")
    elif "before" in hb and "after" in hb:
        lines.append(f"  held-back photometric loss {hb['before']:.4f} → {hb['after']:.4f} "
                     "(kept)")
    if "source_done" in result:  # --data: how much of the folder was read, and how often
        n, read = int(result.get("source_scenes", 0)), int(result.get("source_replayed", 0))
        lines.append(f"  read each of the {n} scene(s) once, then stopped the source"
                     if result["source_done"] else
                     f"  read {read} scene(s) from a folder of {n} (larger than the buffer)")
    cpu = cpu_line(result)
    if cpu:
        lines.append(cpu)
    if "recorded" in result:
        lines.append(f"  recorded {result['recorded']} scene(s)"
                     + (f", {result['record_duplicates']} duplicate(s) of recorded scenes not "
                        "written" if result.get("record_duplicates") else "")
                     + (f"; recording stopped: {result['recording_stopped']}"
                        if result.get("recording_stopped") else ""))
    s, e = result.get("start"), result.get("end")
    if s and e:
        lines.append(
            f"  disparity error on {result.get('eval_scenes')} fixed scene(s): "
            f"EPE {s['epe']:.3f} → {e['epe']:.3f} px, Bad-2 {s['bad2']:.2f} → {e['bad2']:.2f} %"
        )
    elif s:
        lines.append(f"  disparity error at start: EPE {s['epe']:.3f} px, Bad-2 {s['bad2']:.2f} % "
                     "(not re-scored: the stop left no time)")
    elif result.get("eval_interrupted"):
        lines.append("  disparity error not measured: stopped before the start evaluation ended")
    else:
        lines.append("  no ground truth on this rig: disparity error not measured")
    return "\n".join(lines)

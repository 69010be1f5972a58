"""Fault run (issue 13): what survives kill -9, how long SIGTERM takes, what a soak grows.

    python -m benchmarks.fault_run                      # 10 / 5 / 5 cycles, a 5-minute soak
    python -m benchmarks.fault_run --quick              # smoke run: 2 / 2 / 2, a 20 s soak
    python -m benchmarks.fault_run --capture 30 --finetune 15 --sigterm 10 --soak-min 15

Phases, each on the built-in simulated rig (children run ``python -m rig.app.cli`` with one
OpenMP thread and ``finetune.loop.torch_threads: 1``; every signal goes to a child's own PID):

- ``capture``: N times ``rigd capture --forever`` into ONE folder, killed with SIGKILL at a random
  moment (0–``--max-delay`` s) after it has written at least one scene of its own; then every
  scene folder must load with the project's reader (``capture.recorder.read_scene``), anything
  else in the folder is counted (``.tmp-`` folders a kill left: the next start sweeps them);
- ``finetune``: N times ``rigd finetune --live`` with one checkpoint folder, killed with SIGKILL
  at a random moment after it wrote a checkpoint; after each kill every ``*.pt`` must load
  (``online.checkpoint.read_checkpoint``) and each run must resume at the step of the previous
  run's last ``latest.pt`` (never earlier);
- ``sigterm``: N times start ``rigd finetune --live``, wait for its ``ready:`` line, a random
  0–``--max-delay`` s, SIGTERM; the time to exit and the exit status;
- ``soak``: ``rigd finetune --live --rerun save DIR/soak.rrd --duration S``, sampling RSS, threads
  (psutil, else /proc) and the bytes under DIR every ``--sample-s`` s; start / end / max.

``--rig tiny`` (the default for the kill cycles) is the sim at 128×64 with a 32×64 crop, fast
enough for many cycles; ``--daemon-rig builtin`` (the default of sigterm and soak) is rigd's
built-in sim without ``--rig``, as the README's quick start runs it. Prints a table and writes
benchmarks/results/fault_run.json (``fault_run_quick.json`` with ``--quick``).
"""

from __future__ import annotations

import argparse
import json
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import yaml

from benchmarks.common import RESULTS, report
from benchmarks.faultkit import Child, Sample, folder_mb, git_state, proc_usage, span

READY = r"ready: fine-tuning on"
START = r"(?:resumed from \S+ at step (\d+)|started from (.+))"
CHECKPOINT = r"checkpoint \S+ written at step (\d+)"
WAIT_S = 300.0  # bound on waiting for a child's line (a hang is a finding, not a forever)


@dataclass
class FaultRunConfig:
    """Sizes of the fault run. Counts are runs; times in seconds (soak in minutes)."""

    capture: int = 10
    finetune: int = 5
    sigterm: int = 5
    soak_min: float = 5.0
    sample_s: float = 5.0
    max_delay_s: float = 2.0  # the random moment after the child showed it is running
    rig: str = "tiny"  # kill cycles: tiny | builtin | a rig file
    daemon_rig: str = "builtin"  # sigterm and soak
    seed: int = 0


QUICK = FaultRunConfig(capture=2, finetune=2, sigterm=2, soak_min=20 / 60, sample_s=2.0,
                       max_delay_s=0.5, daemon_rig="tiny")


def tiny_rig(work: Path) -> Path:
    """The sim at 128×64 (3 views, fresh seed per run), batch 1 with a 32×64 crop, a checkpoint
    every 5 steps, one torch thread, no stream."""
    rig = {
        "kind": "sim", "name": "fault-sim",
        "sim": {"views": ["left", "center", "right"], "baseline_m": 0.04, "focal_px": 100.0,
                "fps": 20.0},
        "rectify": {"width": 128, "height": 64},
        "buffer_capacity": 12,
        "finetune": {"train": {"preset": "small", "crop": [32, 64], "batch": 1, "lr": 1.0e-4},
                     "loop": {"checkpoint_dir": str(work / "ck-rig"), "checkpoint_every": 5,
                              "torch_threads": 1}},
        "rerun": {"sink": "none"},
    }
    path = work / "tiny.yaml"
    path.write_text(yaml.safe_dump(rig))
    return path


def rig_args(which: str, work: Path) -> list[str]:
    """``--rig FILE`` for tiny or a file, nothing for the built-in sim."""
    if which == "builtin":
        return []
    return ["--rig", str(tiny_rig(work) if which == "tiny" else Path(which))]


def _scene_dirs(out: Path) -> set[str]:
    from capture.recorder import is_scene

    return {p.name for p in out.iterdir() if is_scene(p)} if out.is_dir() else set()


def _tmp_dirs(out: Path) -> set[str]:
    from capture.recorder import TMP_PREFIX

    return {p.name for p in out.iterdir() if p.name.startswith(TMP_PREFIX)} if out.is_dir() else set()


def _wait_for_new_scene(child: Child, out: Path, before: set[str]) -> None:
    """Poll the folder (the child writes scenes, it does not print them) until one is new."""
    end = time.monotonic() + WAIT_S
    while not (_scene_dirs(out) - before):
        if child.proc.poll() is not None or time.monotonic() > end:
            raise RuntimeError(f"rigd capture wrote no scene (exit {child.proc.poll()}); its last "
                               f"lines: {child.lines[-5:]}")
        time.sleep(0.05)


def check_scenes(out: Path) -> dict:
    """Load every scene folder with the project's reader; count what is not a scene."""
    from capture.recorder import read_scene

    corrupt: list[str] = []
    scenes = sorted(_scene_dirs(out))
    for name in scenes:
        try:
            read_scene(out / name)
        except Exception as e:  # any failure to load is the finding
            corrupt.append(f"{name}: {e}")
    others = sorted(p.name for p in out.iterdir() if p.name not in scenes)
    tmp = _tmp_dirs(out)
    return {"scenes": len(scenes), "corrupt": len(corrupt), "corrupt_detail": corrupt[:5],
            "tmp_left": len(tmp), "other_entries": [n for n in others if n not in tmp]}


def run_capture(cfg: FaultRunConfig, work: Path, rng: random.Random) -> dict:
    """kill -9 cycles of ``rigd capture --forever`` into one folder."""
    out = work / "scenes"
    args = rig_args(cfg.rig, work)
    stale_tmp = 0  # .tmp- folders of an earlier kill still there after the next start wrote
    leftovers = 0
    for _ in range(cfg.capture):
        tmp_before, before = _tmp_dirs(out), _scene_dirs(out)
        with Child(["capture", *args, "--out", out, "--forever", "--quiet"]) as c:
            _wait_for_new_scene(c, out, before)
            stale_tmp += len(tmp_before & _tmp_dirs(out))
            time.sleep(rng.uniform(0.0, cfg.max_delay_s))  # the random moment of the kill
            c.kill9()
            leftovers += c.leftovers()
    res = check_scenes(out)
    res.update(cycles=cfg.capture, stale_tmp_after_restart=stale_tmp, processes_left=leftovers)
    return res


def check_checkpoints(ck: Path) -> tuple[dict[str, int], list[str], int]:
    """(file → step, failures, temporary files) of a checkpoint folder."""
    from online.checkpoint import read_checkpoint

    steps: dict[str, int] = {}
    bad: list[str] = []
    for p in sorted(ck.glob("*.pt")):
        try:
            steps[p.name] = int(read_checkpoint(p)["trainer"]["step"])
        except Exception as e:  # any failure to load is the finding
            bad.append(f"{p.name}: {e}")
    tmp = [p for p in ck.iterdir() if ".tmp" in p.name] if ck.is_dir() else []
    return steps, bad, len(tmp)


def run_finetune(cfg: FaultRunConfig, work: Path, rng: random.Random) -> dict:
    """kill -9 cycles of ``rigd finetune --live`` with one checkpoint folder."""
    ck = work / "ck-kill"
    args = rig_args(cfg.rig, work)
    corrupt: list[str] = []
    went_back = 0
    resumed: list[int | None] = []
    last_step: int | None = None
    tmp_seen = leftovers = 0
    for _ in range(cfg.finetune):
        with Child(["finetune", "--live", *args, "--checkpoint-dir", ck, "--rerun", "none",
                    "--log-level", "info"]) as c:
            m = c.wait_line(START, WAIT_S)
            step = int(m.group(1)) if m.group(1) else None
            resumed.append(step)
            if last_step is not None and (step is None or step < last_step):
                went_back += 1
            c.wait_line(CHECKPOINT, WAIT_S)
            time.sleep(rng.uniform(0.0, cfg.max_delay_s))
            c.kill9()
            leftovers += c.leftovers()
        steps, bad, tmp = check_checkpoints(ck)
        corrupt += bad
        tmp_seen += tmp
        last_step = steps.get("latest.pt")
    return {"cycles": cfg.finetune, "corrupt": len(corrupt), "corrupt_detail": corrupt[:5],
            "went_back": went_back, "resumed_at": resumed, "final_step": last_step,
            "tmp_after_kills": tmp_seen, "processes_left": leftovers}


def run_sigterm(cfg: FaultRunConfig, work: Path, rng: random.Random) -> dict:
    """SIGTERM after the ``ready:`` line: seconds to exit, exit status."""
    args = rig_args(cfg.daemon_rig, work)
    times: list[float] = []
    codes: list[int] = []
    leftovers = 0
    for i in range(cfg.sigterm):
        with Child(["finetune", "--live", *args, "--checkpoint-dir", work / f"ck-term-{i}",
                    "--rerun", "none", "--log-level", "info"]) as c:
            c.wait_line(READY, WAIT_S)
            time.sleep(rng.uniform(0.0, cfg.max_delay_s))
            t0 = time.monotonic()
            c.proc.send_signal(signal.SIGTERM)
            codes.append(c.finish(WAIT_S))
            times.append(time.monotonic() - t0)
            leftovers += c.leftovers()
    return {"runs": cfg.sigterm, "exit_codes": codes, "seconds": [round(t, 2) for t in times],
            "min_s": min(times), "max_s": max(times), "processes_left": leftovers,
            "rig": cfg.daemon_rig}


def run_soak(cfg: FaultRunConfig, work: Path) -> dict:
    """``rigd finetune --live --rerun save`` for ``soak_min`` minutes, sampled every ``sample_s``."""
    out = work / "soak"
    out.mkdir()
    seconds = max(1, round(cfg.soak_min * 60))
    samples: list[Sample] = []
    with Child(["finetune", "--live", *rig_args(cfg.daemon_rig, work), "--checkpoint-dir",
                work / "ck-soak", "--rerun", "save", out / "soak.rrd", "--duration", seconds,
                "--log-level", "info"]) as c:
        c.wait_line(READY, WAIT_S)
        t0 = time.monotonic()
        while c.proc.poll() is None and time.monotonic() - t0 < seconds:  # not the shutdown
            try:
                rss, threads = proc_usage(c.pid)
            except Exception:  # exited between poll and look
                break
            samples.append(Sample(time.monotonic() - t0, rss, threads, folder_mb(out)))
            try:
                c.proc.wait(cfg.sample_s)
            except subprocess.TimeoutExpired:  # still running: sample again
                pass
        rc = c.finish(WAIT_S)
        stopped_s = time.monotonic() - t0
    disk_end = folder_mb(out)
    hours = seconds / 3600.0
    mb_per_h = disk_end / hours
    return {"seconds": seconds, "exit_code": rc, "wall_s": round(stopped_s, 1),
            "samples": len(samples), "rss_mb": span([s.rss_mb for s in samples]),
            # after the warm-up (the ring buffer filling, the start-of-run evaluation)
            "rss_mb_2nd_half": span([s.rss_mb for s in samples[len(samples) // 2:]]),
            "threads": span([float(s.threads) for s in samples]),
            "disk_mb": {**span([s.disk_mb for s in samples]), "end": disk_end},
            "mb_per_hour": mb_per_h, "gb_per_week": mb_per_h * 24 * 7 / 1024,
            "rig": cfg.daemon_rig, "series": [asdict(s) for s in samples]}


def table_rows(res: dict) -> list[list[object]]:
    """One row per phase: phase, runs, what was measured, what is expected, ok."""
    rows: list[list[object]] = []
    cap = res.get("capture")
    if cap:
        rows.append(["capture kill -9", cap["cycles"],
                     f"{cap['scenes']} scenes, {cap['corrupt']} corrupt, {cap['tmp_left']} .tmp- "
                     f"left by the last kill, {cap['stale_tmp_after_restart']} not swept at restart",
                     "0 corrupt, 0 unswept",
                     cap["corrupt"] == 0 and cap["stale_tmp_after_restart"] == 0
                     and not cap["other_entries"] and cap["processes_left"] == 0])
    ft = res.get("finetune")
    if ft:
        rows.append(["finetune kill -9", ft["cycles"],
                     f"{ft['corrupt']} corrupt checkpoints, resume went back {ft['went_back']}×, "
                     f"final step {ft['final_step']}", "0 corrupt, never back",
                     ft["corrupt"] == 0 and ft["went_back"] == 0 and ft["processes_left"] == 0])
    st = res.get("sigterm")
    if st:
        codes = sorted(set(st["exit_codes"]))
        rows.append([f"SIGTERM ({st['rig']} sim)", st["runs"],
                     f"exit {codes}, {st['min_s']:.1f}–{st['max_s']:.1f} s", "exit 0, < 20 s",
                     codes == [0] and st["max_s"] < 20 and st["processes_left"] == 0])
    so = res.get("soak")
    if so:
        r, t, d, h = so["rss_mb"], so["threads"], so["disk_mb"], so["rss_mb_2nd_half"]
        rows.append([f"soak --rerun save ({so['rig']} sim)", f"{so['seconds'] / 60:.1f} min",
                     f"RSS {r['start']:.0f}→{r['end']:.0f} MB (max {r['max']:.0f}; 2nd half "
                     f"{h['start']:.0f}→{h['end']:.0f}), threads "
                     f"{t['start']:.0f}→{t['end']:.0f} (max {t['max']:.0f}), disk {d['end']:.1f} MB "
                     f"({so['mb_per_hour']:.0f} MB/h, {so['gb_per_week']:.0f} GB/week)",
                     "exit 0, flat RSS after warm-up",
                     so["exit_code"] == 0 and h["max"] < 1.2 * h["start"]])
    return rows


def run_all(cfg: FaultRunConfig, work: Path, phases: list[str]) -> dict:
    """Run the chosen phases in order; returns their results by name."""
    rng = random.Random(cfg.seed)
    res: dict = {}
    for name in phases:
        t0 = time.monotonic()
        if name == "capture":
            res[name] = run_capture(cfg, work, rng)
        elif name == "finetune":
            res[name] = run_finetune(cfg, work, rng)
        elif name == "sigterm":
            res[name] = run_sigterm(cfg, work, rng)
        elif name == "soak":
            res[name] = run_soak(cfg, work)
        res[name]["phase_s"] = round(time.monotonic() - t0, 1)
        print(f"{name}: done in {res[name]['phase_s']:.0f} s", flush=True)
    return res


PHASES = ("capture", "finetune", "sigterm", "soak")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small counts and a 20 s soak (smoke run)")
    ap.add_argument("--capture", type=int, help="kill -9 cycles of rigd capture (10)")
    ap.add_argument("--finetune", type=int, help="kill -9 cycles of rigd finetune (5)")
    ap.add_argument("--sigterm", type=int, help="SIGTERM runs (5)")
    ap.add_argument("--soak-min", type=float, help="soak minutes (5)")
    ap.add_argument("--sample-s", type=float, help="soak sampling interval, s (5)")
    ap.add_argument("--max-delay", type=float, dest="max_delay_s", help="random kill moment, s (2)")
    ap.add_argument("--rig", help="kill cycles' rig: tiny | builtin | FILE (tiny)")
    ap.add_argument("--daemon-rig", help="sigterm and soak rig: tiny | builtin | FILE (builtin)")
    ap.add_argument("--only", default=",".join(PHASES), help=f"comma list of {PHASES}")
    ap.add_argument("--work", help="work folder (default: a new temporary one, removed after)")
    ap.add_argument("--seed", type=int, help="seed of the random kill moments (0)")
    ap.add_argument("--name", help="results/NAME.json (fault_run, or fault_run_quick with --quick)")
    ap.add_argument("--update", action="store_true",
                    help="keep the phases of an existing results/NAME.json that this run skips "
                         "(each phase records the commit it ran on)")
    args = ap.parse_args(argv)
    base = QUICK if args.quick else FaultRunConfig()
    over = {k: v for k, v in vars(args).items() if k in asdict(base) and v is not None}
    cfg = FaultRunConfig(**{**asdict(base), **over})
    phases = [p.strip() for p in args.only.split(",") if p.strip()]
    bad = [p for p in phases if p not in PHASES]
    if bad:
        ap.error(f"--only: expected names from {PHASES}, got {bad}")
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="rigd-faults-"))
    work.mkdir(parents=True, exist_ok=True)
    code = git_state()
    try:
        res = run_all(cfg, work, phases)
    finally:
        if not args.work:
            shutil.rmtree(work, ignore_errors=True)
    name = args.name or ("fault_run_quick" if args.quick else "fault_run")
    for phase in res.values():
        phase["code"] = code
    old = RESULTS / f"{name}.json"
    if args.update and old.is_file():
        prev = json.loads(old.read_text())
        res = {**prev.get("results", {}), **res}
    rows = table_rows(res)
    report(name, ["phase", "runs", "measured",
           "expected", "ok"], rows, {"config": asdict(cfg), "code": code, "results": res})
    return 0 if all(r[-1] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())

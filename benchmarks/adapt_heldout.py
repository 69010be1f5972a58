"""Adaptation where it matters (issue 22, item 6): ``rigd finetune --data`` on a held-out set the
weights never saw, then the same set scored unguided and guided, before and after.

1. the set's scenes are written as a ``rigd capture`` folder **without** their ground truth
   (WORK/scenes: the fine-tuning cannot read what it is scored on);
2. ``rigd finetune --data WORK/scenes --steps N --holdout-every K`` runs in this process (the
   command itself, not a re-implementation): every K-th scene held back, the collapse guard on
   them every 25 steps and the roll-back to the start weights at the end when the held-back
   photometric loss rose;
3. the start weights and the run's ``latest.pt`` are scored on every scene of the set with
   ground truth (benchmarks/heldout_eval.py: StereoSGBM, proxy + row fill, unguided, guided).

The issue's bar: the unguided Bad-2 falls by ≥ 30 %, the guided Bad-2 does not rise.

    python -m benchmarks.adapt_heldout --set middlebury --work /tmp/rigd-adapt-mb \\
        [--steps 200] [--checkpoint C] [--holdout-every 4] [--out docs/results/adapt_heldout.json]

Sets: ``middlebury`` (the nine shared triplets; 9 scenes with --holdout-every 4: two held back),
``kitti2015`` (the shared frames), and under $RIGD_EVAL_DATA ``kitti2012``, ``kitti2015more``
(its KITTI 2015 frames) and ``middlebury2014`` (its MiddEval3 scenes) — sets of fewer than 2·K
scenes are too few to hold one back, so their guard scores the training scenes themselves.
0.1–0.8 steps/s on one core of the development machine (Middlebury: 34 min for 200 steps on the
shared machine; KITTI 2012 at half size: 4 min): run it in the background (nohup).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

from benchmarks.heldout_eval import SET_KEYS, SHARED_KEYS, evaluate_set, heldout_set, table_all
from capture.multiview import Multiview
from online.checkpoint import DEFAULT_WEIGHTS
from rig.errors import DataError

ROOT = Path(__file__).resolve().parent.parent


def load_set(key: str) -> tuple[str, list[Multiview]]:
    """(name, scenes with ground truth) of one held-out set; DataError when its data is absent."""
    found = heldout_set(key)
    if found is None or not found[1]:
        where = "../shared/data or $RIGD_DATA" if key in SHARED_KEYS else "$RIGD_EVAL_DATA"
        raise DataError(f"--set {key}: its data is not here; expected it under {where}")
    return found


def export_scenes(scenes: list[Multiview], out: Path) -> int:
    """Write ``scenes`` to ``out`` as a scene folder without ground truth; returns the count."""
    from capture.recorder import SceneWriter

    w = SceneWriter(out)
    for i, mv in enumerate(scenes):
        w.write(replace(mv, gt_disparity=None, occlusion={}, seq=i))
    return w.written


def finetune(scenes_dir: Path, ckpt_dir: Path, steps: int, start: Path, holdout_every: int,
             summary: Path, rig: str | None = None) -> dict:
    """``rigd finetune --data`` in this process (``--rig rig`` when given: its ``finetune:``
    settings); returns its summary (the ``--summary-json``)."""
    from rig.app.cli import main

    argv = ["finetune", "--data", str(scenes_dir), "--steps", str(steps), "--checkpoint",
            str(start), "--checkpoint-dir", str(ckpt_dir), "--rerun", "none",
            "--holdout-every", str(holdout_every), "--summary-json", str(summary)]
    if rig:
        argv += ["--rig", rig]
    print("rigd " + " ".join(argv), flush=True)
    status = main(argv)
    if status != 0:
        raise DataError(f"rigd finetune --data {scenes_dir} exited with status {status}; see its "
                        "log above")
    return json.loads(summary.read_text())


def criteria(res: dict) -> list[str]:
    """The issue's two lines: unguided Bad-2 −30 % or better, guided Bad-2 not raised; on a
    three-view set the same two again for both side pairs (what ``rigd infer`` writes there);
    and the unguided line for the net with its own left–right check (``rigd infer --no-guide``
    on a pair)."""
    m = res["methods"]
    out = []
    for tag, what in (("", ""), ("_lr", ", own left–right check"), ("_both", ", both side pairs")):
        if f"start{tag}" not in m or f"adapted{tag}" not in m:
            continue  # both side pairs: three-view sets only
        b0, b1 = m[f"start{tag}"]["mean"]["all_bad2"], m[f"adapted{tag}"]["mean"]["all_bad2"]
        change = (b1 - b0) / b0 * 100 if b0 > 0 else float("nan")
        out.append(f"unguided{what} Bad-2 {b0:.2f} → {b1:.2f} % ({change:+.0f} %; the bar: "
                   f"−30 % or better): {'met' if change <= -30 else 'not met'}")
        if f"start{tag}_guided" in m and f"adapted{tag}_guided" in m:
            g0 = m[f"start{tag}_guided"]["mean"]["all_bad2"]
            g1 = m[f"adapted{tag}_guided"]["mean"]["all_bad2"]
            out.append(f"guided{what} Bad-2 {g0:.2f} → {g1:.2f} % (the bar: not raised): "
                       f"{'met' if g1 <= g0 else 'not met'}")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--set", choices=SET_KEYS, default="middlebury")
    ap.add_argument("--work", required=True, help="a new folder outside the repository")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--checkpoint", default=str(DEFAULT_WEIGHTS), help="the start weights")
    ap.add_argument("--holdout-every", type=int, default=4)
    ap.add_argument("--threads", type=int, default=1, help="torch threads of the scoring")
    ap.add_argument("--rig", default=None,
                    help="a rig file whose finetune: settings the adaptation uses (default: the "
                         "built-in sim's, i.e. fine-tuning's defaults)")
    ap.add_argument("--out", default=str(ROOT / "docs" / "results" / "adapt_heldout.json"))
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    work = Path(args.work)
    if (work / "ckpt" / "latest.pt").exists() or (work / "scenes").exists():
        raise SystemExit(f"--work {work}: holds an earlier run (scenes/ or ckpt/latest.pt); "
                         "choose a new folder")
    name, scenes = load_set(args.set)
    n = export_scenes(scenes, work / "scenes")
    print(f"{name}: {n} scenes written to {work / 'scenes'} without ground truth", flush=True)
    t0 = time.monotonic()
    summary = finetune(work / "scenes", work / "ckpt", args.steps, Path(args.checkpoint),
                       args.holdout_every, work / "summary.json", args.rig)
    t_ft = time.monotonic() - t0
    res = evaluate_set(name, scenes, {"start": Path(args.checkpoint),
                                      "adapted": work / "ckpt" / "latest.pt"})
    out = {"set": args.set, "steps": args.steps, "holdout_every": args.holdout_every,
           "start_weights": args.checkpoint, "rig": args.rig, "finetune_s": t_ft, "finetune_summary": summary,
           "result": res, "criteria": criteria(res), "date": time.strftime("%Y-%m-%d %H:%M")}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1, default=float))
    print(table_all([res]))
    hb = summary.get("heldback_loss") or {}
    print(f"held-back photometric loss {hb.get('before', float('nan')):.4f} → "
          f"{hb.get('after', float('nan')):.4f}; rolled back at the end: "
          f"{bool(summary.get('rolled_back_at_end'))}; {summary.get('steps_run')} steps in "
          f"{t_ft:.0f} s")
    print("\n".join(out["criteria"]))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

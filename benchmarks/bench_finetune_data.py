"""`rigd finetune --data` against `rigd train` on the same recorded scenes, in one run.

Both commands run as a user runs them (subprocesses of the CLI) on the same recorded sim scenes,
at the same precision (fp32: `train.cpu_bf16: false` / `--no-amp`, keeping the bf16 work out
of the figure), batch and crop, with their default thread counts. The rate of each is taken
from the end of its first step to the end of its last (the first step warms caches up, and
each command's start-up — network, labels, the daemon's start evaluation — is not training):

- `rigd train --log-every 1`: the time each progress line reaches this process;
- `rigd finetune --summary-json`: its ``steps_per_s`` (the loop's own step times, same span).

The runs alternate (train, finetune, finetune, train, …) so that a change of load on a shared
machine falls on all; ratios are of the medians. Fine-tuning keeps BatchNorm on its running
statistics by default (`train.freeze_bn: true`), offline training updates them, and in fp32 the
frozen step is much the cheaper: so the bar (≥ 0.8) is read on a fine-tuning run with
`train.freeze_bn: false`, the very step `rigd train` takes, and the default run is shown beside.

    python -m benchmarks.bench_finetune_data [--quick] [--steps N] [--repeat R]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

from benchmarks.common import report

REPO = Path(__file__).resolve().parent.parent
SIZE = (480, 640)  # (H, W) of the recorded sim scenes: the built-in sim's working size
CROP = (256, 512)
BATCH = 2


def record(root: Path, rig: Path, n: int) -> None:
    """``n`` scenes of the sim rig (SIZE, ground truth), recorded by `rigd capture`."""
    p = subprocess.run(_cli("capture", "--rig", str(rig), "--out", str(root), "--scenes", str(n)),
                       cwd=REPO, capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"rigd capture failed (status {p.returncode}): {p.stderr[-2000:]}")


def rig_file(tmp: Path, freeze_bn: bool = True) -> Path:
    """The sim rig that records the scenes, and the fine-tuning side's settings: fp32, batch
    and crop as `rigd train`'s flags, the thread count left to the command's default."""
    path = tmp / ("rig.yaml" if freeze_bn else "rig-bn.yaml")
    path.write_text(yaml.safe_dump({
        "kind": "sim", "sim": {"seed": 5}, "rectify": {"width": SIZE[1], "height": SIZE[0]},
        "finetune": {"train": {"preset": "small", "crop": list(CROP), "batch": BATCH,
                               "lr": 1.0e-4, "cpu_bf16": False, "freeze_bn": freeze_bn},
                     "loop": {"checkpoint_dir": str(tmp / "ck")}},
        "rerun": {"sink": "none"},
    }))
    return path


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "rig.app.cli", *args]


def train_rate(data: Path, out: Path, steps: int) -> dict[str, float]:
    """`rigd train`'s steps/s from the end of step 1 to the end of step ``steps``."""
    cmd = _cli("train", "--data", str(data), "--init", "--no-amp", "--steps", str(steps),
               "--batch", str(BATCH), "--crop", *map(str, CROP), "--log-every", "1",
               "--out", str(out))
    t_step: dict[int, float] = {}
    t0 = time.monotonic()
    with subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                          text=True, bufsize=1) as p:
        for line in p.stdout:
            if line.startswith("step "):
                t_step[int(line.split()[1].split("/")[0])] = time.monotonic()
    if p.returncode != 0 or steps not in t_step or 1 not in t_step:
        raise SystemExit(f"rigd train failed (status {p.returncode}): {' '.join(cmd)}")
    return {"steps_per_s": (steps - 1) / (t_step[steps] - t_step[1]),
            "wall_s": time.monotonic() - t0}


def finetune_rate(data: Path, tmp: Path, steps: int, k: str, freeze_bn: bool) -> dict[str, object]:
    """`rigd finetune --data`'s steps/s (its summary's, the same span) and where its CPU went."""
    summary = tmp / f"summary-{k}.json"
    ck = tmp / f"ck-{k}"  # a fresh folder: every run starts from the shipped weights
    cmd = _cli("finetune", "--data", str(data), "--rig", str(rig_file(tmp, freeze_bn)), "--steps",
               str(steps), "--rerun", "none", "--checkpoint-dir", str(ck),
               "--summary-json", str(summary))
    t0 = time.monotonic()
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"rigd finetune failed (status {p.returncode}): {p.stderr[-2000:]}")
    r = json.loads(summary.read_text())
    return {"steps_per_s": r["steps_per_s"], "wall_s": time.monotonic() - t0,
            "cpu_s": r.get("cpu_s"), "torch_threads": r.get("torch_threads"),
            "scenes_read": r.get("source_replayed"), "live_view": r.get("live_view"),
            "summary": p.stdout.strip().splitlines()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="4 steps, one round")
    ap.add_argument("--steps", type=int, default=None, help="steps per run (default 10)")
    ap.add_argument("--repeat", type=int, default=None, help="rounds of (train, finetune) (2)")
    ap.add_argument("--scenes", type=int, default=4)
    a = ap.parse_args()
    steps = a.steps or (4 if a.quick else 10)
    repeat = a.repeat or (1 if a.quick else 2)
    os.environ.setdefault("PYTHONPATH", str(REPO))
    with tempfile.TemporaryDirectory(prefix="bench_finetune_data-") as td:
        tmp = Path(td)
        data = tmp / "scenes"
        record(data, rig_file(tmp), a.scenes)
        runs: dict[str, list[dict]] = {"train": [], "finetune_bn": [], "finetune": []}
        for k in range(repeat):
            # the order turns each round, so that no command always runs first
            order = ["train", "finetune_bn", "finetune"]
            for name in order[k % 3:] + order[:k % 3]:
                if name == "train":
                    r = train_rate(data, tmp / f"run-{k}", steps)
                else:
                    r = finetune_rate(data, tmp, steps, f"{name}-{k}", name == "finetune")
                runs[name].append(r)
                print(f"round {k + 1}: {name} {r['steps_per_s']:.4f} steps/s", flush=True)
    med = {n: statistics.median(r["steps_per_s"] for r in rs) for n, rs in runs.items()}
    ratio = med["finetune_bn"] / med["train"]

    def cpu_text(name: str) -> str:
        cpu = runs[name][-1]["cpu_s"] or {}
        total = sum(cpu.values()) or 1.0
        return " ".join(f"{k} {100 * v / total:.0f}%" for k, v in cpu.items())

    size, crop = f"{SIZE[0]}×{SIZE[1]}", f"{CROP[0]}×{CROP[1]}"
    rows = [
        ["rigd train --no-amp", size, crop, BATCH, med["train"], 1.0, ""],
        ["rigd finetune --data, freeze_bn false (rigd train's step)", size, crop, BATCH,
         med["finetune_bn"], ratio, cpu_text("finetune_bn")],
        ["rigd finetune --data, defaults (freeze_bn true)", size, crop, BATCH,
         med["finetune"], med["finetune"] / med["train"], cpu_text("finetune")],
    ]
    report("bench_finetune_data_quick" if a.quick else "bench_finetune_data",
           ["run", "scenes", "crop", "batch", "steps/s (median)", "ratio vs train",
            "CPU by thread group (last run)"], rows,
           extra={"steps": steps, "repeat": repeat, "scenes": a.scenes, "ratio": ratio,
                  "ratio_default": med["finetune"] / med["train"], "ratio_bar": 0.8,
                  "precision": "fp32 (cpu_bf16 false / --no-amp)", "runs": runs})
    print(f"ratio finetune --data / train, the same step: {ratio:.2f} (bar ≥ 0.8)")


if __name__ == "__main__":
    main()

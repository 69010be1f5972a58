"""The training scripts' command lines: benchmarks/train_default_gpu.sh runs a command
train_default accepts (a flag renamed there would otherwise surface only on a GPU machine, hours
into a lent session), and train_default's precision flag."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

from benchmarks import train_default

ROOT = Path(__file__).resolve().parent.parent


def _command(tmp_path: Path, **env: str) -> list[str]:
    """The argv the script execs, recorded by a stand-in ``python`` first on PATH."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    record = tmp_path / "argv"
    fake = bin_dir / "python"
    fake.write_text(f'#!/bin/sh\nprintf "%s\\n" "$@" > "{record}"\n')
    fake.chmod(0o755)
    full = {**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}", **env}
    subprocess.run(["bash", str(ROOT / "benchmarks" / "train_default_gpu.sh"),
                    str(tmp_path / "run"), "--seed", "3"], check=True, env=full, timeout=60)
    return record.read_text().splitlines()


def test_the_gpu_script_runs_the_shipped_recipe_on_cuda(tmp_path):
    argv = _command(tmp_path, RIGD_REAL=str(tmp_path / "pairs"), STEPS="14000", BATCH="12")
    assert argv[:2] == ["-m", "benchmarks.train_default"]
    args = train_default.parser().parse_args(argv[2:])  # SystemExit on a flag it lacks
    assert args.device == "cuda" and args.resume and args.out == str(tmp_path / "run")
    assert args.steps == 14000 and args.batch == 12 and args.seed == 3
    # the CPU run's stage boundaries (1100 and 800 of 7000 steps), scaled to the steps
    assert (args.stage2_at, args.real_from, args.full_res_from) == (2200, 2200, 1600)
    assert args.real_dir == [str(tmp_path / "pairs")] and args.sim_wide == 200
    assert args.real_width == [620, 420, 820] and args.w_proxy == 0.5


def test_the_gpu_script_says_what_is_missing(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "RIGD_REAL"}
    r = subprocess.run(["bash", str(ROOT / "benchmarks" / "train_default_gpu.sh"),
                        str(tmp_path / "run")], env=env, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode != 0 and "set RIGD_REAL" in r.stderr


def test_train_default_pins_the_cpu_precision(tmp_path):
    # auto leaves it to the numerics guard's timing (load-dependent); true / false pin it
    from online.trainer import TrainConfig, Trainer

    def precision(*flag: str) -> str:
        args = train_default.parser().parse_args(["--out", str(tmp_path / "run"), *flag])
        return Trainer(TrainConfig(cpu_bf16=args.cpu_bf16), device="cpu").precision

    assert train_default.parser().parse_args(["--out", "x"]).cpu_bf16 == "auto"
    assert precision("--cpu-bf16", "false") == "fp32"
    with pytest.raises(SystemExit):
        train_default.parser().parse_args(["--out", "x", "--cpu-bf16", "maybe"])

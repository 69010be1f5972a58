#!/usr/bin/env bash
# The shipped weights' recipe (benchmarks/train_default.py: the built-in sim with its
# wide-range part + real rectified pairs, self-supervised with their SGBM proxy; from random
# initialisation) on one CUDA GPU, mixed precision (TrainConfig.amp: bf16 autocast where
# supported, else fp16 with a GradScaler). online/weights/README.md, "The run that made it",
# has the CPU run's exact commands; this is the same schedule, stretched to STEPS.
# Resumable: run the same command again (it passes --resume).
#
#   RIGD_REAL=/root/rigd_data/train_real bash benchmarks/train_default_gpu.sh /root/rigd_gpu_run
#
# Environment: RIGD_REAL (folder of real pairs, required; its MANIFEST.md says what it holds),
# STEPS (default 60000), BATCH (default 16), LR (default 1e-3). The stage boundaries are
# the CPU run's fractions of its 7000 steps (below).
# Extra arguments after the output folder go to train_default.py as they are.
set -euo pipefail
OUT=${1:?usage: train_default_gpu.sh OUT_DIR [extra train_default.py arguments]}
shift
: "${RIGD_REAL:?set RIGD_REAL to the folder of real rectified pairs (online/weights/README.md)}"
STEPS=${STEPS:-60000}
BATCH=${BATCH:-16}
LR=${LR:-1e-3}
# The CPU run (7000 steps): stage 2 and the real pairs from step 1100, full resolution in the
# loss from 800, 200 wide-range sim scenes. The same fractions of STEPS here.
STAGE2=$(( STEPS * 11 / 70 ))
FULLRES=$(( STEPS * 8 / 70 ))
HERE=$(cd "$(dirname "$0")/.." && pwd)
mkdir -p "$OUT"
cd "$HERE"
exec python -m benchmarks.train_default --out "$OUT" --resume --device cuda --threads 4 \
    --steps "$STEPS" --batch "$BATCH" --lr "$LR" --stage2-at "$STAGE2" --real-from "$STAGE2" \
    --real-fraction 0.5 --w-proxy 0.5 --full-res-from "$FULLRES" --eval-every 1000 \
    --checkpoint-every 500 --real-dir "$RIGD_REAL" --real-width 620 420 820 --sim-wide 200 "$@"

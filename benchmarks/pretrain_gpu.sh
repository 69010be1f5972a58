#!/usr/bin/env bash
# Supervised synthetic pretraining on one CUDA GPU (benchmarks/pretrain.py; the trainer runs
# CUDA with mixed precision: bf16 autocast where supported, else fp16 with a GradScaler).
# The scene renderer is CPU work: the GPU wants several render processes and a larger batch.
# Resumable: run the same command again (it passes --resume; a folder without last.pt starts
# from --init).
#
#   RIGD_PHOTOS=/root/rigd_data/photos bash benchmarks/pretrain_gpu.sh /root/rigd_pretrain_gpu
#
# Environment: RIGD_PHOTOS (photo folder, required: the run is about photo textures),
# WORKERS (render processes, default: CPU cores − 2, at least 1), STEPS (default 200000),
# BATCH (default 8), INIT (default the shipped online/weights/small.pt). Extra arguments after
# the output folder go to benchmarks/pretrain.py as they are.
set -euo pipefail
OUT=${1:?usage: pretrain_gpu.sh OUT_DIR [extra pretrain.py arguments]}
shift
: "${RIGD_PHOTOS:?set RIGD_PHOTOS to the folder of photographs (online/weights/README.md)}"
CORES=$(nproc)
WORKERS=${WORKERS:-$(( CORES > 3 ? CORES - 2 : 1 ))}
STEPS=${STEPS:-200000}
BATCH=${BATCH:-8}
HERE=$(cd "$(dirname "$0")/.." && pwd)
INIT=${INIT:-$HERE/online/weights/small.pt}
mkdir -p "$OUT"
cd "$HERE"
exec python -m benchmarks.pretrain --out "$OUT" --resume --init "$INIT" --device cuda \
    --photos "$RIGD_PHOTOS" --threads 2 --workers "$WORKERS" --render-every 1 \
    --pool 400 --min-pool 64 --batch "$BATCH" --crop 256 512 --steps "$STEPS" \
    --lr 4e-4 --warmup 1000 --checkpoint-every 500 --keep-every 5000 --eval-every 1000 "$@"

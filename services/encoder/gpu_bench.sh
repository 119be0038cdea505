#!/usr/bin/env bash
# Encoder benchmark on a CUDA GPU with the full-size SigLIP So400M/14-384 architecture (random weights give the
# real speed; nothing is downloaded). Run from the repository root with the project installed:
#   bash services/encoder/gpu_bench.sh [OUT_DIR]
# Writes OUT_DIR/gpu.txt and, per dtype, encoder-so400m-<dtype>.{txt,json}: raw in-process images/s at batch
# sizes 1..B, service images/s under K producers (real `vlnav encoder` process), batch-size histogram, ratio.
# Knobs (environment): VLNAV (command, default `vlnav`), MAX_BATCH (64), PRODUCERS (4), ENVS (16),
# BATCHES (60 per producer per round), ROUNDS (3), DTYPES ("float16 bfloat16"), GRAPHS ("auto": eager on a
# GPU; "auto trace" also measures the torch.jit-traced tower, which is what helps on a CPU).
set -euo pipefail
OUT=${1:-bench-encoder-gpu}
VLNAV=${VLNAV:-vlnav}
MAX_BATCH=${MAX_BATCH:-64}
PRODUCERS=${PRODUCERS:-4}
ENVS=${ENVS:-16}
BATCHES=${BATCHES:-60}
ROUNDS=${ROUNDS:-3}
DTYPES=${DTYPES:-"float16 bfloat16"}
GRAPHS=${GRAPHS:-auto}
mkdir -p "$OUT"
export HF_HUB_OFFLINE=1  # so400m-random needs no network; make sure nothing tries
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
for GRAPH in $GRAPHS; do
  for DT in $DTYPES; do
    NAME="encoder-so400m-$DT$([ "$GRAPH" = auto ] || echo "-$GRAPH")"
    $VLNAV bench encoder --model so400m-random --device cuda --dtype "$DT" --graph "$GRAPH" \
      --max-batch "$MAX_BATCH" --producers "$PRODUCERS" --envs "$ENVS" --window 2 --batches "$BATCHES" \
      --rounds "$ROUNDS" --raw-s 3 --json "$OUT/$NAME.json" | tee "$OUT/$NAME.txt"
  done
done
# The tiny model on the same GPU, for comparison with the CPU figures (labelled TINY in the output).
$VLNAV bench encoder --model tiny-siglip --device cuda --max-batch "$MAX_BATCH" --producers "$PRODUCERS" \
  --envs "$ENVS" --batches "$BATCHES" --rounds 2 --json "$OUT/encoder-tiny-siglip-cuda.json" \
  | tee "$OUT/encoder-tiny-siglip-cuda.txt"

#!/usr/bin/env bash
# M128: does resolution limit the tiny refiner? L3's recipe (same losses, noise mix, lr, schedule, seed) with
# 128 px crops instead of 64 (a 16x16 feature grid instead of 8x8), started from L3's best via --init-from
# (convolutions copied, the pose head's first FC spread over the larger map). Session 5 found that L3 barely
# corrects rotation (median 7.7 -> 7.1 deg on the held-out crops, detector protocol) while x,y halve, and
# that more test iterations do not help: the flow on an 8x8 grid is too coarse to see a few degrees.
# Usage: benchmarks/long_run/run_crop128.sh [DATA] [RUNS_DIR]   (after run.sh has built the data)
set -euo pipefail
DATA=${1:-/work/data/demo_synth}; RUNS=${2:-/work/runs}
SC=${SCFLOW:-.venv/bin/scflow}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
OUT="$RUNS/M128"
HERE=$(cd "$(dirname "$0")" && pwd)
if [ ! -f "$OUT/last.json" ] && [ -f "$HERE/state_crop128/last.json" ]; then  # a new session: the committed state
  mkdir -p "$OUT" && cp "$HERE"/state_crop128/* "$OUT"/
fi
init=(); [ -f "$OUT/last.json" ] || init=(--init-from "${INIT:-$RUNS/L3/best}")
"$SC" train --data "$DATA" --config tiny --model-set crop_size=128 --steps 100000 --batch-size 16 --lr 4e-4 \
    --set pct_start=0.01 --set p_detector_noise=0.5 --set w_flow=1.0 --set w_mask=0.0 \
    --model-set detach_mask=true --workers 0 --cache-mb 4096 --log-every 100 --checkpoint-every 250 \
    --renderer gl --seed 22 --val-data "$DATA" --val-split val --val-every 250 --no-progress --resume \
    --out "$OUT" "${init[@]}" >> "$OUT.log" 2>&1

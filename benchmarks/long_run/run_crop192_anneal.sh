#!/usr/bin/env bash
# M192a: one more step of resolution. 64 -> 128 px lifted the held-out crops from 0.527 to 0.586 (L3 -> M128);
# does 192 px (a 24x24 feature grid) lift them again? From M128's best, annealed over STEPS (default 2500,
# peak 2e-4, 5% warm-up, then linear to 0), same losses, noise mix and data; ~2.2x the cost of a 128 px step.
# Usage: benchmarks/long_run/run_crop192_anneal.sh [DATA] [RUNS_DIR] [STEPS]
set -euo pipefail
DATA=${1:-/work/data/demo_synth}; RUNS=${2:-/work/runs}; STEPS=${3:-2500}
SC=${SCFLOW:-.venv/bin/scflow}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
OUT="$RUNS/M192a"
HERE=$(cd "$(dirname "$0")" && pwd)
if [ ! -f "$OUT/last.json" ] && [ -f "$HERE/state_crop192/last.json" ]; then  # a new session: the committed state
  mkdir -p "$OUT" && cp "$HERE"/state_crop192/* "$OUT"/
fi
init=(); [ -f "$OUT/last.json" ] || init=(--init-from "${INIT:-$RUNS/M128/best}")
"$SC" train --data "$DATA" --config tiny --model-set crop_size=192 --steps "$STEPS" --batch-size 16 --lr 2e-4 \
    --set pct_start=0.05 --set p_detector_noise=0.5 --set w_flow=1.0 --set w_mask=0.0 \
    --model-set detach_mask=true --workers 0 --cache-mb 4096 --log-every 50 --checkpoint-every 250 \
    --renderer gl --seed 25 --val-data "$DATA" --val-split val --val-every 250 --no-progress --resume \
    --out "$OUT" "${init[@]}" >> "$OUT.log" 2>&1

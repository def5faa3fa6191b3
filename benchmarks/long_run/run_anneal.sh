#!/usr/bin/env bash
# L3a: what L3's plateau is worth once the rate comes down. L3 (100k-step schedule, still at ~4e-4) held
# 0.46-0.53 on the held-out crops from step 1,000 to 7,000; a fine-tune that anneals, 3,000 steps from L3's
# best at peak 2e-4 (5% warm-up, then linear to 0), same losses, noise mix and data.
# Usage: benchmarks/long_run/run_anneal.sh [DATA] [RUNS_DIR] [STEPS]
set -euo pipefail
DATA=${1:-/work/data/demo_synth}; RUNS=${2:-/work/runs}; STEPS=${3:-3000}
SC=${SCFLOW:-.venv/bin/scflow}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
OUT="$RUNS/L3a_anneal"
init=(); [ -f "$OUT/last.json" ] || init=(--init-from "${INIT:-$RUNS/L3/best}")
"$SC" train --data "$DATA" --config tiny --steps "$STEPS" --batch-size 16 --lr 2e-4 --set pct_start=0.05 \
    --set p_detector_noise=0.5 --set w_flow=1.0 --set w_mask=0.0 --model-set detach_mask=true \
    --workers 0 --cache-mb 4096 --log-every 100 --checkpoint-every 250 --renderer gl --seed 23 \
    --val-data "$DATA" --val-split val --val-every 250 --no-progress --resume --out "$OUT" "${init[@]}" \
    >> "$OUT.log" 2>&1

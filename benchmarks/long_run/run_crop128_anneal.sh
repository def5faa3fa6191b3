#!/usr/bin/env bash
# M128a: the 128 px refiner with an annealed schedule, to ship within a session. M128 (100k-step schedule)
# stays at its peak rate for hours; this run starts from M128's best and anneals over STEPS (default 6000,
# peak 3e-4, 5% warm-up, then linear to 0), same losses, noise mix and data. L3a showed what annealing does
# at 64 px (no gain over the plateau: 0.48-0.51 vs 0.527), so any gain here is M128's resolution plus schedule.
# Usage: benchmarks/long_run/run_crop128_anneal.sh [DATA] [RUNS_DIR] [STEPS]
set -euo pipefail
DATA=${1:-/work/data/demo_synth}; RUNS=${2:-/work/runs}; STEPS=${3:-6000}
SC=${SCFLOW:-.venv/bin/scflow}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
OUT="$RUNS/M128a"
init=(); [ -f "$OUT/last.json" ] || init=(--init-from "${INIT:-$RUNS/M128/best}")
"$SC" train --data "$DATA" --config tiny --model-set crop_size=128 --steps "$STEPS" --batch-size 16 --lr 3e-4 \
    --set pct_start=0.05 --set p_detector_noise=0.5 --set w_flow=1.0 --set w_mask=0.0 \
    --model-set detach_mask=true --workers 0 --cache-mb 4096 --log-every 100 --checkpoint-every 250 \
    --renderer gl --seed 24 --val-data "$DATA" --val-split val --val-every 250 --no-progress --resume \
    --out "$OUT" "${init[@]}" >> "$OUT.log" 2>&1

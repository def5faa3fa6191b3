#!/usr/bin/env bash
# Candidate E (a curriculum): recipe A (the paper's jitter) for its first 4,500 steps (35.9 CPU-min), then a
# new schedule with half of the pseudo-initial poses at the detector protocol's noise, same losses, for
# 3,000 steps (~24 CPU-min), so that E and A both total ~60 training CPU-minutes from scratch.
# A_START: a copy of A's checkpoint at step 4,500 (cp RUNS/A_today/last* when last.json says step 4500).
set -euo pipefail
DATA=${1:-/work/data/demo_synth}; RUNS=${2:-/work/runs}; A_START=${3:-/work/runs/A_at4500/last}
SC=${SCFLOW:-.venv/bin/scflow}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
$SC train --data "$DATA" --config tiny --steps 3000 --batch-size 16 --lr 1e-3 --workers 0 --log-every 100 \
    --checkpoint-every 500 --renderer gl --seed 12 --val-data "$DATA" --val-split val --val-every 250 \
    --no-progress --out "$RUNS/E_curriculum" --init-from "$A_START" --set w_flow=1.0 --set w_mask=0.0 \
    --model-set detach_mask=true --set p_detector_noise=0.5 > "$RUNS/E_curriculum.log" 2>&1

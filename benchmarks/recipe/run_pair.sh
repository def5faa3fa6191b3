#!/usr/bin/env bash
# Same-budget recipe comparison (issue 14 item 7): two `tiny` runs side by side, one thread each, so each
# gets one of the two cores; the x-axis of the curves is each run's own training CPU time (val.csv cpu_s).
# Usage: benchmarks/recipe/run_pair.sh DATA RUNS_DIR STEPS
set -euo pipefail
DATA=${1:-/work/data/demo_synth}; RUNS=${2:-/work/runs}; STEPS=${3:-5000}
SC=${SCFLOW:-.venv/bin/scflow}
COMMON=(--data "$DATA" --config tiny --steps "$STEPS" --batch-size 16 --lr 2e-3 --workers 0 --log-every 100
        --checkpoint-every 500 --renderer gl --seed 11 --val-data "$DATA" --val-split val --val-every 400
        --no-progress)
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
# A: the recipe of the shipped demo refiner (points-L2 pose loss, flow weight 1, no mask loss, mask detached,
#    the paper's training jitter only).
$SC train "${COMMON[@]}" --out "$RUNS/A_today" --set w_flow=1.0 --set w_mask=0.0 \
    --model-set detach_mask=true > "$RUNS/A_today.log" 2>&1 &
# B: the authors' losses (disentangled L1 / diameter x10, flow 0.1, mask 10 trained through the pose head)
#    and half of the pseudo-initial poses at the detector protocol's noise.
$SC train "${COMMON[@]}" --out "$RUNS/B_authors_mix" --set pose_loss=disentangled --set pose_norm=l1 \
    --set w_flow=0.1 --set w_mask=10.0 --set p_detector_noise=0.5 > "$RUNS/B_authors_mix.log" 2>&1 &
wait

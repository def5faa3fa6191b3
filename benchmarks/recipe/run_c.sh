#!/usr/bin/env bash
# Candidate C of the recipe comparison: B's recipe with a pose head sized like the `cpu` preset's
# (the tiny head squeezes the 8x8 map to 1x1x16 before its 32-16 FC layers: likely too small to regress
# a precise pose; widening it costs little since it runs on the 8x8 map).
# run_d.sh reuses it with NAME and EXTRA (further --model-set flags) set.
set -euo pipefail
DATA=${1:-/work/data/demo_synth}; RUNS=${2:-/work/runs}; STEPS=${3:-7300}; NAME=${NAME:-C_wide_head}
SC=${SCFLOW:-.venv/bin/scflow}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
$SC train --data "$DATA" --config tiny --steps "$STEPS" --batch-size 16 --lr 2e-3 --workers 0 --log-every 100 \
    --checkpoint-every 500 --renderer gl --seed 11 --val-data "$DATA" --val-split val --val-every 400 \
    --no-progress --out "$RUNS/$NAME" --set pose_loss=disentangled --set pose_norm=l1 \
    --set w_flow=0.1 --set w_mask=10.0 --set p_detector_noise=0.5 \
    --model-set pose_conv_dim=64 --model-set pose_fc_dims=256,128 --model-set pose_flow_dim=16 \
    --model-set pose_mask_dim=8 ${EXTRA:-} > "$RUNS/$NAME.log" 2>&1

#!/usr/bin/env bash
# Candidate D of the recipe comparison: C (wide pose head) at 96x96 crops (12x12 features): a 2% depth
# error moves the border ~0.9 px instead of ~0.6 px at 64x64; costs ~2x per crop.
set -euo pipefail
DATA=${1:-/work/data/demo_synth}; RUNS=${2:-/work/runs}; STEPS=${3:-7300}
SC=${SCFLOW:-.venv/bin/scflow}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
$SC train --data "$DATA" --config tiny --steps "$STEPS" --batch-size 16 --lr 2e-3 --workers 0 --log-every 100 \
    --checkpoint-every 500 --renderer gl --seed 11 --val-data "$DATA" --val-split val --val-every 400 \
    --no-progress --out "$RUNS/D_crop96_wide" --set pose_loss=disentangled --set pose_norm=l1 \
    --set w_flow=0.1 --set w_mask=10.0 --set p_detector_noise=0.5 \
    --model-set pose_conv_dim=64 --model-set pose_fc_dims=256,128 --model-set pose_flow_dim=16 \
    --model-set pose_mask_dim=8 --model-set crop_size=96 > "$RUNS/D_crop96_wide.log" 2>&1

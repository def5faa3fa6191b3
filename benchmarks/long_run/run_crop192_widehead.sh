#!/usr/bin/env bash
# M192w: session 6's diagnosis of the 192 px plateau. The shipped refiner barely corrects rotation (median
# 7.4 -> 6.7 deg on the own test split; 6.8 -> 7.2 deg on the foreign one), while a parameter-free
# Gauss-Newton solve on the same network's flow takes it to 4.7 deg: the rotation is in the flow, and the
# pose head (16 conv channels, FC 32-16) does not read it out. This run is M192d (same data, recipe, seed
# and start) with the pose head widened to 64 conv channels and FC 256-128; `--init-from` widens it so it
# starts computing exactly the shipped refiner's update (init_from._widen). The network cost barely changes
# (the head runs on the 1/8 map).
# Usage: benchmarks/long_run/run_crop192_widehead.sh [DATA] [MORE] [RUNS_DIR] [STEPS]
set -euo pipefail
DATA=${1:-/work/data/demo_synth}; MORE=${2:-/work/data/demo_synth_more}; RUNS=${3:-/work/runs}; STEPS=${4:-3000}
SC=${SCFLOW:-.venv/bin/scflow}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
M=$(.venv/bin/python -c "from scflow.assets import demo_models_dir; print(demo_models_dir())")
[ -d "$MORE/train" ] || "$SC" synth --models "$M" --out "$MORE" --split train --images 2500 --seed 4 \
    --objects-per-image 3-6 --no-progress
OUT="$RUNS/M192w"
HERE=$(cd "$(dirname "$0")" && pwd)
if [ ! -f "$OUT/last.json" ] && [ -f "$HERE/state_crop192_widehead/last.json" ]; then  # a new session
  mkdir -p "$OUT" && cp "$HERE"/state_crop192_widehead/* "$OUT"/
fi
init=(); [ -f "$OUT/last.json" ] || init=(--init-from "${INIT:-demo}")
"$SC" train --data "$DATA" --data "$MORE" --config tiny --model-set crop_size=192 --steps "$STEPS" --batch-size 16 \
    --lr 1.5e-4 --set pct_start=0.05 --set p_detector_noise=0.5 --set w_flow=1.0 --set w_mask=0.0 \
    --set p_shading=0.5 --set p_blur=0.5 --model-set detach_mask=true --model-set pose_conv_dim=64 \
    --model-set pose_fc_dims=256,128 --workers 0 --cache-mb 8192 \
    --log-every 50 --checkpoint-every 250 --renderer gl --seed 27 --val-data "$DATA" --val-split val \
    --val-every 250 --no-progress --resume --out "$OUT" "${init[@]}" >> "$OUT.log" 2>&1

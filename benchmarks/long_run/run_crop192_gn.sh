#!/usr/bin/env bash
# M192g: issue 14 item 7, regressor vs Gauss-Newton pose at the same budget. M192d's data, recipe, seed and
# start (the shipped refiner), with `--model-set pose=gn`: the pose comes from a differentiable Gauss-Newton
# solve on the flow (model/gauss_newton.py) and the pose loss trains the flow through it; the regressor's
# head is not used. Compare its val.csv with M192d's at the same steps. At step 0 the GN step on these
# weights gives 0.502 on the own test split against the regressor's 0.586 (benchmarks/recipe/pose_steps.md).
# Usage: benchmarks/long_run/run_crop192_gn.sh [DATA] [MORE] [RUNS_DIR] [STEPS]
set -euo pipefail
DATA=${1:-/work/data/demo_synth}; MORE=${2:-/work/data/demo_synth_more}; RUNS=${3:-/work/runs}; STEPS=${4:-3000}
SC=${SCFLOW:-.venv/bin/scflow}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
M=$(.venv/bin/python -c "from scflow.assets import demo_models_dir; print(demo_models_dir())")
[ -d "$MORE/train" ] || "$SC" synth --models "$M" --out "$MORE" --split train --images 2500 --seed 4 \
    --objects-per-image 3-6 --no-progress
OUT="$RUNS/M192g"
HERE=$(cd "$(dirname "$0")" && pwd)
if [ ! -f "$OUT/last.json" ] && [ -f "$HERE/state_crop192_gn/last.json" ]; then  # a new session
  mkdir -p "$OUT" && cp "$HERE"/state_crop192_gn/* "$OUT"/
fi
init=(); [ -f "$OUT/last.json" ] || init=(--init-from "${INIT:-demo}")
"$SC" train --data "$DATA" --data "$MORE" --config tiny --model-set crop_size=192 --model-set pose=gn \
    --steps "$STEPS" --batch-size 16 \
    --lr 1.5e-4 --set pct_start=0.05 --set p_detector_noise=0.5 --set w_flow=1.0 --set w_mask=0.0 \
    --set p_shading=0.5 --set p_blur=0.5 --model-set detach_mask=true --workers 0 --cache-mb 8192 \
    --log-every 50 --checkpoint-every 250 --renderer gl --seed 27 --val-data "$DATA" --val-split val \
    --val-every 250 --no-progress --resume --out "$OUT" "${init[@]}" >> "$OUT.log" 2>&1

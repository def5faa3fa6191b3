#!/usr/bin/env bash
# M256s: the second lever of session 5's conclusions, the paper's crop size: M192s's recipe (lighting and blur
# augmentation, p_detector_noise 0.5, the shipped refiner's losses, peak 1.5e-4, 5% warm-up then linear to 0)
# at 256 px crops, from M192s's best (the shipped refiner), over STEPS (default 3000). ~1.8x a 192 px step.
# Usage: benchmarks/long_run/run_crop256_shading.sh [DATA] [RUNS_DIR] [STEPS]
set -euo pipefail
DATA=${1:-/work/data/demo_synth}; RUNS=${2:-/work/runs}; STEPS=${3:-3000}
SC=${SCFLOW:-.venv/bin/scflow}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
OUT="$RUNS/M256s"
HERE=$(cd "$(dirname "$0")" && pwd)
if [ ! -f "$OUT/last.json" ] && [ -f "$HERE/state_crop256_shading/last.json" ]; then  # a new session
  mkdir -p "$OUT" && cp "$HERE"/state_crop256_shading/* "$OUT"/
fi
init=(); [ -f "$OUT/last.json" ] || init=(--init-from "${INIT:-$RUNS/M192s/best}")
"$SC" train --data "$DATA" --config tiny --model-set crop_size=256 --steps "$STEPS" --batch-size 16 --lr 1.5e-4 \
    --set pct_start=0.05 --set p_detector_noise=0.5 --set w_flow=1.0 --set w_mask=0.0 --set p_shading=0.5 \
    --set p_blur=0.5 --model-set detach_mask=true --workers 0 --cache-mb 4096 --log-every 50 \
    --checkpoint-every 250 --renderer gl --seed 28 --val-data "$DATA" --val-split val --val-every 250 \
    --no-progress --resume --out "$OUT" "${init[@]}" >> "$OUT.log" 2>&1

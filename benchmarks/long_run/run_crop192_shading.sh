#!/usr/bin/env bash
# M192s: the two levers of session 5 together, to ship: 192 px crops (M192a: held-out 0.613 at step 500,
# foreign split 0.478) and the lighting/blur augmentation against the domain gap (M128s: foreign split
# 0.467 at step 500 vs 0.457 for M128a without it at step 822). From M192a's best, annealed over STEPS
# (default 2000, peak 1.5e-4, 5% warm-up, then linear to 0), p_shading 0.5, p_blur 0.5.
# Usage: benchmarks/long_run/run_crop192_shading.sh [DATA] [RUNS_DIR] [STEPS]
set -euo pipefail
DATA=${1:-/work/data/demo_synth}; RUNS=${2:-/work/runs}; STEPS=${3:-2000}
SC=${SCFLOW:-.venv/bin/scflow}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
OUT="$RUNS/M192s"
HERE=$(cd "$(dirname "$0")" && pwd)
if [ ! -f "$OUT/last.json" ] && [ -f "$HERE/state_crop192_shading/last.json" ]; then  # a new session
  mkdir -p "$OUT" && cp "$HERE"/state_crop192_shading/* "$OUT"/
fi
init=(); [ -f "$OUT/last.json" ] || init=(--init-from "${INIT:-$RUNS/M192a/best}")
"$SC" train --data "$DATA" --config tiny --model-set crop_size=192 --steps "$STEPS" --batch-size 16 --lr 1.5e-4 \
    --set pct_start=0.05 --set p_detector_noise=0.5 --set w_flow=1.0 --set w_mask=0.0 --set p_shading=0.5 \
    --set p_blur=0.5 --model-set detach_mask=true --workers 0 --cache-mb 4096 --log-every 50 \
    --checkpoint-every 250 --renderer gl --seed 26 --val-data "$DATA" --val-split val --val-every 250 \
    --no-progress --resume --out "$OUT" "${init[@]}" >> "$OUT.log" 2>&1

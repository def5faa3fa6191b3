#!/usr/bin/env bash
# M128s: the 128 px refiner against the domain gap. On the foreign split (pyrender, real photographs;
# benchmarks/foreign_split) M128's best scores 0.450 where it scores 0.581 on scflow's own test split, while
# the learning-free baseline scores 0.567 on both: the learned flow has learnt scflow's renderer. Same start
# (M128's best), rate and noise mix as M128a, annealed over STEPS (default 3000), plus other lighting on half
# of the real crops (p_shading 0.5: a smooth gain field and a gamma, augment.shade_lighting) and blur on half
# (p_blur 0.5: pyrender anti-aliases, scflow's GL renderer does not).
# Usage: benchmarks/long_run/run_crop128_shading.sh [DATA] [RUNS_DIR] [STEPS]
set -euo pipefail
DATA=${1:-/work/data/demo_synth}; RUNS=${2:-/work/runs}; STEPS=${3:-3000}
SC=${SCFLOW:-.venv/bin/scflow}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
OUT="$RUNS/M128s"
HERE=$(cd "$(dirname "$0")" && pwd)
if [ ! -f "$OUT/last.json" ] && [ -f "$HERE/state_crop128_shading/last.json" ]; then  # a new session: the committed state
  mkdir -p "$OUT" && cp "$HERE"/state_crop128_shading/* "$OUT"/
fi
init=(); [ -f "$OUT/last.json" ] || init=(--init-from "${INIT:-$RUNS/M128/best}")
"$SC" train --data "$DATA" --config tiny --model-set crop_size=128 --steps "$STEPS" --batch-size 16 --lr 3e-4 \
    --set pct_start=0.05 --set p_detector_noise=0.5 --set w_flow=1.0 --set w_mask=0.0 --set p_shading=0.5 \
    --set p_blur=0.5 --model-set detach_mask=true --workers 0 --cache-mb 4096 --log-every 50 \
    --checkpoint-every 250 --renderer gl --seed 24 --val-data "$DATA" --val-split val --val-every 250 \
    --no-progress --resume --out "$OUT" "${init[@]}" >> "$OUT.log" 2>&1

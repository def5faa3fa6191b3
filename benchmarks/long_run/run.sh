#!/usr/bin/env bash
# The long, resumable training of the shipped refiner (issue 15). Session 4 (2026-12-18):
#   L  (authors' losses) and L2 (the shipped refiner's losses), both --init-from demo, lr 1e-3, half of the
#   pseudo-initial poses at the detector protocol's noise: ADD(-S)-0.1d on the held-out crops rose from
#   0.352 to 0.47 / 0.52 within 500 steps (warm-up) and fell back to ~0.40 at the 1e-3 peak (2,000 steps):
#   too high a rate for fine-tuning, and L2 >= L at all four validations.
#   L3 (this script): L2's recipe at the authors' peak rate 4e-4, starting from L2's best (step 500).
# Reruns resume exactly (--resume); the state to resume from is committed in benchmarks/long_run/state/.
# Usage: benchmarks/long_run/run.sh [DATA] [RUNS_DIR]   (from the repository root; save: benchmarks/long_run/save.sh)
set -euo pipefail
DATA=${1:-/work/data/demo_synth}; RUNS=${2:-/work/runs}
SC=${SCFLOW:-.venv/bin/scflow}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
OUT="$RUNS/L3"
HERE=$(cd "$(dirname "$0")" && pwd)
# The data: the demo objects' synthetic splits (deterministic per seed; ~4 min on 2 cores the first time).
M=$(.venv/bin/python -c "from scflow.assets import demo_models_dir; print(demo_models_dir())")
for spec in "train 2500 1" "test 60 2" "val 60 3"; do
  set -- $spec
  [ -d "$DATA/$1" ] || "$SC" synth --models "$M" --out "$DATA" --split "$1" --images "$2" --seed "$3" \
      --objects-per-image 3-6
done
[ "${DATA_ONLY:-0}" = 1 ] && exit 0  # DATA_ONLY=1: only the data (for the other runs of this folder)
# A new session starts from the committed state (weights, optimiser, RNG, logs): copy it in, then --resume.
if [ ! -f "$OUT/last.json" ] && [ -f "$HERE/state/last.json" ]; then
  mkdir -p "$OUT" && cp "$HERE"/state/* "$OUT"/
fi
init=(); [ -f "$OUT/last.json" ] || init=(--init-from "${INIT:-$RUNS/L2_oldloss/best}")
"$SC" train --data "$DATA" --config tiny --steps 100000 --batch-size 16 --lr 4e-4 --set pct_start=0.01 \
    --set p_detector_noise=0.5 --set w_flow=1.0 --set w_mask=0.0 --model-set detach_mask=true \
    --workers 0 --cache-mb 4096 --log-every 100 --checkpoint-every 500 --renderer gl --seed 22 \
    --val-data "$DATA" --val-split val --val-every 500 --no-progress --resume --out "$OUT" "${init[@]}" \
    >> "$OUT.log" 2>&1

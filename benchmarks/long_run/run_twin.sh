#!/usr/bin/env bash
# L4: L3's same-budget twin with the authors' losses (disentangled L1 / diameter x10, flow 0.1, mask 10 through
# the pose head), same start (L2's best), schedule, noise mix and seed: does the authors' loss help in
# fine-tuning? (issue 14 item 3). Usage: benchmarks/long_run/run_twin.sh [DATA] [RUNS_DIR]
set -euo pipefail
DATA=${1:-/work/data/demo_synth}; RUNS=${2:-/work/runs}
SC=${SCFLOW:-.venv/bin/scflow}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
OUT="$RUNS/L4_authors"
HERE=$(cd "$(dirname "$0")" && pwd)
if [ ! -f "$OUT/last.json" ] && [ -f "$HERE/state_twin/last.json" ]; then  # a new session: the committed state
  mkdir -p "$OUT" && cp "$HERE"/state_twin/* "$OUT"/
fi
init=(); [ -f "$OUT/last.json" ] || init=(--init-from "${INIT:-$RUNS/L2_oldloss/best}")
"$SC" train --data "$DATA" --config tiny --steps 100000 --batch-size 16 --lr 4e-4 --set pct_start=0.01 \
    --set p_detector_noise=0.5 --set pose_loss=disentangled --set pose_norm=l1 --set w_flow=0.1 \
    --set w_mask=10.0 --workers 0 --cache-mb 4096 --log-every 100 --checkpoint-every 500 --renderer gl --seed 22 \
    --val-data "$DATA" --val-split val --val-every 500 --no-progress --resume --out "$OUT" "${init[@]}" \
    >> "$OUT.log" 2>&1

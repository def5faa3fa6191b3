#!/usr/bin/env bash
# P: recipe A (run_pair.sh: the shipped refiner's losses, paper jitter, lr 2e-3, seed 11, 7,300-step schedule)
# started from a flow pretraining stage instead of from scratch (issue 14 item 7, with vs without
# pretraining). The pretraining (`scflow pretrain-flow`, 1,500 steps, renders of the demo objects over
# procedural textures) counts in P's CPU budget: curves.py shifts P's training CPU time by the pretraining's.
# Usage: benchmarks/recipe/run_p.sh DATA RUNS_DIR
set -euo pipefail
DATA=${1:-/work/data/demo_synth}; RUNS=${2:-/work/runs}
SC=${SCFLOW:-.venv/bin/scflow}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
M=$(.venv/bin/python -c "from scflow.assets import demo_models_dir; print(demo_models_dir())")
[ -f "$RUNS/P_flow/last.json" ] && grep -q '"step": 1500' "$RUNS/P_flow/last.json" || \
  $SC pretrain-flow --config tiny --out "$RUNS/P_flow" --steps 1500 --batch-size 16 --seed 11 --objects-from "$M" \
      --renderer gl --log-every 100 --val-every 500 --no-progress --resume > "$RUNS/P_flow.log" 2>&1
init=(); [ -f "$RUNS/P_pretrained/last.json" ] || init=(--init-from "$RUNS/P_flow/last")
$SC train --data "$DATA" --config tiny --steps 7300 --batch-size 16 --lr 2e-3 --workers 0 --log-every 100 \
    --checkpoint-every 500 --renderer gl --seed 11 --val-data "$DATA" --val-split val --val-every 400 \
    --no-progress --resume --out "$RUNS/P_pretrained" --set w_flow=1.0 --set w_mask=0.0 \
    --model-set detach_mask=true "${init[@]}" >> "$RUNS/P_pretrained.log" 2>&1

#!/usr/bin/env bash
# C192g (session 22): a second 192 px anneal of the shipped network (C192f's last, the `cpu` preset), the way the
# tiny lineage's anneals went on after each ship: the same recipe from the shipped weights, with a fresh
# 2,500-image training root (synth seed 13, an eighth; 20,000 images) so that the anneal sees new images, over
# STEPS (default 3,000; peak 1.5e-4 as the tiny lineage's re-anneals, 5% warm-up, then linear to 0), both cores
# (THREADS=2), the same held-out crops and 1,000-point scoring as C128 / C192f. Judge it (`judge.py`) against the
# ship at its end; `netval.py` every 500 steps.
# Reruns resume exactly from the committed state (state_cpu192g/; save.sh /work/runs C192g state_cpu192g).
# Usage: benchmarks/long_run/run_cpu192_g.sh [DATA] [RUNS_DIR] [STEPS]   (data: make_data.sh)
set -euo pipefail
DATA=${1:-/work/data/demo_synth}; RUNS=${2:-/work/runs}; STEPS=${3:-3000}
SC=${SCFLOW:-.venv/bin/scflow}
export OMP_NUM_THREADS=${THREADS:-2} MKL_NUM_THREADS=${THREADS:-2}
NAME=C192g; STATE=state_cpu192g; OUT="$RUNS/$NAME"
HERE=$(cd "$(dirname "$0")" && pwd)
roots=(); for r in demo_synth_more demo_synth_seed5 demo_synth_seed6 demo_synth_seed7 demo_synth_seed10 demo_synth_seed12 \
    demo_synth_seed13; do
  [ -d "/work/data/$r/train" ] || { echo "missing /work/data/$r: run benchmarks/long_run/make_data.sh" >&2; exit 2; }
  roots+=(--data "/work/data/$r")
done
if [ ! -f "$OUT/last.json" ] && [ -f "$HERE/$STATE/last.json" ]; then  # a new session
  mkdir -p "$OUT" && cp "$HERE/$STATE"/* "$OUT"/
fi
mkdir -p "$OUT"
init=(); [ -f "$OUT/last.json" ] || init=(--init-from "${INIT:-$HERE/state_cpu192f/last.json}")
"$SC" train --data "$DATA" "${roots[@]}" --config cpu --model-set crop_size=192 --steps "$STEPS" --batch-size 16 \
    --lr 1.5e-4 --set pct_start=0.05 --set p_detector_noise=0.5 --set w_flow=1.0 --set w_mask=0.0 --set p_shading=0.5 \
    --set p_blur=0.5 --model-set detach_mask=true --workers 0 --cache-mb ${CACHE_MB:-6144} --log-every 50 \
    --checkpoint-every 250 --renderer gl --seed 31 --val-data "$DATA" --val-split val --val-every 250 \
    --snapshots --no-progress --resume --out "$OUT" "${init[@]}" >> "$OUT.log" 2>&1

#!/usr/bin/env bash
# M192d: the first lever of session 5's conclusions, more training images. Every 192 px run fell back after
# ~1,000 steps on the 2,500 training images (each seen ~10 times); this one adds 2,500 more (a second
# dataset root, scflow synth seed 4) to the same recipe as M192s, from M192s's best (the shipped refiner),
# annealed over STEPS (default 3000, peak 1.5e-4).
# Usage: benchmarks/long_run/run_crop192_moredata.sh [DATA] [MORE] [RUNS_DIR] [STEPS]
# Its variants (run_crop192_widehead.sh, run_crop192_gn.sh) call it with NAME (run folder), STATE (committed
# state folder), MODEL_SETS and TRAIN_SETS (extra space-separated --model-set / --set KEY=VALUE) and
# EXTRA_DATA (space-separated ROOT:SEED, further 2,500-image training roots, made here when missing) set.
set -euo pipefail
DATA=${1:-/work/data/demo_synth}; MORE=${2:-/work/data/demo_synth_more}; RUNS=${3:-/work/runs}; STEPS=${4:-3000}
SC=${SCFLOW:-.venv/bin/scflow}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
M=$(.venv/bin/python -c "from scflow.assets import demo_models_dir; print(demo_models_dir())")
[ -d "$MORE/train" ] || "$SC" synth --models "$M" --out "$MORE" --split train --images 2500 --seed 4 \
    --objects-per-image 3-6 --no-progress
for rs in ${EXTRA_DATA:-}; do
  root=${rs%:*}; seed=${rs##*:}
  [ -d "$root/train" ] || "$SC" synth --models "$M" --out "$root" --split train --images 2500 --seed "$seed" \
      --objects-per-image 3-6 --no-progress
done
NAME=${NAME:-M192d}; STATE=${STATE:-state_crop192_moredata}
extra=(); for kv in ${MODEL_SETS:-}; do extra+=(--model-set "$kv"); done
for kv in ${TRAIN_SETS:-}; do extra+=(--set "$kv"); done
for rs in ${EXTRA_DATA:-}; do extra+=(--data "${rs%:*}"); done
OUT="$RUNS/$NAME"
HERE=$(cd "$(dirname "$0")" && pwd)
if [ ! -f "$OUT/last.json" ] && [ -f "$HERE/$STATE/last.json" ]; then  # a new session
  mkdir -p "$OUT" && cp "$HERE/$STATE"/* "$OUT"/
fi
init=(); [ -f "$OUT/last.json" ] || init=(--init-from "${INIT:-$RUNS/M192s/best}")
"$SC" train --data "$DATA" --data "$MORE" --config tiny --model-set crop_size=192 --steps "$STEPS" --batch-size 16 \
    --lr 1.5e-4 --set pct_start=0.05 --set p_detector_noise=0.5 --set w_flow=1.0 --set w_mask=0.0 \
    --set p_shading=0.5 --set p_blur=0.5 --model-set detach_mask=true --workers 0 --cache-mb ${CACHE_MB:-8192} \
    --log-every 50 --checkpoint-every 250 --renderer gl --seed 27 --val-data "$DATA" --val-split val \
    --val-every 250 --no-progress --resume --out "$OUT" "${extra[@]}" "${init[@]}" >> "$OUT.log" 2>&1

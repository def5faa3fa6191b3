#!/usr/bin/env bash
# C192f (prepared in session 19, to run when C128 has finished its 12,000 steps): the `cpu` preset's step up
# from 128 to 192 px crops the way the tiny lineage grew (64 -> 128 -> 192 px by fine-tuning, each step worth
# +0.04-0.06 held-out), since C192 from scratch fell behind C128 at equal CPU-hours (README, session 19).
# From C128's best (step 10,000: on the full validation sets its last, 12,000, scored lower on all four numbers,
# netval.md; INIT=... for another start), annealed over STEPS (default 3,000; peak 2e-4, 5% warm-up, then
# linear to 0), the same recipe, data, held-out crops and 1,000-point scoring as C128; both cores (THREADS=2).
# Reruns resume exactly from the committed state (state_cpu192f/; save.sh /work/runs C192f state_cpu192f).
# --snapshots keeps each save as RUN/step_NNNNNNN (local, not committed) for a soup of the anneal's end (soup.py):
# on C128 a soup of ten checkpoints over 1,000 steps moved the detector share by -0.01 to +0.05 against its last one.
# Later anneals of this network reuse it with NAME / STATE / INIT / LR / SEED / EXTRA_ROOTS (run_cpu192_g.sh).
# Usage: benchmarks/long_run/run_cpu192_ft.sh [DATA] [RUNS_DIR] [STEPS]   (data: make_data.sh)
set -euo pipefail
DATA=${1:-/work/data/demo_synth}; RUNS=${2:-/work/runs}; STEPS=${3:-3000}
SC=${SCFLOW:-.venv/bin/scflow}
export OMP_NUM_THREADS=${THREADS:-2} MKL_NUM_THREADS=${THREADS:-2}
NAME=${NAME:-C192f}; STATE=${STATE:-state_cpu192f}; OUT="$RUNS/$NAME"
HERE=$(cd "$(dirname "$0")" && pwd)
roots=(); for r in demo_synth_more demo_synth_seed5 demo_synth_seed6 demo_synth_seed7 demo_synth_seed10 demo_synth_seed12 \
    ${EXTRA_ROOTS:-}; do
  [ -d "/work/data/$r/train" ] || { echo "missing /work/data/$r: run benchmarks/long_run/make_data.sh" >&2; exit 2; }
  roots+=(--data "/work/data/$r")
done
if [ ! -f "$OUT/last.json" ] && [ -f "$HERE/$STATE/last.json" ]; then  # a new session
  mkdir -p "$OUT" && cp "$HERE/$STATE"/* "$OUT"/
fi
mkdir -p "$OUT"
init=(); [ -f "$OUT/last.json" ] || init=(--init-from "${INIT:-$HERE/state_cpu128/best.json}")
"$SC" train --data "$DATA" "${roots[@]}" --config cpu --model-set crop_size=192 --steps "$STEPS" --batch-size 16 --lr ${LR:-2e-4} \
    --set pct_start=0.05 --set p_detector_noise=0.5 --set w_flow=1.0 --set w_mask=0.0 --set p_shading=0.5 \
    --set p_blur=0.5 --model-set detach_mask=true --workers 0 --cache-mb ${CACHE_MB:-6144} --log-every 50 \
    --checkpoint-every 250 --renderer gl --seed ${SEED:-29} --val-data "$DATA" --val-split val --val-every 250 \
    --snapshots --no-progress --resume --out "$OUT" "${init[@]}" >> "$OUT.log" 2>&1

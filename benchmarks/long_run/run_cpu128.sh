#!/usr/bin/env bash
# C128 (session 18): the lever the tiny lineage's stop names, a larger network. The tiny lineage's held-out curve
# stopped at ~0.71 (network alone) and the network cannot fit even 200 images (README, 'Where the curve
# stopped'); the `cpu` preset (hidden/context 32, feature 96, 4 correlation levels of radius 3, 8 iterations;
# ~2x the tiny lineage's parameters) costs 2.3x the shipped network's CPU per training step at 192 px (measured
# this session, not the 10x its FLOPs suggested), so a run of 10^5+ crops fits a few CPU sessions. From scratch
# at the preset's own 128 px crops (the tiny lineage went 64 -> 128 -> 192 px, each step up +0.04-0.06), with
# the lineage's final recipe (half detector noise, lighting/blur augmentation, points-L2 + flow loss, mask loss
# off) over all seven 2,500-image roots, one 12,000-step schedule (192k crops) at the authors' peak rate 4e-4,
# validated on the same 256 held-out crops per protocol as every run here, so the curves compare by CPU-hour.
# Its twin C192 (`NAME=C192 STATE=state_cpu192 CROP=192`): the same at 192 px crops from scratch (1.9x the CPU per
# step), to learn by CPU-hour which crop size this network should grow at.
# Session 19: C192 stopped at step 1,531 (behind C128 at equal CPU-hours, README); C128 runs alone on both
# cores (THREADS=2); the 192 px step is to come as a fine-tune of C128, the tiny lineage's route.
# Reruns resume exactly (--resume) from the committed state (state_cpu128/; save.sh /work/runs C128 state_cpu128).
# Usage: benchmarks/long_run/run_cpu128.sh [DATA] [RUNS_DIR] [STEPS]   (data: make_data.sh)
set -euo pipefail
DATA=${1:-/work/data/demo_synth}; RUNS=${2:-/work/runs}; STEPS=${3:-12000}
SC=${SCFLOW:-.venv/bin/scflow}
export OMP_NUM_THREADS=${THREADS:-1} MKL_NUM_THREADS=${THREADS:-1}  # session 19: C128 alone, THREADS=2
NAME=${NAME:-C128}; STATE=${STATE:-state_cpu128}; CROP=${CROP:-128}; OUT="$RUNS/$NAME"
HERE=$(cd "$(dirname "$0")" && pwd)
roots=(); for r in demo_synth_more demo_synth_seed5 demo_synth_seed6 demo_synth_seed7 demo_synth_seed10 demo_synth_seed12; do
  [ -d "/work/data/$r/train" ] || { echo "missing /work/data/$r: run benchmarks/long_run/make_data.sh" >&2; exit 2; }
  roots+=(--data "/work/data/$r")
done
if [ ! -f "$OUT/last.json" ] && [ -f "$HERE/$STATE/last.json" ]; then  # a new session
  mkdir -p "$OUT" && cp "$HERE/$STATE"/* "$OUT"/
fi
mkdir -p "$OUT"
"$SC" train --data "$DATA" "${roots[@]}" --config cpu --model-set crop_size="$CROP" --steps "$STEPS" --batch-size 16 --lr 4e-4 \
    --set pct_start=0.02 --set p_detector_noise=0.5 --set w_flow=1.0 --set w_mask=0.0 --set p_shading=0.5 \
    --set p_blur=0.5 --model-set detach_mask=true --workers 0 --cache-mb ${CACHE_MB:-6144} --log-every 50 \
    --checkpoint-every 250 --renderer gl --seed 28 --val-data "$DATA" --val-split val --val-every 500 \
    --no-progress --resume --out "$OUT" >> "$OUT.log" 2>&1

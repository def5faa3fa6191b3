#!/usr/bin/env bash
# Can the shipped lineage's network fit a small set of images? (session 17, beside M192e9)
# fit_gap.py found no memorisation on the full data: M192e7's best scores the same on a root it trained on
# (0.715) as on held-out images (0.711), and a root it never saw scores 0.762. If the network fits a small set far
# better than that after ~10 epochs of it, it has the capacity to fit images and its limit on the full data is
# how many it would need; if it cannot, the limit is the network itself (its size, or what its flow can resolve).
# The recipe and model are M192e8's (run_crop192_moredata.sh + the wide encoder and pose head), from M192e8's last,
# on one new 200-image root (synth seed 13), STEPS steps (default 600, ~10 passes over its ~900 instances).
# LR (default 1.5e-4, the recipe's peak) and NAME (default overfit200) from the environment: a second probe at a
# higher rate (LR=5e-4 NAME=overfit200_lr5e-4, 1,200 steps) tells a rate too low to fit from a network that cannot.
# Usage: benchmarks/long_run/overfit_probe.sh [RUNS_DIR] [STEPS]; then fit_gap.py on RUNS_DIR/NAME/last.
set -euo pipefail
RUNS=${1:-/work/runs}; STEPS=${2:-600}; DATA=/work/data/small200_seed13; LR=${LR:-1.5e-4}; NAME=${NAME:-overfit200}
SC=${SCFLOW:-.venv/bin/scflow}; HERE=$(cd "$(dirname "$0")" && pwd)
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
M=$(.venv/bin/python -c "from scflow.assets import demo_models_dir; print(demo_models_dir())")
[ -d "$DATA/train" ] || "$SC" synth --models "$M" --out "$DATA" --split train --images 200 --seed 13 \
    --objects-per-image 3-6 --no-progress
"$SC" train --data "$DATA" --config tiny --model-set crop_size=192 --steps "$STEPS" --batch-size 16 \
    --lr "$LR" --set pct_start=0.05 --set p_detector_noise=0.5 --set w_flow=1.0 --set w_mask=0.0 \
    --set p_shading=0.5 --set p_blur=0.5 --model-set detach_mask=true --model-set enc_widths=16,24,32 \
    --model-set context_widths=8,12,16 --model-set pose_conv_dim=64 --model-set pose_fc_dims=256,128 \
    --workers 0 --cache-mb 2048 --log-every 50 --checkpoint-every 200 --renderer gl --seed 27 \
    --val-data "$DATA" --val-split train --val-every 200 --no-progress --out "$RUNS/$NAME" \
    --init-from "$HERE/state_crop192_wideenc8/last" >> "$RUNS/$NAME.log" 2>&1

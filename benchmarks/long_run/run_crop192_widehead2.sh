#!/usr/bin/env bash
# M192w2 (session 7): the shipped refiner (M192w's best, step 2,750) trained on with the same recipe, data and
# wide head for a second 3,000-step anneal (peak 1.5e-4): does the chosen recipe's held-out curve still rise
# from the shipped weights? Starts from state_crop192_widehead/best (committed) unless INIT names another.
# Usage: benchmarks/long_run/run_crop192_widehead2.sh [DATA] [MORE] [RUNS_DIR] [STEPS]  (those of run_crop192_moredata.sh)
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
NAME=M192w2 STATE=state_crop192_widehead2 MODEL_SETS="pose_conv_dim=64 pose_fc_dims=256,128" \
    INIT=${INIT:-$HERE/state_crop192_widehead/best} exec "$HERE/run_crop192_moredata.sh" "$@"

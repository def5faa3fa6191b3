#!/usr/bin/env bash
# M192w: session 6's diagnosis of the 192 px plateau. The shipped refiner barely corrects rotation (median
# 7.4 -> 6.7 deg on the own test split; 6.8 -> 7.2 deg on the foreign one), while a parameter-free
# Gauss-Newton solve on the same network's flow takes it to 4.7 deg: the rotation is in the flow, and the
# pose head (16 conv channels, FC 32-16) does not read it out. This run is M192d (same data, recipe, seed
# and start) with the pose head widened to 64 conv channels and FC 256-128; `--init-from` widens it so it
# starts computing exactly the shipped refiner's update (init_from._widen). The network cost barely changes
# (the head runs on the 1/8 map).
# Usage: benchmarks/long_run/run_crop192_widehead.sh [DATA] [MORE] [RUNS_DIR] [STEPS]  (those of run_crop192_moredata.sh)
set -euo pipefail
NAME=M192w STATE=state_crop192_widehead MODEL_SETS="pose_conv_dim=64 pose_fc_dims=256,128" INIT=${INIT:-demo} \
    exec "$(dirname "$0")/run_crop192_moredata.sh" "$@"

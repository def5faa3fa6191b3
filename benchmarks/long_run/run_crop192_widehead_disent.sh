#!/usr/bin/env bash
# M192wz (session 7): M192w2's twin (same start: the shipped refiner = M192w's best; same data, seed, schedule
# and wide head) with the disentangled pose loss (`--set pose_loss=disentangled`, here with the L2 point
# distance), the only change. Why: after 2 cycles the shipped refiner's ADD(-S)-0.1d pass rate is set by depth
# (own test split: 0.609 pass; with only its z error 0.678, with only its rotation error 0.977), and in the
# plain point loss the z error's gradient is diluted by the rotation error in each point's distance, while the
# disentangled loss gives the depth its own term (losses.disentangled_pose_loss).
# Usage: benchmarks/long_run/run_crop192_widehead_disent.sh [DATA] [MORE] [RUNS_DIR] [STEPS]
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
NAME=M192wz STATE=state_crop192_widehead_disent \
    MODEL_SETS="pose_conv_dim=64 pose_fc_dims=256,128" TRAIN_SETS="pose_loss=disentangled" \
    INIT=${INIT:-$HERE/state_crop192_widehead/best} exec "$HERE/run_crop192_moredata.sh" "$@"

#!/usr/bin/env bash
# M192e7s (session 15): M192e7's twin (same start, M192e6's last; same data, seed and schedule, so the curves
# compare step for step) whose loss weighs each crop by how small its object is in the image: a crop spanning
# fewer than 120 image pixels weighs 120 / side, at most 3 (TrainConfig.small_ref_px / small_max_weight).
# Why: with the gated polish the network's pose is kept only on objects whose box is under 60 px, and there
# it has not improved along the lineage (session 14: M192e3 0.368, M192e6 0.297 on own val, against 0.71-0.74
# on the larger ones), while the polish sets the accuracy of the larger ones.
# Usage: benchmarks/long_run/run_crop192_e7s.sh [DATA] [MORE] [RUNS_DIR] [STEPS]
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
NAME=${NAME:-M192e7s} STATE=${STATE:-state_crop192_wideenc7s} TRAIN_SETS="small_ref_px=120 small_max_weight=3 ${TRAIN_SETS:-}" \
    CACHE_MB=${CACHE_MB:-5000} exec "$HERE/run_crop192_e7.sh" "$@"

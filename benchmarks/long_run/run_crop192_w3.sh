#!/usr/bin/env bash
# M192w3 (session 8): the chosen recipe (M192w2's: tiny 192 px, wide pose head) for a third anneal from the
# shipped weights (M192w2's best, step 1,250), with a third 2,500-image training root (scflow synth seed 5):
# each anneal so far peaked after ~1,250 steps and fell back, as if the 5,000 images were learned by heart.
# Usage: benchmarks/long_run/run_crop192_w3.sh [DATA] [MORE] [RUNS_DIR] [STEPS]  (those of run_crop192_moredata.sh)
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
NAME=${NAME:-M192w3} STATE=${STATE:-state_crop192_w3} MODEL_SETS="pose_conv_dim=64 pose_fc_dims=256,128 ${MODEL_SETS:-}" \
    EXTRA_DATA=${EXTRA_DATA:-/work/data/demo_synth_seed5:5} \
    INIT=${INIT:-$HERE/state_crop192_widehead2/best} exec "$HERE/run_crop192_moredata.sh" "$@"

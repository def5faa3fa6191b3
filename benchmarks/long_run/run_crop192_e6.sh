#!/usr/bin/env bash
# M192e6 (session 13): M192e5's last (the lineage's sixth anneal starts where the fifth ended, as each before it)
# with a fourth 2,500-image training root (scflow synth seed 6, made here when missing; 10,000 images in all).
# M192e5, a fifth anneal on the same 7,500 images, only tied the lineage's held-out best (0.691 at step 2,750 of
# M192e4 and of M192e5): on this data the curve is flat, and every anneal so far peaked and fell back as if the
# images were learned by heart. Fresh images are the lever left on a CPU; the recipe is otherwise M192e5's (same
# script, seed and schedule).
# Usage: benchmarks/long_run/run_crop192_e6.sh [DATA] [MORE] [RUNS_DIR] [STEPS]
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
NAME=${NAME:-M192e6} STATE=${STATE:-state_crop192_wideenc6} \
    EXTRA_DATA=${EXTRA_DATA:-/work/data/demo_synth_seed5:5 /work/data/demo_synth_seed6:6} \
    INIT=${INIT:-$HERE/state_crop192_wideenc5/last} exec "$HERE/run_crop192_wideenc.sh" "$@"

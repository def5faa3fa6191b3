#!/usr/bin/env bash
# M192e7 (session 14): M192e6's last with a fifth 2,500-image training root (scflow synth seed 7, made here when
# missing; 12,500 images in all). M192e6, the first anneal with fresh images (a fourth root), rose faster than
# the anneals before it on the same schedule (held-out 0.691 at step 1,250 against M192e5's 0.641): fresh images
# are the lever, so each anneal gets another root. The recipe is otherwise M192e6's (same script, seed, schedule).
# Usage: benchmarks/long_run/run_crop192_e7.sh [DATA] [MORE] [RUNS_DIR] [STEPS]
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
NAME=${NAME:-M192e7} STATE=${STATE:-state_crop192_wideenc7} \
    EXTRA_DATA=${EXTRA_DATA:-/work/data/demo_synth_seed5:5 /work/data/demo_synth_seed6:6 /work/data/demo_synth_seed7:7} \
    INIT=${INIT:-$HERE/state_crop192_wideenc6/last} exec "$HERE/run_crop192_wideenc.sh" "$@"

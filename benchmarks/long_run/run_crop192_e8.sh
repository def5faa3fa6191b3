#!/usr/bin/env bash
# M192e8 (session 15): M192e7's last with a sixth 2,500-image training root (scflow synth seed 10, made here when
# missing; 15,000 images in all). M192e7, the anneal with the fifth root, set the lineage's held-out best (0.711 at
# steps 1,750 and 2,500; lowest mean detector ADD(-S), 9.72 mm): fresh images are still the lever, so each anneal
# gets another root. The recipe is otherwise M192e7's (same script, seed, schedule).
# Usage: benchmarks/long_run/run_crop192_e8.sh [DATA] [MORE] [RUNS_DIR] [STEPS]
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
NAME=${NAME:-M192e8} STATE=${STATE:-state_crop192_wideenc8} \
    EXTRA_DATA=${EXTRA_DATA:-/work/data/demo_synth_seed5:5 /work/data/demo_synth_seed6:6 /work/data/demo_synth_seed7:7 /work/data/demo_synth_seed10:10} \
    INIT=${INIT:-$HERE/state_crop192_wideenc7/last} exec "$HERE/run_crop192_e7.sh" "$@"

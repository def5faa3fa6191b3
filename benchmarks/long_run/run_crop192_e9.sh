#!/usr/bin/env bash
# M192e9 (session 17): M192e8's last with a seventh 2,500-image training root (scflow synth seed 12, made here when
# missing; 17,500 images in all). The held-out detector curve has risen by less than 0.01 per anneal since M192e6
# (0.699 -> 0.711 -> 0.715) and M192e8's best came at its step 500: this anneal is the chosen recipe's last test
# of the data lever: a new best within it keeps the run going, none settles the issue's stopping rule (no better
# best over >= 2 CPU-hours). The recipe is otherwise M192e8's (same script, seed, schedule).
# Usage: benchmarks/long_run/run_crop192_e9.sh [DATA] [MORE] [RUNS_DIR] [STEPS]
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
NAME=${NAME:-M192e9} STATE=${STATE:-state_crop192_wideenc9} \
    EXTRA_DATA=${EXTRA_DATA:-/work/data/demo_synth_seed5:5 /work/data/demo_synth_seed6:6 /work/data/demo_synth_seed7:7 /work/data/demo_synth_seed10:10 /work/data/demo_synth_seed12:12} \
    INIT=${INIT:-$HERE/state_crop192_wideenc8/last} exec "$HERE/run_crop192_e7.sh" "$@"

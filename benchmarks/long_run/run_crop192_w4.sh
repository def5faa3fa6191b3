#!/usr/bin/env bash
# M192w4 (session 8 ->): the chosen recipe's fourth 3,000-step anneal, from the refiner shipped in session 8
# (M192w3's last step, committed in state_crop192_w3/), same data (three 2,500-image roots) and schedule: over
# M192w3 the held-out mean errors and flow EPE still fell (detector 11.65 -> 11.05 mm, EPE 4.79 -> 4.45 px).
# Usage: benchmarks/long_run/run_crop192_w4.sh [DATA] [MORE] [RUNS_DIR] [STEPS]  (those of run_crop192_moredata.sh)
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
NAME=M192w4 STATE=state_crop192_w4 INIT=${INIT:-$HERE/state_crop192_w3/last} exec "$HERE/run_crop192_w3.sh" "$@"

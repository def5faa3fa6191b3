#!/usr/bin/env bash
# M192g: issue 14 item 7, regressor vs Gauss-Newton pose at the same budget. M192d's data, recipe, seed and
# start (the shipped refiner), with `--model-set pose=gn`: the pose comes from a differentiable Gauss-Newton
# solve on the flow (model/gauss_newton.py) and the pose loss trains the flow through it; the regressor's
# head is not used. Compare its val.csv with M192d's at the same steps. At step 0 the GN step on these
# weights gives 0.502 on the own test split against the regressor's 0.586 (benchmarks/recipe/pose_steps.md).
# Usage: benchmarks/long_run/run_crop192_gn.sh [DATA] [MORE] [RUNS_DIR] [STEPS]  (those of run_crop192_moredata.sh)
set -euo pipefail
NAME=M192g STATE=state_crop192_gn MODEL_SETS="pose=gn" INIT=${INIT:-demo} \
    exec "$(dirname "$0")/run_crop192_moredata.sh" "$@"

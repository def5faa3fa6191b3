#!/usr/bin/env bash
# M192c (session 8): M192w3 with the training crop scale narrowed from U(1.0, 1.25) to U(1.05, 1.15) around
# the scale refinement uses (1.1). The shipped refiner is sharply tuned to its test scale (own split, detector,
# 2 cycles: 0.586 / 0.621 / 0.659 / 0.642 / 0.610 at crop scale 1.0 / 1.05 / 1.1 / 1.15 / 1.2), so the wide
# training range may spend capacity on framings refinement never shows it.
# Usage: benchmarks/long_run/run_crop192_cropscale.sh [DATA] [MORE] [RUNS_DIR] [STEPS]
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
NAME=${NAME:-M192c} STATE=${STATE:-state_crop192_cropscale} TRAIN_SETS="crop_scale=1.05,1.15" exec "$HERE/run_crop192_w3.sh" "$@"

#!/usr/bin/env bash
# M192e (session 8): M192w3 with a 2x wider feature encoder (stages 16/24/32 instead of 8/12/16; the context
# encoder keeps 8/12/16), started from the shipped weights widened function-preservingly by --init-from
# (new channels feed the old ones with zero weights). The lever named by session 7's diagnosis: the flow at
# the silhouette (EPE ~4.7 px at 192 px) limits depth, and the 8-channel encoder is the narrowest stage.
# Same data, seed and schedule as M192w3, so the two curves compare step for step.
# Usage: benchmarks/long_run/run_crop192_wideenc.sh [DATA] [MORE] [RUNS_DIR] [STEPS]
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
NAME=${NAME:-M192e} STATE=${STATE:-state_crop192_wideenc} MODEL_SETS="enc_widths=16,24,32 context_widths=8,12,16" \
    exec "$HERE/run_crop192_w3.sh" "$@"

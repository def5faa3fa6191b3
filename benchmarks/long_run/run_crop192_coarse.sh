#!/usr/bin/env bash
# M192p (session 9 ->): M192w4's twin (same start, the session-8 ship = M192w3's last; same data, seed and
# schedule) with a quarter instead of half of the pseudo-initial poses at the detector protocol's noise, the rest
# at the paper's jitter. Since session 9 a DIS + PnP polish follows the network (scflow.polish) and gives the
# precision; what the network must give is a pose inside the polish's basin from far off, which the paper
# protocol measures (network alone 0.405 -> polished 0.525 on the own test split, the weakest polished number).
# Judge it against M192w4 on the val split with the polish (benchmarks/polish/polish_eval.py cycles --checkpoint
# /work/runs/M192p/last, both protocols), not by the network-only held-out crops alone.
# Usage: benchmarks/long_run/run_crop192_coarse.sh [DATA] [MORE] [RUNS_DIR] [STEPS]  (those of run_crop192_moredata.sh)
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
NAME=${NAME:-M192p} STATE=${STATE:-state_crop192_coarse} TRAIN_SETS="p_detector_noise=0.25 ${TRAIN_SETS:-}" \
    INIT=${INIT:-$HERE/state_crop192_w3/last} exec "$HERE/run_crop192_w3.sh" "$@"

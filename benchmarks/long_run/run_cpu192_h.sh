#!/usr/bin/env bash
# C192h (prepared in session 23, when C192g was shipped): the shipped network's third 192 px anneal, as C192g was
# C192f's: the same recipe from the shipped weights (C192g's last), with a ninth fresh 2,500-image training root
# (synth seed 14; 22,500 images with seed 13's), peak 1.5e-4, 5% warm-up, then linear to 0 over STEPS (default
# 3,000), both cores (THREADS=2), the same held-out crops and 1,000-point scoring. C192g over C192f, judged: +0.003
# / +0.015 own val, +0.001 / +0.010 foreign-like A+B (README, session 23), so each anneal still adds, less each time.
# Judge it (`judge.py`) against the ship at its end; `netval.py` every 500 steps.
# Reruns resume exactly from the committed state (state_cpu192h/; save.sh /work/runs C192h state_cpu192h).
# The command is run_cpu192_ft.sh's with these settings.
# Usage: benchmarks/long_run/run_cpu192_h.sh [DATA] [RUNS_DIR] [STEPS]   (data: make_data.sh)
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
NAME=C192h STATE=state_cpu192h LR=1.5e-4 SEED=37 EXTRA_ROOTS="demo_synth_seed13 demo_synth_seed14" \
    INIT=${INIT:-$HERE/state_cpu192g/last.json} exec "$HERE/run_cpu192_ft.sh" "$@"

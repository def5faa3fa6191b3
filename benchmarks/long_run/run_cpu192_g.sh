#!/usr/bin/env bash
# C192g (session 22): a second 192 px anneal of the shipped network (C192f's last, the `cpu` preset), the way the
# tiny lineage's anneals went on after each ship: the same recipe from the shipped weights, with a fresh
# 2,500-image training root (synth seed 13, an eighth; 20,000 images) so that the anneal sees new images, over
# STEPS (default 3,000; peak 1.5e-4 as the tiny lineage's re-anneals, 5% warm-up, then linear to 0), both cores
# (THREADS=2), the same held-out crops and 1,000-point scoring as C128 / C192f. Judge it (`judge.py`) against the
# ship at its end; `netval.py` every 500 steps.
# Reruns resume exactly from the committed state (state_cpu192g/; save.sh /work/runs C192g state_cpu192g).
# The command is run_cpu192_ft.sh's with these settings.
# Usage: benchmarks/long_run/run_cpu192_g.sh [DATA] [RUNS_DIR] [STEPS]   (data: make_data.sh)
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
NAME=C192g STATE=state_cpu192g LR=1.5e-4 SEED=31 EXTRA_ROOTS=demo_synth_seed13 \
    INIT=${INIT:-$HERE/state_cpu192f/last.json} exec "$HERE/run_cpu192_ft.sh" "$@"

#!/usr/bin/env bash
# Candidate D of the recipe comparison: C (wide pose head) at 96x96 crops (12x12 features): a 2% depth
# error moves the border ~0.9 px instead of ~0.6 px at 64x64; costs ~1.3x per step on this CPU.
# Usage: benchmarks/recipe/run_d.sh DATA RUNS_DIR STEPS
NAME=D_crop96_wide EXTRA="--model-set crop_size=96" exec "$(dirname "$0")/run_c.sh" "$@"

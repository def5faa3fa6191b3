#!/usr/bin/env bash
# Every dataset the long run and its judging read, made where missing, two at a time (a fresh machine has none:
# ~20 min on 2 cores; each is deterministic per seed, so a remade root is the one trained on before).
#   /work/data/demo_synth (train seed 1, test, val), demo_synth_more (seed 4), demo_synth_seed{5,6,7,10,12,13,14}
#   /work/data/foreign_val (seed 8), foreign_val_b (seed 11), foreign_val_ab (the two pooled; judge.py's sets)
# Usage: benchmarks/long_run/make_data.sh   (from the repository root; the foreign sets need
# benchmarks/requirements-foreign.txt installed in .venv)
set -euo pipefail
D=/work/data; SC=${SCFLOW:-.venv/bin/scflow}; PY=.venv/bin/python
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
M=$($PY -c "from scflow.assets import demo_models_dir; print(demo_models_dir())")
root() {  # ROOT SEED: a 2,500-image training root
  [ -d "$1/train" ] || "$SC" synth --models "$M" --out "$1" --split train --images 2500 --seed "$2" \
      --objects-per-image 3-6 --no-progress
}
HERE=$(cd "$(dirname "$0")" && pwd)
( DATA_ONLY=1 "$HERE/run.sh"; root $D/demo_synth_more 4; root $D/demo_synth_seed5 5; root $D/demo_synth_seed6 6 ) &
a=$!
( root $D/demo_synth_seed7 7; root $D/demo_synth_seed10 10; root $D/demo_synth_seed12 12; root $D/demo_synth_seed13 13; root $D/demo_synth_seed14 14
  [ -d $D/foreign_val/test ] || $PY benchmarks/foreign_split/make_split.py --out $D/foreign_val --seed 8 --images 30
  [ -d $D/foreign_val_b/test ] || $PY benchmarks/foreign_split/make_split.py --out $D/foreign_val_b --seed 11 --images 60
  [ -d $D/foreign_val_ab/test ] || $PY benchmarks/foreign_split/pool_splits.py --out $D/foreign_val_ab \
      $D/foreign_val $D/foreign_val_b ) &
b=$!
wait $a && wait $b
ls "$D"

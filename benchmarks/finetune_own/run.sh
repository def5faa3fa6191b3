#!/usr/bin/env bash
# The README's "Train on your own objects" commands, run as written on two objects that are not demo objects
# (pybullet_data's duck.obj in its own units and domino.obj in metres; neither is shipped), to measure what
# fine-tuning the shipped demo refiner costs and gains. Needs pybullet (`pip install pybullet`) for the meshes.
# Usage: benchmarks/finetune_own/run.sh [WORK]   (default /work/finetune_own; writes WORK/times.txt)
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
W=${1:-/work/finetune_own}
SC=${SCFLOW:-$(pwd)/.venv/bin/scflow}
PD=$(.venv/bin/python -c "import pybullet_data; print(pybullet_data.getDataPath())")
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
mkdir -p "$W" && cd "$W"
cp "$PD/duck.obj" "$PD/duck.mtl" "$PD/duckCM.png" . && cp "$PD/domino/domino.obj" "$PD/domino/domino.mtl" .
cp "$PD"/domino/domino.jpg .
t() { local s=$(date +%s); "$@"; echo "$(( $(date +%s) - s )) s: $*" >> times.txt; }
: > times.txt
# --- the README's block, verbatim except for the mesh names ---
[ -f my/models/models_info.json ] || t "$SC" models import duck.obj domino.obj --out my/models --ids 8,9 --scale duck.obj=50 --scale 1000
[ -d my/data/train ] || t "$SC" synth --models my/models --out my/data --split train --images 2000 --seed 1
[ -d my/data/val ] || t "$SC" synth --models my/models --out my/data --split val --images 50 --seed 3
[ -d my/data/test ] || t "$SC" synth --models my/models --out my/data --split test --images 50 --seed 2
resume=(); [ -f runs/mine/last.json ] && resume=(--resume)
t "$SC" train --data my/data --config tiny --model-set crop_size=192 --model-set pose_conv_dim=64 \
    --model-set pose_fc_dims=256,128 --model-set enc_widths=16,24,32 --model-set context_widths=8,12,16 \
    --init-from demo --out runs/mine \
    --steps 1000 --batch-size 16 --lr 1.5e-4 --set pct_start=0.05 --set p_detector_noise=0.5 --set w_flow=1.0 \
    --set w_mask=0.0 --set p_shading=0.5 --set p_blur=0.5 --model-set detach_mask=true \
    --val-data my/data --val-split val --val-every 250 --no-progress "${resume[@]}"
for proto in detector paper; do
  t "$SC" perturb my/data --split test --out init_$proto.csv --protocol $proto --seed 0
  for ck in demo runs/mine/best; do
    n=$(basename $ck)
    t "$SC" refine my/data --split test --init init_$proto.csv --out refined_${proto}_$n.csv --checkpoint $ck --no-progress
    t "$SC" eval my/data --split test --results refined_${proto}_$n.csv --out report_${proto}_$n.json
  done
  t "$SC" eval my/data --split test --results init_$proto.csv --out report_${proto}_init.json
done
cd "$HERE/../.." && .venv/bin/python benchmarks/finetune_own/summarize.py "$W"   # results.json / results.md here

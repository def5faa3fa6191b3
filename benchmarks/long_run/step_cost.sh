#!/usr/bin/env bash
# Training step cost of the `cpu` preset at 192 px against the shipped network (the tiny preset widened as shipped),
# same options as the long runs, 60 steps each from a cold decoded-image cache, one thread, one after the other.
# The logs' steps_per_s (every 10 steps) go in step_cost.md. Usage: OUT=/tmp/step_cost benchmarks/long_run/step_cost.sh
set -u
mkdir -p "${OUT:-/tmp/step_cost}"
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
common=(--data /work/data/demo_synth --steps 60 --batch-size 16 --lr 1.5e-4 --set pct_start=0.05 --set p_detector_noise=0.5
  --set w_flow=1.0 --set w_mask=0.0 --set p_shading=0.5 --set p_blur=0.5 --model-set detach_mask=true --workers 0
  --cache-mb 2048 --log-every 10 --checkpoint-every 1000 --renderer gl --seed 27 --no-progress --model-set crop_size=192)
for cfg in cpu shipped; do
  out=${OUT:-/tmp/step_cost}/$cfg; rm -rf $out
  if [ $cfg = cpu ]; then
    /usr/bin/time -v .venv/bin/scflow train --config cpu --out $out "${common[@]}" > $out.log 2>&1
  else
    /usr/bin/time -v .venv/bin/scflow train --config tiny --out $out "${common[@]}" --model-set pose_conv_dim=64 \
      --model-set pose_fc_dims=256,128 --model-set enc_widths=16,24,32 --model-set context_widths=8,12,16 > $out.log 2>&1
  fi
done

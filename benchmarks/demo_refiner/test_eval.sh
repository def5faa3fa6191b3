#!/usr/bin/env bash
# Test-split numbers of the shipped demo refiner, as the README and the issue notes report them: the own test
# split and foreign split A (1, 2 and 3 cycles + polish, the network alone, the baseline), bootstrap intervals over
# images (confidence.py, paired against the baseline and the network), the before/after panels, then foreign A+B
# pooled (../foreign_split/pooled_eval.sh). Run it from a clean snapshot of the commit that ships the refiner
# (`git archive C | tar -x -C SNAPSHOT && echo C > SNAPSHOT/.snapshot_commit`, its .venv linked or made), so the
# numbers belong to committed code. ~70 CPU-min, one thread (JOBS=2: two processes).
# Usage: benchmarks/demo_refiner/test_eval.sh STATE   (STATE: the benchmarks/long_run/ folder of the shipped run,
#        whose metrics.csv goes in the training plot)
set -euo pipefail
cd "$(dirname "$0")/../.."
STATE=${1:?usage: test_eval.sh STATE_FOLDER_UNDER_benchmarks/long_run}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
# The code that runs is this checkout's (a .venv linked from another checkout would import that one's src), and
# results name its commit: a snapshot has no .git, so `.snapshot_commit` (written beside it) or SCFLOW_COMMIT.
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
export SCFLOW_COMMIT=${SCFLOW_COMMIT:-$(cat .snapshot_commit 2>/dev/null || git rev-parse --short HEAD 2>/dev/null || true)}
PY=${PY:-.venv/bin/python}
OWN=${OWN:-/work/data/demo_synth}; A=${A:-/work/data/foreign}
D=benchmarks/demo_refiner; F=benchmarks/foreign_split; BW=benchmarks/baselines/work
# The baseline's CSVs (the paired intervals need them): BASELINE_FROM=CHECKOUT copies them from another checkout's
# ignored work folders (the baseline does not change with the refiner); what is still missing is made here, its
# committed results left as they are (written to a scratch folder).
if [ -n "${BASELINE_FROM:-}" ]; then
  for w in $BW $F/_work_baseline $F/pooled/_work_baseline; do
    if [ -d "$BASELINE_FROM/$w" ]; then mkdir -p "$w" && cp -r "$BASELINE_FROM/$w"/* "$w"/; fi
  done
fi
baseline_csvs() { # DATA WORK NOTE
  [ -f "$2/detector_robust_refined.csv" ] && [ -f "$2/paper_robust_refined.csv" ] && return 0
  $PY benchmarks/baselines/dis_pnp.py evaluate --data "$1" --split test --variants robust --work "$2" \
      --out "$2/_results" --note "$3"
}
baseline_csvs "$OWN" $BW "own test split"
baseline_csvs "$A" $F/_work_baseline "foreign split A"
# The own split, and foreign A then A+B pooled, are independent: JOBS=2 runs them as two one-thread processes
# (~40 wall-minutes on 2 cores instead of ~70); the intervals and panels below need both.
own_eval() {
  $PY $D/evaluate.py --checkpoint demo --cycles 1,2,3 --data "$OWN" --split test \
      --metrics benchmarks/long_run/$STATE/metrics.csv --out $D
}
foreign_eval() {
  $PY $D/evaluate.py --checkpoint demo --cycles 1,2,3 --data "$A" --baseline $F/baseline_results.json --out $F \
      --name refiner_results --metrics /dev/null
  $F/pooled_eval.sh
}
if [ "${JOBS:-1}" = 2 ]; then
  own_eval & p1=$!; foreign_eval & p2=$!
  wait $p1; wait $p2
else
  own_eval; foreign_eval
fi
rm -f $D/confidence.json
conf() { # DATA RESULTS AGAINST NAME
  $PY $D/confidence.py --data "$1" --results "$2" --against "$3" --name "$4"
}
for proto in detector paper; do
  conf "$OWN" $D/_work_${proto}_c2/refined.csv $BW/${proto}_robust_refined.csv \
      "own, $proto protocol: refiner (2 cycles + polish) against the baseline"
  conf "$A" $F/_work_${proto}_c2/refined.csv $F/_work_baseline/${proto}_robust_refined.csv \
      "foreign, $proto protocol: refiner (2 cycles + polish) against the baseline"
  conf "$A" $F/_work_${proto}_c2/refined.csv $F/_work_${proto}_c2/network.csv \
      "foreign, $proto protocol: refiner against its network alone"
done
$PY $D/panels.py --data "$OWN" --split test --init $D/_work_detector_c2/init.csv \
    --refined $D/_work_detector_c2/refined.csv --out $D/panels.png
$PY $D/panels.py --data "$A" --split test --init $F/_work_detector_c2/init.csv \
    --refined $F/_work_detector_c2/refined.csv --out $F/panels.png
echo "test_eval done: $D/results.md, $F/refiner_results.md, $F/pooled/, $D/confidence.md"

#!/usr/bin/env bash
# The shipped refiner and the baseline on foreign test splits A (seed 7) and B (seed 9) pooled, and on each alone
# (declared in README.md before it ran; session 15). ~25 CPU-min on one thread.
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
# The code that runs is this checkout's (a .venv linked from another checkout would import that one's src), and
# results name its commit: a snapshot has no .git, so `.snapshot_commit` (written beside it) or SCFLOW_COMMIT.
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
export SCFLOW_COMMIT=${SCFLOW_COMMIT:-$(cat .snapshot_commit 2>/dev/null || git rev-parse --short HEAD 2>/dev/null || true)}
PY=${PY:-.venv/bin/python}; SC=${SC:-.venv/bin/scflow}
A=${A:-/work/data/foreign}; B=${B:-/work/data/foreign_b}; AB=${AB:-/work/data/foreign_ab}
F=benchmarks/foreign_split; P=$F/pooled
[ -d "$A/test" ] || $PY $F/make_split.py --out "$A" --images 30 --seed 7
[ -d "$B/test" ] || $PY $F/make_split.py --out "$B" --images 60 --seed 9
$PY $F/pool_splits.py --out "$AB" "$A" "$B"
# The baseline does not change with the refiner: run once (its CSVs and committed results kept; FORCE_BASELINE=1 redoes it).
if [ -n "${FORCE_BASELINE:-}" ] || [ ! -f $P/baseline_results.json ] || [ ! -f $P/_work_baseline/detector_robust_refined.csv ] \
    || [ ! -f $P/_work_baseline/paper_robust_refined.csv ]; then
  $PY benchmarks/baselines/dis_pnp.py evaluate --data "$AB" --split test --variants robust --work $P/_work_baseline \
      --out $P/_baseline --note "foreign A+B pooled (seeds 7 and 9)"
  mv $P/_baseline/results.json $P/baseline_results.json; mv $P/_baseline/results.md $P/baseline_results.md
fi
$PY benchmarks/demo_refiner/evaluate.py --checkpoint demo --cycles 2 --data "$AB" --split test \
    --baseline $P/baseline_results.json --out $P --name refiner_results --metrics /dev/null
rm -f $P/confidence.json
for proto in detector paper; do
  $PY benchmarks/demo_refiner/confidence.py --data "$AB" --results $P/_work_${proto}_c2/refined.csv \
      --against $P/_work_baseline/${proto}_robust_refined.csv --out $P/confidence \
      --name "foreign A+B pooled, $proto protocol: refiner (2 cycles + polish) against the baseline"
  for i in 0 1; do
    root=$A; [ $i = 1 ] && root=$B
    for kind in init network refined baseline; do
      csv=$P/_work_${proto}_c2/$kind.csv; [ $kind = baseline ] && csv=$P/_work_baseline/${proto}_robust_refined.csv
      $PY $F/pool_splits.py --unpool $i --results "$csv" --out $P/_work_split/${proto}_${i}_$kind.csv
      $SC eval "$root" --results $P/_work_split/${proto}_${i}_$kind.csv --out $P/_work_split/${proto}_${i}_$kind.json --quiet
    done
  done
done
$PY - "$P" <<'PYEOF'
import json, sys
P = sys.argv[1]
rows, doc = [], {}
for proto in ("detector", "paper"):
    for i, name in ((0, "A (seed 7)"), (1, "B (seed 9)")):
        r = {k: json.load(open(f"{P}/_work_split/{proto}_{i}_{k}.json"))["overall"] for k in ("init", "network", "refined", "baseline")}
        doc[f"{proto} {name}"] = {k: {"add_0.1d": v["add_0.1d"], "ar": v["ar"], "n_targets": v["n_targets"]} for k, v in r.items()}
        rows.append(f"| {proto} | {name} | {r['init']['n_targets']} | " + " | ".join(f"{r[k]['add_0.1d']:.3f} ({r[k]['ar']:.3f})" for k in ("init", "network", "refined", "baseline")) + " |")
json.dump(doc, open(f"{P}/per_split.json", "w"), indent=2)
open(f"{P}/per_split.md", "w").write("| protocol | split | targets | initial | network | refiner + polish | baseline |\n|---|---|---|---|---|---|---|\n" + "\n".join(rows) + "\n")
PYEOF
echo "wrote $P"

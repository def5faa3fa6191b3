#!/usr/bin/env bash
# Copy the long run's current state into benchmarks/long_run/state/ (one `last`, overwritten) to commit it:
# the checkpoint JSON, the weights and optimiser files it names, best, metrics.csv, val.csv.
set -euo pipefail
RUNS=${1:-/work/runs}; NAME=${2:-L3}; DEST=${3:-state}   # the twin: save.sh /work/runs L4_authors state_twin
OUT="$RUNS/$NAME"; HERE=$(cd "$(dirname "$0")" && pwd)
rm -rf "$HERE/$DEST.new" && mkdir -p "$HERE/$DEST.new"
python3 - "$OUT" "$HERE/$DEST.new" <<'PY'
import json, shutil, sys
from pathlib import Path
src, dst = Path(sys.argv[1]), Path(sys.argv[2])
for stem in ("last", "best"):
    doc = json.loads((src / f"{stem}.json").read_text())
    names = {v for k, v in doc.items() if isinstance(v, str) and v.endswith(".safetensors")}
    if not names:  # weights-only checkpoints use the default name
        names = {f"{stem}.safetensors"}
    for n in names | {f"{stem}.json"}:
        shutil.copy2(src / n, dst / n)
for f in ("metrics.csv", "val.csv"):
    shutil.copy2(src / f, dst / f)
PY
rm -rf "${HERE:?}/$DEST" && mv "$HERE/$DEST.new" "$HERE/$DEST"
ls -la "$HERE/$DEST"

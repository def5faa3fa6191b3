"""Pool foreign test splits into one BOP root, so `scflow eval` scores them as one set (per-object means over
all their targets): split i's scene 0 becomes scene i, linked, not copied; the targets are merged.

    python benchmarks/foreign_split/pool_splits.py --out /work/data/foreign_ab /work/data/foreign /work/data/foreign_b
    python benchmarks/foreign_split/pool_splits.py --unpool 1 --results POOLED.csv --out B.csv   # split 1's rows

--unpool I writes the rows of a pooled results CSV that belong to split I, back as scene 0, so `scflow eval`
scores them on that split's own root.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path


def pool(roots: list[Path], out: Path) -> int:
    """-> number of targets written. Every root must be a make_split.py output with the same camera and models."""
    cams = [json.loads((r / "camera.json").read_text()) for r in roots]
    if any(c != cams[0] for c in cams):
        raise SystemExit(f"pool_splits: the roots' camera.json differ: {[str(r) for r in roots]}")
    if out.exists():
        if not (out / "POOLED.json").exists():
            raise SystemExit(f"pool_splits: {out} exists and was not written by this script")
        shutil.rmtree(out)
    (out / "test").mkdir(parents=True)
    (out / "camera.json").write_text(json.dumps(cams[0], indent=2))
    os.symlink((roots[0] / "models").resolve(), out / "models")
    shutil.copy(roots[0] / "test" / "foreign_config.json", out / "test" / "foreign_config.json")
    targets = []
    for i, r in enumerate(roots):
        scenes = sorted(p.name for p in (r / "test").iterdir() if p.is_dir())
        if scenes != ["000000"]:
            raise SystemExit(f"pool_splits: {r}/test has scenes {scenes}, expected one scene 000000")
        os.symlink((r / "test" / "000000").resolve(), out / "test" / f"{i:06d}")
        for t in json.loads((r / "test_targets_bop19.json").read_text()):
            targets.append({**t, "scene_id": i})
    (out / "test_targets_bop19.json").write_text(json.dumps(targets, indent=1))
    (out / "POOLED.json").write_text(json.dumps({"scenes": {i: str(r) for i, r in enumerate(roots)}}, indent=2))
    return len(targets)


def unpool(results: Path, index: int, out: Path) -> int:
    """Rows of scene `index` of a BOP19 results CSV, written to `out` as scene 0 -> number of rows."""
    lines = results.read_text().splitlines()
    keep = [lines[0]] + [",".join(["0", *ln.split(",")[1:]]) for ln in lines[1:] if ln.split(",")[0] == str(index)]
    out.parent.mkdir(parents=True, exist_ok=True)  # a fresh checkout has no work folder yet
    out.write_text("\n".join(keep) + "\n")
    return len(keep) - 1


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("roots", nargs="*", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--unpool", type=int, default=None, metavar="I")
    ap.add_argument("--results", type=Path, help="with --unpool: the pooled results CSV")
    a = ap.parse_args(argv)
    if a.unpool is not None:
        print(f"{unpool(a.results, a.unpool, a.out)} rows of split {a.unpool} -> {a.out}")
        return 0
    n = pool(a.roots, a.out)
    print(f"pooled {len(a.roots)} splits, {n} targets -> {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

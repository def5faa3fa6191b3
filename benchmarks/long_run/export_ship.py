"""Export a judged training checkpoint as the shipped demo refiner (`src/scflow/assets/demo_refiner`).

The weights-only checkpoint gets, in its metadata: the validation row of its step (from the run's val.csv), the
inference settings it was judged with (cycles, polish; `Refiner` reads them as its defaults) and a provenance line
(which run, which step, why it was shipped: the judged numbers). Then run `../demo_refiner/test_eval.sh` from a
clean snapshot of the commit that ships it.

    python benchmarks/long_run/export_ship.py --checkpoint benchmarks/long_run/state_crop192_wideenc8/best.json \
        --provenance-file /path/to/provenance.txt
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def val_row(val_csv: Path, step: int) -> dict:
    """The validation row of `step` in a run's val.csv, numbers as numbers."""
    rows = [r for r in csv.DictReader(val_csv.open()) if int(r["step"]) == step]
    if not rows:
        raise SystemExit(f"{val_csv}: no validation row for step {step}")
    return {k: (int(v) if k in ("step", "crops") else float(v)) for k, v in rows[-1].items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True, type=Path, help="a run's best.json / last.json")
    ap.add_argument("--val-csv", type=Path, default=None, help="default: val.csv beside the checkpoint")
    ap.add_argument("--val-data", default="/work/data/demo_synth/val")
    ap.add_argument("--provenance-file", required=True, type=Path, help="one paragraph: run, step, why shipped")
    ap.add_argument("--cycles", type=int, default=2)
    ap.add_argument("--polish", default="dis", choices=("none", "dis"))
    ap.add_argument("--out", type=Path, default=ROOT / "src/scflow/assets/demo_refiner")
    a = ap.parse_args(argv)
    from scflow.checkpoint import load_checkpoint, save_checkpoint

    model, cfg, meta = load_checkpoint(a.checkpoint)
    val = val_row(a.val_csv or a.checkpoint.parent / "val.csv", int(meta.step))
    extra = {
        "val": val,
        "val_data": a.val_data,
        "inference": {"cycles": a.cycles, "polish": a.polish},
        "provenance": " ".join(a.provenance_file.read_text().split()),
    }
    meta.extra = extra
    print(save_checkpoint(a.out, model, cfg, meta, extra=extra))
    det, pap = val["detector_add01"], val["paper_add01"]
    print(f"step {meta.step}: held-out detector ADD(-S)-0.1d {det:.3f}, paper {pap:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

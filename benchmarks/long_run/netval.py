"""The network alone (2 cycles, no polish) on the full validation sets: a steadier curve than training's held-out crops.

    python benchmarks/long_run/netval.py --checkpoint /work/runs/C128/last.json --name "C128 last"
    python benchmarks/long_run/netval.py --checkpoint demo --name ship

Why (session 19): training validates on 256 crops drawn with replacement from the own val split's 255 instances
(about 160 distinct), so its ADD(-S)-0.1d moves by +-0.04 between neighbouring checkpoints, and it read C128 at
step 5,500 above the ship (0.723 vs 0.707) where the full sets through the refiner put it well behind (network
alone 0.620 vs 0.692 on own val; with the polish 0.759 vs 0.798, `judge.md`). This scores every GT instance of
the own val split (276 targets) and of the pooled foreign-like val A+B (393; `judge.py`, OTHER_SETS) with one
initial-pose draw (seed 123) per protocol, as `scflow.refine` runs them, polish off so that the network's own
progress shows. ~2 minutes per checkpoint of the `cpu` preset on 2 threads (pause a training beside it:
oversubscribed OpenMP threads stall both). Rows merge into netval.json / netval.md beside this file, with the
checkpoint's step and training CPU-hours.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

HERE = Path(__file__).resolve().parent
SETS = (
    ("own val", "/work/data/demo_synth", "val"),
    ("foreign-like val A+B", "/work/data/foreign_val_ab", "test"),
)
SEED = 123


def netval(checkpoint: str, cycles: int = 2) -> dict:
    """-> {set name: {protocol: {"add_0.1d", "ar"}}}."""
    from scflow.bop.dataset import BopDataset
    from scflow.eval.api import evaluate
    from scflow.protocols import perturbed_initial_poses
    from scflow.refine import Refiner, refine_estimates

    out: dict = {}
    for name, data, split in SETS:
        ds = BopDataset(data)
        sp = ds.split(split)
        ref = Refiner.from_checkpoint(checkpoint, meshes=ds.models_dir, device="cpu", cycles=cycles, polish="none")
        for proto in ("detector", "paper"):
            rows, _ = refine_estimates(
                ref, sp, perturbed_initial_poses(sp, proto, SEED, ds.models_info), progress=False
            )
            o = evaluate(data, split, rows, vsd="auto")["overall"]
            out.setdefault(name, {})[proto] = {"add_0.1d": o["add_0.1d"], "ar": o["ar"]}
            print(name, proto, out[name][proto], flush=True)
    return out


def report(doc: dict) -> str:
    lines = [
        "# The network alone on the full validation sets (`netval.py`): 2 cycles, no polish",
        "",
        f"ADD(-S)-0.1d (BOP AR), one initial-pose draw (seed {SEED}) per protocol; own val 276 targets, foreign-like",
        "val A+B 393. Step and CPU-hours: the checkpoint's training (blank for the shipped refiner).",
        "",
        "| checkpoint | step | training CPU-h | "
        + " | ".join(f"{n} {p}" for n, *_ in SETS for p in ("detector", "paper"))
        + " |",
        "|---|---|---|" + "---|" * (2 * len(SETS)),
    ]
    for name, r in doc.items():
        cells = [
            f"{r['scores'][s][p]['add_0.1d']:.3f} ({r['scores'][s][p]['ar']:.3f})" if s in r["scores"] else "-"
            for s, *_ in SETS
            for p in ("detector", "paper")
        ]
        step = "" if r.get("step") is None else f"{r['step']:,}"
        cpu = "" if r.get("cpu_h") is None else f"{r['cpu_h']:.2f}"
        lines.append(f"| {name} | {step} | {cpu} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Checkpoints: " + "; ".join(f"{n}: `{r['checkpoint']}` ({r['hardware']})" for n, r in doc.items()),
        "",
    ]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True, help="a checkpoint .json, or demo")
    ap.add_argument("--name", required=True)
    ap.add_argument("--out", default=str(HERE / "netval"))
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    import cv2
    import torch

    from scflow.hardware import cpu_flags, describe
    from scflow.io_utils import merge_results

    torch.set_num_threads(args.threads)
    cv2.setNumThreads(1)
    step = cpu_h = None
    if args.checkpoint.endswith(".json"):
        doc = json.loads(Path(args.checkpoint).read_text())
        step, cpu_s = doc.get("step"), doc.get("extra", {}).get("cpu_s")
        if cpu_s is None:  # best.json keeps no clocks: the run's val.csv row of that step has them
            vcsv = Path(args.checkpoint).with_name("val.csv")
            rows = list(csv.DictReader(vcsv.open())) if vcsv.is_file() else []
            cpu_s = next((float(r["cpu_s"]) for r in rows if int(r["step"]) == step), None)
        cpu_h = None if cpu_s is None else cpu_s / 3600
    hw = describe()
    res = {
        "checkpoint": args.checkpoint,
        "step": step,
        "cpu_h": cpu_h,
        "scores": netval(args.checkpoint),
        "hardware": f"{hw['cpu']} ({'AVX-512' if 'avx512f' in cpu_flags() else 'AVX2'}), CPU",
    }
    print(merge_results(args.out, args.name, res, report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

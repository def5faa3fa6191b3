#!/usr/bin/env python
"""Where the initial pose error is: the BOP scores a refiner would reach by fixing one part of the pose exactly.

The demo split's GT perturbed with the paper's noise (exactly as `scflow demo`: Euler N(0,15 deg) each,
xy N(0,15 mm), z N(0,50 mm)), then, per instance, one part of the initial pose replaced by the GT's:
the rotation, the image-plane direction of the centre (x/z, y/z), the depth z along the initial ray, or
combinations. Each set is scored with `scflow eval` (BOP rules: ADD(-S)-0.1d, AR). It needs no network:
it says what a refiner must get right to pass the demo refiner's bar (ADD(-S)-0.1d >= 0.80).

    python benchmarks/error_budget.py [--data DATASET_DIR] [--split test] [--seed 123]
Writes benchmarks/results/error_budget.json and .md.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"

# (label, take rotation from GT, take the centre's direction from GT, take depth from GT)
PARTS = [
    ("initial (paper noise)", False, False, False),
    ("rotation exact", True, False, False),
    ("image-plane direction exact", False, True, False),
    ("depth exact", False, False, True),
    ("rotation + direction exact", True, True, False),
    ("direction + depth exact", False, True, True),
    ("rotation + depth exact", True, False, True),
    ("all exact (GT)", True, True, True),
]


def mix(e0, gt, rot: bool, direction: bool, depth: bool):
    """The initial estimate e0 with the chosen parts replaced by those of the GT (R, t)."""
    R = gt.R if rot else e0.R
    t_dir = np.asarray(gt.t if direction else e0.t, dtype=np.float64)
    z = float((gt.t if depth else e0.t)[2])
    t = t_dir / t_dir[2] * z  # keep the ray (x/z, y/z), set the depth along it
    return dataclasses.replace(e0, R=np.asarray(R, dtype=np.float64).copy(), t=t)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=None, help="BOP dataset with GT (default: the demo split)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--seed", type=int, default=123, help="noise seed (benchmarks/demo_refiner uses 123)")
    ap.add_argument("--out", default=str(RESULTS))
    args = ap.parse_args(argv)

    from scflow.bop.dataset import BopDataset
    from scflow.protocols import perturbed_initial_poses
    from scflow.eval.api import evaluate_detailed
    from scflow.hardware import describe
    from scflow.io_utils import write_json_atomic, write_text_atomic

    if args.data is None:
        from scflow.assets import demo_dataset_dir

        args.data = str(demo_dataset_dir())
    ds = BopDataset(Path(args.data))
    split = ds.split(args.split)
    init = perturbed_initial_poses(split, "paper", args.seed, ds.models_info)
    gts = [g for s in split.scene_ids for im in split.image_ids(s) for g in split.gt(s, im)]
    assert len(gts) == len(init)
    # translation noise in the camera frame, to state what "depth" and "direction" mean in mm
    dt = np.array([np.asarray(e.t) - np.asarray(g.t) for e, g in zip(init, gts)])
    rows = []
    for label, r, d, z in PARTS:
        est = [mix(e, g, r, d, z) for e, g in zip(init, gts)]
        res = evaluate_detailed(args.data, args.split, est)
        ov = res.report["overall"]
        ad = [row.errors["ad"] for row in res.rows if row.errors is not None]
        rows.append(
            {
                "set": label,
                "rotation_gt": r,
                "direction_gt": d,
                "depth_gt": z,
                "add_0.1d": ov.get("add_0.1d"),
                "ar": ov.get("ar"),
                "mean_add_s_mm": float(np.mean(ad)),
            }
        )
        print(
            f"{label:32s} ADD(-S)-0.1d {rows[-1]['add_0.1d']:.3f}  AR {rows[-1]['ar']:.3f}  "
            f"mean ADD(-S) {rows[-1]['mean_add_s_mm']:.1f} mm",
            flush=True,
        )
    hw = describe()
    res = {
        "data": args.data,
        "split": args.split,
        "seed": args.seed,
        "instances": len(init),
        "noise": "Euler N(0,15 deg) per axis, xy N(0,15 mm), z N(0,50 mm) (as scflow demo)",
        "mean_abs_noise_mm": {
            "x": float(np.abs(dt[:, 0]).mean()),
            "y": float(np.abs(dt[:, 1]).mean()),
            "z": float(np.abs(dt[:, 2]).mean()),
        },
        "rows": rows,
        "hardware": {k: hw.get(k) for k in ("cpu", "torch", "gpu")},
    }
    out = Path(args.out)
    write_json_atomic(out / "error_budget.json", res)
    n = res["mean_abs_noise_mm"]
    lines = [
        "# Error budget of the initial poses (what a refiner must fix)",
        "",
        f"{len(init)} instances of `{args.data}` split `{args.split}`, initial poses as `scflow demo` makes them "
        f"(seed {args.seed}; mean |noise| x {n['x']:.1f}, y {n['y']:.1f}, z {n['z']:.1f} mm). Each row replaces "
        "parts of every initial pose by the GT's and scores the set with `scflow eval` (no network involved).",
        "",
        "| parts taken from the GT | ADD(-S)-0.1d | BOP AR | mean ADD(-S) mm |",
        "|---|---|---|---|",
    ]
    lines += [f"| {r['set']} | {r['add_0.1d']:.3f} | {r['ar']:.3f} | {r['mean_add_s_mm']:.1f} |" for r in rows]
    by = {r["set"]: r["mean_add_s_mm"] for r in rows}
    one = [r["add_0.1d"] for r in rows if r["rotation_gt"] + r["direction_gt"] + r["depth_gt"] == 1]
    two = [r["add_0.1d"] for r in rows if r["rotation_gt"] + r["direction_gt"] + r["depth_gt"] == 2]
    lines += [
        "",
        f"Any one part exact gives ADD(-S)-0.1d {min(one):.2f}-{max(one):.2f}; any two give "
        f"{min(two):.2f}-{max(two):.2f}. The demo refiner's bar (0.80) needs all three nearly exact, the "
        "depth included: 0.1 d of a ~140 mm object at ~650 mm is ~2% of the depth, a scale change of about "
        "1 px at the border of the object in a 128² crop.",
        "",
        f"In mean ADD(-S), depth carries the largest share: {by['initial (paper noise)']:.1f} mm initial, "
        f"{by['depth exact']:.1f} with depth exact, but still {by['rotation + direction exact']:.1f} with "
        "rotation and direction both exact. A refiner that learns rotation and centring but not yet the scale "
        "change stays near that last figure.",
    ]
    write_text_atomic(out / "error_budget.md", "\n".join(lines) + "\n")
    print(f"wrote {out / 'error_budget.json'} and .md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

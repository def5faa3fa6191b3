"""Which part of the pose fails ADD(-S)-0.1d: each instance scored with only one part of its error kept.

For the initial and the refined poses of an `evaluate.py` work folder (init.csv, refined.csv of one protocol
and cycle count), every instance's GT pose gets only its rotation error (R_est, t_gt), only its image-plane
error (R_gt, t_gt with the estimate's x, y) or only its depth error (R_gt, t_gt with the estimate's z); the
share of instances under 0.1 d with each says what the pass rate would be if the other parts were exact.
Medians of the rotation error (deg) and |x|, |y|, |z| (mm, camera frame) beside. Each estimate is matched to
the GT instance of its object in its image with the nearest translation (the demo splits hold one instance
per object and image).

    python benchmarks/recipe/error_parts.py --data /work/data/demo_synth \
        --work benchmarks/demo_refiner/_work_detector_c2 --name own --out benchmarks/recipe/error_parts
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def parts(data: str, csv_path: Path) -> dict:
    from scflow.bop.dataset import BopDataset
    from scflow.bop.models import is_symmetric, load_models
    from scflow.bop.results import read_results_csv
    from scflow.eval.metrics import add_s

    ds = BopDataset(data)
    split, info = ds.split("test"), ds.models_info
    rows = read_results_csv(csv_path)
    meshes = load_models(ds.models_dir, sorted({r.obj_id for r in rows}))
    rot, dxyz, ok = [], [], []
    for r in rows:
        gts = [g for g in split.gt(r.scene_id, r.im_id) if g.obj_id == r.obj_id]
        t = np.asarray(r.t, np.float64).reshape(3)
        g = min(gts, key=lambda g: np.linalg.norm(np.asarray(g.t, np.float64).reshape(3) - t))
        R, Rg = np.asarray(r.R, np.float64).reshape(3, 3), np.asarray(g.R, np.float64).reshape(3, 3)
        tg = np.asarray(g.t, np.float64).reshape(3)
        rot.append(np.degrees(np.arccos(np.clip((np.trace(R @ Rg.T) - 1) / 2, -1, 1))))
        dxyz.append(np.abs(t - tg))
        v, sym, thr = (
            meshes[r.obj_id].vertices.astype(np.float64),
            is_symmetric(info[r.obj_id]),
            0.1 * info[r.obj_id].diameter,
        )
        t_xy, t_z = tg.copy(), tg.copy()
        t_xy[:2], t_z[2] = t[:2], t[2]
        ok.append(
            [
                add_s(R, t, Rg, tg, v, sym) < thr,
                add_s(R, tg, Rg, tg, v, sym) < thr,
                add_s(Rg, t_xy, Rg, tg, v, sym) < thr,
                add_s(Rg, t_z, Rg, tg, v, sym) < thr,
            ]
        )
    ok, d = np.asarray(ok, float).mean(0), np.median(np.asarray(dxyz), 0)
    return {
        "instances": len(rows),
        "pass_add_0.1d": ok[0],
        "pass_rotation_only": ok[1],
        "pass_xy_only": ok[2],
        "pass_depth_only": ok[3],
        "median_rot_deg": float(np.median(rot)),
        "median_abs_x_mm": float(d[0]),
        "median_abs_y_mm": float(d[1]),
        "median_abs_z_mm": float(d[2]),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--work", required=True, help="an evaluate.py work folder (init.csv, refined.csv)")
    ap.add_argument("--name", required=True, help="row label (e.g. own, foreign)")
    ap.add_argument("--out", default="benchmarks/recipe/error_parts", help="JSON/MD stem; rows are merged in")
    args = ap.parse_args(argv)
    from scflow.io_utils import write_json_atomic, write_text_atomic

    out = Path(args.out)
    doc = json.loads(out.with_suffix(".json").read_text()) if out.with_suffix(".json").is_file() else {}
    for which in ("init", "network", "refined"):  # network.csv: the poses before the polish, where it ran
        if which == "network" and not (Path(args.work) / "network.csv").is_file():
            continue
        doc[f"{args.name} {which}"] = {"work": args.work, **parts(args.data, Path(args.work) / f"{which}.csv")}
    write_json_atomic(out.with_suffix(".json"), doc)
    lines = [
        "# Which part of the pose fails ADD(-S)-0.1d (`error_parts.py`)",
        "",
        "Pass rate under 0.1 d with the full error, and with only one part of it kept (the rest set to the GT),",
        "over instances (`scflow eval`'s ADD(-S)-0.1d averages over objects first, so it differs a little).",
        "",
        "| split / poses | work folder | ADD(-S)-0.1d | rotation only | x, y only | depth only "
        "| median rot deg | x mm | y mm | z mm |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for k, r in doc.items():
        lines.append(
            f"| {k} | `{r['work']}` | {r['pass_add_0.1d']:.3f} | {r['pass_rotation_only']:.3f} | "
            f"{r['pass_xy_only']:.3f} | {r['pass_depth_only']:.3f} | {r['median_rot_deg']:.2f} | "
            f"{r['median_abs_x_mm']:.2f} | {r['median_abs_y_mm']:.2f} | {r['median_abs_z_mm']:.2f} |"
        )
    write_text_atomic(out.with_suffix(".md"), "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

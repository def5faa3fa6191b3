"""Where a checkpoint's network loses: its detector-protocol ADD(-S)-0.1d on the own val split (share of the 276
targets; `netval.py` reports the mean over objects) by the longer side of the object's visible box, and its
global depth bias (median refined / true depth), the network alone (2 cycles, no polish, initial-pose seed 123,
as `netval.py`).

    python benchmarks/long_run/size_depth.py demo /work/runs/C128/last.json > benchmarks/long_run/size_depth.md

Session 19: the `cpu` preset at 128 px (C128) trailed the ship most on boxes under 60 px and swung with a global
depth bias between checkpoints (README, 'Session 19'). One line of markdown table per checkpoint on stdout; ~30 s
each on two threads (pause a training beside it).
"""

from __future__ import annotations

import sys

import numpy as np

DATA, SPLIT, SEED = "/work/data/demo_synth", "val", 123
BINS = ((0, 40), (40, 60), (60, 100), (100, 200), (200, 10**9))


def main(argv: list[str]) -> int:
    import torch

    from scflow.bop.dataset import BopDataset
    from scflow.eval.api import evaluate_detailed
    from scflow.protocols import perturbed_initial_poses
    from scflow.refine import Refiner, refine_estimates

    torch.set_num_threads(2)
    ds = BopDataset(DATA)
    sp = ds.split(SPLIT)
    init = perturbed_initial_poses(sp, "detector", SEED, ds.models_info)
    box, z_true = {}, {}
    for s in sp.scene_ids:
        for im in sp.image_ids(s):
            for j, (g, info) in enumerate(zip(sp.gt(s, im), sp.gt_info(s, im))):
                box[(s, im, j)] = max(info["bbox_visib"][2:])
                z_true[(s, im, j)] = float(np.asarray(g.t).ravel()[2])
    names = " | ".join(f"box {lo}-{hi if hi < 10**9 else ''} px" for lo, hi in BINS)
    print(f"| checkpoint | all | {names} | median refined / true depth |")
    print("|---|---|" + "---|" * len(BINS) + "---|")
    for ck in argv:
        ref = Refiner.from_checkpoint(ck, meshes=ds.models_dir, device="cpu", cycles=2, polish="none")
        rows, _ = refine_estimates(ref, sp, init, progress=False)
        res = evaluate_detailed(DATA, SPLIT, rows, vsd=False)
        keys = [(r.scene_id, r.im_id, r.gt_id) for r in res.rows]
        hit = np.array([r.matched for r in res.rows], dtype=float)  # matched = correct at ADD(-S)-0.1d
        size = np.array([box[k] for k in keys])
        cells = []
        for lo, hi in BINS:
            m = (size >= lo) & (size < hi)
            cells.append(f"{hit[m].mean():.3f} ({m.sum()})" if m.any() else "-")
        ratio = np.median(
            [
                float(np.asarray(rows[r.est_id].t).ravel()[2]) / z_true[(r.scene_id, r.im_id, r.gt_id)]
                for r in res.rows
                if r.est_id is not None
            ]
        )
        print(f"| `{ck}` | {hit.mean():.3f} | " + " | ".join(cells) + f" | {ratio:.4f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))

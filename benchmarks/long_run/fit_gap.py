#!/usr/bin/env python
"""Does the network underfit or overfit? The training's own validation, run on training images.

The held-out score of the chosen recipe has stopped rising (0.699 -> 0.711 -> 0.715 over three anneals, each with
one more 2,500-image root). If more images were the lever, the network would score clearly higher on the images
it has trained on than on held-out ones (it memorises what it cannot generalise); if the score is about the same
on both, it fits its training images no better than new ones and the limit is the network (capacity, or what its
input lets it see), not the data. This script builds the training's fixed validation set (`validate.HeldOut`:
256 crops, both protocols, no augmentation, seed 20231) on the `val` split and on training roots, and scores one
checkpoint on each: ADD(-S)-0.1d, mean ADD(-S) and the flow end-point error.

    python benchmarks/long_run/fit_gap.py --checkpoint benchmarks/long_run/state_crop192_wideenc8/last.json \
        --name "M192e8 last (3,000)" --set "val=/work/data/demo_synth:val" \
        --set "train, root 1 (every anneal)=/work/data/demo_synth:train" \
        --set "train, root seed 10 (M192e8 only)=/work/data/demo_synth_seed10:train"
Writes fit_gap.json / fit_gap.md beside this file (merged by --name, atomic writes). One thread. `--n-points 200`
scores a `cpu`-preset run (1,000 model points) on the tiny lineage's metric: the same crops, its point sample.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def score(checkpoint: str, sets: list[tuple[str, str, str]], n: int = 256, n_points: int | None = None) -> dict:
    import torch

    from scflow import checkpoint as ckpt
    from scflow.bop.dataset import BopDataset
    from scflow.config import TrainConfig
    from scflow.data import build_objects, renderer_for
    from scflow.validate import HeldOut

    torch.set_num_threads(1)
    model, mcfg, meta = ckpt.load_checkpoint(checkpoint, "cpu")
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    tc = TrainConfig(**{k: v for k, v in meta.train_config.items() if k in fields})
    if n_points:  # score with another run's model-point sample (the tiny preset 200, `cpu` 1,000), same crops
        tc = dataclasses.replace(tc, n_points=n_points)
    ids = [int(i) for i in meta.object_ids]
    objects, meshes = build_objects([BopDataset(sets[0][1])], ids, n_points=tc.n_points)
    renderer = renderer_for(objects, meshes, "gl")
    out = {}
    for label, root, split in sets:
        t0 = time.perf_counter()
        held = HeldOut(root, split, objects, mcfg.crop_size, tc, n=n)
        out[label] = {"where": f"{root}/{split}", **held.evaluate(model, renderer, objects, mcfg, "cpu")}
        r = out[label]
        print(
            f"{label}: detector {r['detector_add01']:.3f} ({r['detector_add_mm']:.2f} mm,"
            f" EPE {r['detector_epe_px']:.2f} px), paper {r['paper_add01']:.3f}"
            f" ({r['paper_add_mm']:.2f} mm)  [{time.perf_counter() - t0:.0f} s]",
            flush=True,
        )
    return out


def report(results: dict) -> str:
    from scflow.hardware import describe

    hw = describe()
    lines = [
        "# Fit gap: the training's validation on held-out and on training images",
        "",
        "`benchmarks/long_run/fit_gap.py`: `validate.HeldOut` (256 crops, seed 20231, no augmentation) of each split,",
        "the network alone (the training's validation, not the shipped refiner with its polish). Detector / paper",
        "protocol ADD(-S)-0.1d, mean detector ADD(-S) and flow end-point error of the final flow. One standard error",
        "of a share of 256 crops is ~0.03 (sqrt(p (1 - p) / 256) at p = 0.3-0.7).",
        "",
        f"Machine: {hw['cpu']} ({hw['cpu_count']} cores), CPU only, torch {hw['torch']}, one thread.",
        "",
        "| checkpoint | set | detector | paper | detector mean ADD(-S) mm | flow EPE px |",
        "|---|---|---|---|---|---|",
    ]
    for name, sets in results.items():
        for label, r in sets.items():
            lines.append(
                f"| {name} | {label} | {r['detector_add01']:.3f} | {r['paper_add01']:.3f} | "
                f"{r['detector_add_mm']:.2f} | {r['detector_epe_px']:.2f} |"
            )
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--name", required=True)
    ap.add_argument("--set", action="append", required=True, help="LABEL=ROOT:SPLIT (repeatable)")
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--n-points", type=int, default=None, help="model points per object (default: the run's)")
    ap.add_argument("--out", default=str(HERE / "fit_gap"))
    a = ap.parse_args()
    sets = []
    for s in a.set:
        label, _, rest = s.partition("=")
        root, _, split = rest.rpartition(":")
        sets.append((label, root, split))
    from scflow.io_utils import merge_results

    merge_results(a.out, a.name, score(a.checkpoint, sets, a.n, a.n_points), report)


if __name__ == "__main__":
    main()

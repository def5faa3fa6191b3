"""`scflow perturb`: initial poses made from the GT of a BOP split under an evaluation protocol.

One row per GT instance of the split (scene, image, GT order), the GT perturbed with the protocol's noise
(`scflow.protocols`: `detector` = Euler N(0,5 deg) each, x/y N(0,5 mm), z N(0,20 mm); `paper` = 15 deg /
15 / 15 / 50 mm), score 1, time -1, as a BOP19 results CSV to feed `scflow refine` or a baseline. The same
dataset, protocol and seed always give the same file.
"""

from __future__ import annotations

import argparse

HELP = "write initial poses: the GT of a BOP split perturbed under an evaluation protocol (BOP19 CSV)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dataset", metavar="DATASET_DIR", help="BOP dataset root (models/, SPLIT/*/scene_gt.json)")
    p.add_argument("--split", default="test", help="split folder name (default test)")
    p.add_argument("--out", required=True, metavar="INIT.csv", help="initial poses, BOP19 results CSV")
    p.add_argument(
        "--protocol",
        default="detector",
        choices=("detector", "paper"),
        metavar="detector|paper",
        help="noise: detector = Euler N(0,5 deg), x/y N(0,5 mm), z N(0,20 mm) (default); "
        "paper = the paper's training noise 15 deg / 15 / 15 / 50 mm",
    )
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")


def run(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    from scflow.bop.dataset import BopDataset
    from scflow.bop.results import write_results_csv
    from scflow.errors import InputError
    from scflow.io_utils import check_output_file
    from scflow.protocols import perturbed_initial_poses, protocol_noise

    out = check_output_file(args.out)  # before any work: a bad path should not cost the perturbation
    protocol_noise(args.protocol)
    root = Path(args.dataset)
    if not root.is_dir():
        raise InputError(root, "dataset folder not found")
    ds = BopDataset(root)
    split = ds.split(args.split)
    # The ADD <= 1 diameter rejection needs models_info.json; without it the noise is drawn unbounded by ADD.
    info = ds.models_info if (Path(ds.models_dir) / "models_info.json").is_file() else None
    rows = perturbed_initial_poses(split, args.protocol, args.seed, info)
    if not rows:
        raise InputError(f"{root}/{args.split}", "no GT instances to perturb (scene_gt.json files are empty)")
    write_results_csv(out, rows)
    print(f"wrote {len(rows)} initial poses ({args.protocol} noise, seed {args.seed}) -> {out}", file=sys.stderr)
    return 0

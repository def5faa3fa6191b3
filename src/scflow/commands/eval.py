"""`scflow eval`: BOP19 average recall (VSD, MSSD, MSPD) and ADD(-S) accuracies of a results CSV.

Rules are the BOP toolkit's (docs/bop.md): targets from test_targets_bop19.json when present (else every
GT instance), top-inst_count estimates per object per image, greedy matching, strict thresholds,
models_eval/ when present. ADD(-S) at k*d uses the same matching with error `ad` (ADD-S for objects with
symmetries in models_info.json); overall ADD(-S) and AUC are means over objects, AR is over all targets.
"""

from __future__ import annotations

import argparse

HELP = "evaluate a BOP19 results CSV on a BOP split: BOP19 AR (VSD/MSSD/MSPD), ADD(-S), AUC, 5deg/5cm"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dataset", metavar="DATASET_DIR", help="BOP dataset root (models[_eval]/, SPLIT/*/scene_gt*.json)")
    p.add_argument("--split", default="test", help="split folder name (default test)")
    p.add_argument("--results", required=True, metavar="RESULTS.csv", help="pose estimates, BOP19 results CSV")
    p.add_argument("--out", required=True, metavar="REPORT.json", help="report: overall and per-object metrics")
    p.add_argument(
        "--errors",
        default=None,
        metavar="ERRORS.csv",
        help="per-target errors (mm, deg, px) of the estimate paired with each target "
        "(empty when unmatched; docs/bop.md)",
    )
    p.add_argument("--plots", default=None, metavar="DIR", help="write accuracy-vs-threshold PNGs here")
    p.add_argument(
        "--vsd",
        choices=("auto", "on", "off"),
        default="auto",
        help="VSD needs depth images and rendering; auto = when depth exists (default auto)",
    )
    p.add_argument("--vsd-delta", type=float, default=None, help="VSD visibility tolerance mm (default 15; 5 itodd)")
    p.add_argument("--renderer", choices=("auto", "gl", "torch"), default="auto", help="VSD renderer backend")
    p.add_argument("--device", default="cpu", help="VSD renderer device: auto | cpu | cuda[:N] (default cpu)")
    p.add_argument(
        "--symmetric-obj-ids",
        default=None,
        metavar="1,2,...",
        help="objects evaluated with ADD-S (default: those with symmetries in models_info.json)",
    )
    p.add_argument(
        "--models-subdir",
        default=None,
        metavar="NAME",
        help="evaluation models folder in DATASET_DIR (default models_eval if present, else models)",
    )
    p.add_argument("--quiet", action="store_true", help="do not print the table")
    p.add_argument("--progress", action="store_true", help="show a progress bar")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from scflow.errors import InputError
    from scflow.eval.api import evaluate
    from scflow.io_utils import check_output_file
    from scflow.runtime import resolve_device

    device = str(resolve_device(args.device))  # the VSD renderer's; one spelling for every command
    root = Path(args.dataset)
    if not root.is_dir():
        raise InputError(root, "dataset folder not found")
    if not Path(args.results).is_file():
        raise InputError(args.results, "results file not found")
    for out in (args.out, args.errors):  # before the work, not after it
        if out is not None:
            check_output_file(out)
    sym = None
    if args.symmetric_obj_ids is not None:
        try:
            sym = [int(s) for s in args.symmetric_obj_ids.split(",") if s.strip()]
        except ValueError:
            raise InputError(
                "--symmetric-obj-ids", f"expected comma-separated integers, got {args.symmetric_obj_ids!r}"
            ) from None
    vsd = {"auto": "auto", "on": True, "off": False}[args.vsd]
    evaluate(
        root,
        args.split,
        Path(args.results),
        out_json=args.out,
        errors_csv=args.errors,
        plots_dir=args.plots,
        print_table=not args.quiet,
        vsd=vsd,
        vsd_delta=args.vsd_delta,
        render_backend=args.renderer,
        device=device,
        symmetric_obj_ids=sym,
        models_subdir=args.models_subdir,
        progress=args.progress,
    )
    return 0

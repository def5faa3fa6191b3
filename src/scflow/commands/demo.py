"""`scflow demo`: refine perturbed GT poses of the shipped demo split with the demo checkpoint."""

from __future__ import annotations

import argparse

from scflow.commands import add_threads_argument

HELP = (
    "run the demo: perturb GT on the demo split (both protocols), refine, compare with the learning-free "
    "baseline, evaluate, write pictures to --out"
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="scflow_demo", metavar="DIR", help="output folder (default ./scflow_demo)")
    p.add_argument("--checkpoint", default="demo", metavar="PATH|demo", help="checkpoint (default: the demo one)")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda (default auto)")
    p.add_argument("--seed", type=int, default=0, help="seed of the initial-pose noise (default 0)")
    p.add_argument(
        "--init-noise",
        default=None,
        choices=("detector", "paper"),
        metavar="detector|paper",
        help="run one protocol's initial-pose noise only: detector = Euler N(0,5 deg), x/y N(0,5 mm), "
        "z N(0,20 mm); paper = the paper's training noise 15 deg / 15 / 15 / 50 mm (default: both, detector "
        "in --out with the pictures, paper in --out/paper_noise)",
    )
    p.add_argument("--no-baseline", action="store_true", help="skip the learning-free DIS-flow + PnP baseline's row")
    p.add_argument("--iters", type=int, default=None, help="iterations per cycle (default: the checkpoint's)")
    p.add_argument(
        "--cycles", type=int, default=None, help="refinement cycles (default: the checkpoint's recommended, else 1)"
    )
    p.add_argument(
        "--polish",
        default=None,
        choices=("none", "dis"),
        help="after the network: dis = two DIS flow + RANSAC-PnP rounds from its pose under the light fitted to "
        "the image, none = the network's pose "
        "(default: the checkpoint's recommendation; demo: dis, and the table shows the network's row too)",
    )
    p.add_argument("--no-figures", action="store_true", help="skip the pictures")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_threads_argument(p)


def run(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    from scflow.demo import format_comparison, run_demo
    from scflow.errors import InputError
    from scflow.runtime import set_threads

    set_threads(args.threads)
    if args.iters is not None and args.iters < 1:
        raise InputError("--iters", f"must be >= 1, got {args.iters}")
    if args.cycles is not None and args.cycles < 1:
        raise InputError("--cycles", f"must be >= 1, got {args.cycles}")

    def log(msg: str) -> None:
        print(msg, file=sys.stderr if msg.startswith("warning") else sys.stdout)

    protocols = [args.init_noise] if args.init_noise else ["detector", "paper"]
    results = []
    for i, proto in enumerate(protocols):
        results.append(
            run_demo(
                Path(args.out) if i == 0 else Path(args.out) / f"{proto}_noise",
                checkpoint=args.checkpoint,
                device=args.device,
                seed=args.seed,
                iters=args.iters,
                cycles=args.cycles,
                polish=args.polish,
                figures=not args.no_figures and i == 0,
                progress=not args.no_progress,
                protocol=proto,
                baseline=not args.no_baseline,
                log_table=False,
                log=log,
            )
        )
    if all(results):
        print(format_comparison(results))
    return 0

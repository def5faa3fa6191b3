"""`scflow refine`: refine a BOP19 CSV of initial poses on a BOP split and write a BOP19 CSV.

Only rgb/, scene_camera.json (per scene) and models/ are read, so a user's own images without GT work.
Each output row keeps the input row's score; `time` is the image's refinement time in seconds (the same
value on every row of an image). Unusable initial poses (NaN, behind the camera, outside the image, a few
pixels) are passed through unchanged, one warning line each plus a summary count. The output CSV appears
only when complete (atomic write); SIGINT/SIGTERM leave no partial output.
"""

from __future__ import annotations

import argparse

from scflow.commands import add_threads_argument

from scflow.commands import refine_image

HELP = (
    "refine initial poses (BOP19 CSV from any method) on a BOP split; writes a BOP19 CSV (or: one image, "
    "no BOP folder, with --image)"
)


EPILOG = """Objects: a class-agnostic checkpoint (scflow train's default; the shipped demo refiner) has one
pose head for all objects and refines any object id, also ids it was not trained on (one note line on
stderr lists them). A per-class checkpoint (scflow train --model-set class_agnostic=false) refuses ids
it was not trained on (exit 2). An id the checkpoint WAS trained on whose mesh (in --models) differs in
diameter by more than 5% from the checkpoint's record gets a warning naming the id and both diameters:
probably your own object reusing the id of a trained one.

Output: one row per input row, in input order. The score is the input row's score, unchanged
(the refiner's confidence is not written, so a method's ranking is kept). time = the image's refinement
time in seconds (its instances' share of the crop/render/network wall time, not image loading), the same
on every row of the image. Rows whose initial pose is unusable (behind the camera, outside the image,
< 100 px, NaN) are written unchanged and reported on stderr, one line each. Exit code 2 on bad input.

Sharding: the init CSV's distinct images, sorted by (scene_id, im_id), are numbered 0, 1, ...;
--shard I/N refines only the images with number % N == I and writes just their rows to --out.
Merge the shards with
  scflow refine --merge SHARD0.csv SHARD1.csv ... --out OUT.csv [--init INIT.csv]
(no DATASET_DIR needed): an image in two shards is an error; with --init the rows come out in the
init CSV's order, as one unsharded run writes them, and every init row must be covered.
Under torchrun (RANK/WORLD_SIZE set) shards are automatic: each rank writes OUT.shard-I-of-N.csv,
then rank 0 merges them into OUT.csv and removes them, e.g.
  torchrun --nproc_per_node 4 -m scflow refine DATASET_DIR --init INIT.csv --out OUT.csv
(--device auto/cuda: one GPU per rank, cuda:LOCAL_RANK)."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.epilog = EPILOG
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.add_argument(
        "dataset",
        metavar="DATASET_DIR",
        nargs="?",
        help="BOP dataset folder (needs models/ and SPLIT/*/rgb, SPLIT/*/scene_camera.json)",
    )
    p.add_argument("--split", default=None, help="split folder name, e.g. test, test_primesense (default test)")
    p.add_argument(
        "--init",
        metavar="INIT.csv",
        help="initial poses, BOP19 results CSV (required unless --merge); "
        "with --image: INIT.json, R and t in mm, or HappyPose's TWO (quaternion xyzw, t in metres)",
    )
    p.add_argument(
        "--out", required=True, metavar="OUT.csv", help="refined poses, BOP19 results CSV; with --image: OUT.json"
    )
    p.add_argument(
        "--checkpoint",
        default="demo",
        metavar="PATH|demo",
        help="checkpoint stem/.json/run folder, or a shipped name (default demo); class-agnostic "
        "checkpoints refine any object id (see Objects below)",
    )
    p.add_argument("--iters", type=int, default=None, help="iterations per cycle (default: the checkpoint's)")
    p.add_argument(
        "--cycles",
        type=int,
        default=None,
        help="re-render at the refined pose and run again C times (default: the checkpoint's recommended, else 1)",
    )
    p.add_argument(
        "--polish",
        default=None,
        choices=("none", "dis"),
        help="after the network: dis = two learning-free DIS flow + RANSAC-PnP rounds from its pose under the "
        "light fitted to the image (CPU, OpenCV), "
        "none = the network's pose (default: the checkpoint's recommendation; demo: dis)",
    )
    p.add_argument("--device", default="auto", help="auto | cpu | cuda[:N] (default auto)")
    p.add_argument("--batch-size", type=int, default=16, help="instances per network call (default 16)")
    p.add_argument(
        "--memory-mb", type=float, default=None, help="lower the batch size to fit this much memory per network call"
    )
    p.add_argument(
        "--precision",
        default="fp32",
        choices=("fp32", "bf16", "fp16"),
        help="network precision: fp32 (default), bf16 (CPUs with AMX/AVX512-BF16, or CUDA), "
        "fp16 (CUDA only); pose geometry stays float32",
    )
    p.add_argument("--channels-last", action="store_true", help="NHWC convolutions (often faster on CPU)")
    p.add_argument(
        "--compile",
        action="store_true",
        help="torch.compile the recurrent update block (faster after a compile of seconds per batch "
        "shape; falls back to eager with a warning where no compiler toolchain is available)",
    )
    p.add_argument("--models", default=None, metavar="DIR", help="models folder (default DATASET_DIR/models)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--shard",
        default=None,
        metavar="I/N|auto",
        help="refine only shard I of N (see below); auto = from torchrun's RANK/WORLD_SIZE (default)",
    )
    p.add_argument(
        "--merge",
        nargs="+",
        default=None,
        metavar="SHARD.csv",
        help="do not refine: merge these shard CSVs into --out (checked against --init if given)",
    )
    refine_image.add_arguments(p)  # --image --camera --mesh --viz: one image, no BOP folder
    p.add_argument(
        "--pixel-convention",
        choices=("opencv", "corner"),
        default=None,
        help="pixel convention of the dataset's K (default: its scflow.json, else opencv; docs/bop.md)",
    )
    add_threads_argument(p)


def run(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    from scflow.bop.dataset import BopDataset
    from scflow.bop.results import read_results_csv, write_results_csv
    from scflow.errors import InputError
    from scflow.io_utils import check_output_file
    from scflow.refine import Refiner
    from scflow.refine_bop import refine_estimates
    from scflow import shard as sh
    from scflow.runtime import set_threads

    threads = set_threads(args.threads)[0]
    if refine_image.wanted(args):
        return refine_image.run(args)
    # SIGTERM is scflow.cli's: it raises runtime.Terminated, so the atomic writers remove their temp files.
    if args.merge:
        n = sh.merge_shard_csvs(args.out, args.merge, args.init)
        print(f"merged {n} rows from {len(args.merge)} shard(s) -> {args.out}", file=sys.stderr)
        return 0
    if args.dataset is None or args.init is None:
        raise InputError("refine", "give DATASET_DIR and --init INIT.csv (or --merge SHARD.csv ...)")
    spec = sh.parse_shard(args.shard)
    root = Path(args.dataset)
    if not root.is_dir():
        raise InputError(root, "dataset folder not found")
    init = Path(args.init)
    if not init.is_file():
        raise InputError(init, "initial-pose CSV not found")
    if args.iters is not None and args.iters < 1:
        raise InputError("--iters", f"must be >= 1, got {args.iters}")
    if args.cycles is not None and args.cycles < 1:
        raise InputError("--cycles", f"must be >= 1, got {args.cycles}")
    if args.batch_size < 1:
        raise InputError("--batch-size", f"must be >= 1, got {args.batch_size}")
    estimates = read_results_csv(init)
    rows = sh.shard_rows(estimates, spec)
    out_path = sh.shard_path(args.out, spec) if spec is not None and spec.launched else Path(args.out)
    check_output_file(out_path)  # before the work: a directory or unwritable path must not cost a whole run
    dataset = BopDataset(root, pixel_convention=args.pixel_convention)
    split = dataset.split(args.split or "test")
    models = Path(args.models) if args.models else Path(dataset.models_dir)
    if not models.is_dir():
        raise InputError(models, "models folder not found")
    refiner = Refiner.from_checkpoint(
        args.checkpoint,
        meshes=models,
        device=sh.shard_device(args.device, spec),
        iters=args.iters,
        cycles=args.cycles,
        batch_size=args.batch_size,
        memory_budget_mb=args.memory_mb,
        precision=getattr(args, "precision", "fp32"),
        channels_last=getattr(args, "channels_last", False),
        compile=getattr(args, "compile", False),
        polish=getattr(args, "polish", None),
    )
    mine = [estimates[r] for r in rows] if spec is not None else estimates
    novel = refiner.check_objects([e.obj_id for e in mine], warn=lambda m: print(m, file=sys.stderr))
    if novel:
        print(
            f"note: checkpoint {args.checkpoint} was not trained on object(s) {novel}; it is class-agnostic, "
            "so it refines them as novel objects",
            file=sys.stderr,
        )
    refined, summary = refine_estimates(
        refiner, split, mine, progress=not args.no_progress, where=str(init), warn=sh.shard_warn(rows) if spec else None
    )
    write_results_csv(out_path, refined)
    merged = sh.finish_launched(args.out, spec, init) if spec is not None and spec.launched else None
    st = summary["stages_s"]
    polish = f", polish {st['polish']:.2f} s" if refiner.polish != "none" else ""
    print(
        f"refined {summary['refined']} of {summary['instances']} instances in {summary['images']} images "
        f"({summary['ms_per_object']:.1f} ms/object; crop {st['crop']:.2f} s, render {st['render']:.2f} s, "
        f"network {st['network']:.2f} s{polish}) on {refiner.device}"
        f"{f' ({threads} thread(s))' if refiner.device.type == 'cpu' else ''}"
        f"{f' (shard {spec})' if spec else ''} -> {out_path}",
        file=sys.stderr,
    )
    if merged is not None:
        print(f"merged {merged} rows of {spec.count} shards -> {args.out}", file=sys.stderr)
    if summary["passed_through"]:
        print(
            f"warning: {summary['passed_through']} instance(s) with unusable initial poses were passed "
            "through unchanged (see the warnings above)",
            file=sys.stderr,
        )
    return 0

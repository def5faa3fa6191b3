"""`scflow synth`: write a synthetic BOP split (several occluding objects per image) from a models folder."""

from __future__ import annotations

import argparse

HELP = "render a synthetic BOP dataset split (rgb, depth, masks, scene JSONs) from a BOP models folder"


def _min_max(text: str) -> tuple[int, int]:
    try:
        parts = [int(p) for p in text.split("-")]
    except ValueError:
        parts = []
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2 or not 1 <= parts[0] <= parts[1]:
        raise argparse.ArgumentTypeError(f"expected MIN-MAX with 1 <= MIN <= MAX (e.g. 3-6), got {text!r}")
    return parts[0], parts[1]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--models", required=True, metavar="MODELS_DIR", help="BOP models folder (obj_XXXXXX.ply + models_info.json)"
    )
    p.add_argument(
        "--out", required=True, metavar="DATASET_DIR", help="dataset root; the split goes to DATASET_DIR/SPLIT"
    )
    p.add_argument(
        "--split",
        default="train",
        help="split folder name, e.g. train or test (test* splits get test_targets_bop19.json)",
    )
    p.add_argument("--images", type=int, default=100, metavar="N", help="number of images (default 100)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="random seed; same seed, same bytes (default 0)")
    p.add_argument(
        "--objects-per-image", type=_min_max, default=(3, 6), metavar="MIN-MAX", help="objects per image (default 3-6)"
    )
    p.add_argument("--width", type=int, default=640, help="image width (default 640)")
    p.add_argument("--height", type=int, default=480, help="image height (default 480)")
    p.add_argument(
        "--backgrounds", default=None, metavar="DIR", help="folder of background images (default: procedural textures)"
    )
    p.add_argument("--backend", default="gl", choices=["gl", "torch", "auto"], help="renderer (default gl)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from scflow.synth import synthesize

    s = synthesize(
        args.models,
        args.out,
        split=args.split,
        n_images=args.images,
        seed=args.seed,
        objects_per_image=args.objects_per_image,
        width=args.width,
        height=args.height,
        backgrounds_dir=args.backgrounds,
        progress=not args.no_progress,
        backend=args.backend,
    )
    rate = f" ({s.images_per_s:.1f} images/s)" if s.n_written else ""
    print(f"{s.out_dir / s.split}: {s.n_written} images written, {s.n_skipped} already there{rate}")
    return 0

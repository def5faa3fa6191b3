"""`scflow refine --image`: refine the objects of one image without a BOP folder (library: scflow/single_image.py).

`commands/refine.py` adds these arguments (`add_arguments`) and hands over to `run` when --image (or any
other option of this mode) is given. Every input is checked before the network runs and both outputs are
written only when everything is done (atomically: nothing half-written)."""

from __future__ import annotations

import argparse

EPILOG = """
One image, no BOP folder (--image): give the image, its camera, the meshes and the initial poses:
  scflow refine --image IMG.png --camera camera.json --mesh mug.ply --mesh can=meshes/can.obj \\
      --init init.json --out refined.json --viz overlay.png
--camera: a JSON file {"K": [[fx,0,cx],[0,fy,cy],[0,0,1]], "resolution": [H, W]} (HappyPose's
camera_data.json; resolution optional, checked against the image) or the string fx,fy,cx,cy (pixels).
--mesh [LABEL=]PATH, once per object (PLY/OBJ/GLB in millimetres; label = file name without extension
unless given). --init: a JSON list, one entry per instance, model -> camera (OpenCV):
  [{"label": "mug", "R": [[...], [...], [...]], "t": [x, y, z]}, ...]   t in MILLIMETRES
or HappyPose's form {"label": "mug", "TWO": [[qx, qy, qz, qw], [x, y, z]]}   quaternion xyzw, translation
in METRES (converted). --out: the same list with "R", "t" (mm) refined, "R_init", "t_init", "TWO" (refined,
metres), "confidence" and "status" ("refined" or "unchanged: <reason>"). --viz: the image with contours at
the initial (red) and refined (green) poses. DATASET_DIR, --split, --models, --shard and --merge do not
apply; the checkpoint must be class-agnostic (such as the demo refiner)."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments of this mode, as a group of `scflow refine`'s parser (--init, --out, --checkpoint,
    --iters, --cycles, --device, --batch-size, --memory-mb, --precision, ... are refine's own)."""
    g = p.add_argument_group("one image, no BOP folder (see the end of this help)")
    g.add_argument(
        "--image",
        metavar="IMG",
        default=None,
        help="refine the objects of this one image (PNG/JPG); --init/--out are then JSON files",
    )
    g.add_argument(
        "--camera",
        metavar="CAM",
        default=None,
        help='with --image: camera JSON ({"K": 3x3, "resolution": [H, W]}) or \'fx,fy,cx,cy\'',
    )
    g.add_argument(
        "--mesh",
        metavar="[LABEL=]PATH",
        action="append",
        default=None,
        help="with --image: an object's mesh in mm (repeat per object; label = file stem by default)",
    )
    g.add_argument(
        "--viz",
        metavar="OVERLAY.png",
        default=None,
        help="with --image: also write the image with contours at the initial (red) and refined (green) poses",
    )
    p.epilog = (p.epilog or "") + "\n" + EPILOG


def wanted(args: argparse.Namespace) -> bool:
    """True when the command line asks for this mode (any of its options given)."""
    return any(getattr(args, k, None) is not None for k in ("image", "camera", "mesh", "viz"))


def _refuse_bop_options(args: argparse.Namespace) -> None:
    from scflow.errors import InputError

    if args.image is None:
        given = [f"--{k}" for k in ("camera", "mesh", "viz") if getattr(args, k, None) is not None]
        raise InputError(" ".join(given), "only with --image IMG (refining one image without a BOP folder)")
    if args.dataset is not None:
        raise InputError(
            args.dataset,
            "DATASET_DIR cannot be combined with --image (one image, no BOP folder): give one or the other",
        )
    for name in ("split", "models", "shard", "merge"):
        if getattr(args, name, None) is not None:
            raise InputError(f"--{name}", "does not apply to --image (one image, no BOP folder)")
    missing = [
        f"--{k} {m}"
        for k, m in (("camera", "CAM"), ("mesh", "[LABEL=]PATH"), ("init", "INIT.json"))
        if getattr(args, k, None) is None
    ]
    if missing:
        raise InputError("--image", f"also needs {', '.join(missing)}")


def _dumps(entries: list[dict]) -> str:
    """The output list, one instance per line (keys in their order)."""
    import json

    return "[\n" + ",\n".join("  " + json.dumps(e, allow_nan=False) for e in entries) + "\n]\n"


def run(args: argparse.Namespace) -> int:
    import sys
    import time
    from pathlib import Path

    from scflow import single_image as si
    from scflow.bop.images import read_rgb
    from scflow.errors import InputError
    from scflow.io_utils import check_output_file, write_text_atomic

    _refuse_bop_options(args)
    if args.iters is not None and args.iters < 1:
        raise InputError("--iters", f"must be >= 1, got {args.iters}")
    if args.cycles is not None and args.cycles < 1:
        raise InputError("--cycles", f"must be >= 1, got {args.cycles}")
    # Outputs first: a directory or unwritable path must not cost the work.
    out = check_output_file(args.out)
    viz = check_output_file(args.viz) if args.viz is not None else None
    if viz is not None and viz.resolve() == out.resolve():
        raise InputError(args.viz, "--viz and --out are the same file")
    image = read_rgb(args.image)
    K = si.parse_camera(args.camera, image.shape[:2])
    meshes = si.load_meshes(args.mesh)
    initial = si.load_initial_poses(args.init, list(meshes))
    t0 = time.perf_counter()
    refiner, ids = si.make_refiner(
        args.checkpoint,
        meshes,
        device=args.device,
        iters=args.iters,
        cycles=args.cycles,
        batch_size=args.batch_size,
        memory_budget_mb=args.memory_mb,
        precision=args.precision,
        channels_last=args.channels_last,
        compile=args.compile,
        polish=getattr(args, "polish", None),
    )
    results = si.refine_image(image, K, meshes, initial, refiner=refiner, ids=ids)
    seconds = time.perf_counter() - t0
    picture = si.overlay(refiner.renderer, image, K, ids, results) if viz is not None else None
    write_text_atomic(out, _dumps(si.results_json(results)))
    if picture is not None:
        from scflow.visualize import save_png

        save_png(viz, picture)
    for j, r in enumerate(results):
        if r["status"] != "refined":
            print(f"warning: {args.init}: entry {j + 1} ('{r['label']}'): {r['status']}", file=sys.stderr)
    n_ok = sum(r["status"] == "refined" for r in results)
    print(
        f"refined {n_ok} of {len(results)} objects of {Path(args.image).name} in {seconds:.2f} s on "
        f"{refiner.device} -> {out}" + (f", {viz}" if viz is not None else ""),
        file=sys.stderr,
    )
    return 0

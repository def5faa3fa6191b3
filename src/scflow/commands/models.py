"""`scflow models import`: turn meshes (PLY/OBJ/GLB) into a BOP models/ folder."""

from __future__ import annotations

import argparse

HELP = "manage object models (scflow models import MESH ... --out MODELS_DIR)"


def _ids(text: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--ids must be comma-separated integers, got '{text}'") from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    lo, hi = 10.0, 2000.0  # scflow.models_import.PLAUSIBLE_DIAMETER_MM (not imported: keeps --help fast)
    sub = p.add_subparsers(dest="models_command", metavar="ACTION")
    imp = sub.add_parser(
        "import",
        help="convert meshes to BOP obj_XXXXXX.ply + models_info.json (mm, centred)",
        description="Convert meshes to a BOP models/ folder: obj_XXXXXX.ply in millimetres, "
        "centred on the 3D bounding-box centre, with normals and colours/texture, plus "
        "models_info.json (merged into an existing one). Each object's id, file and diameter "
        "in mm are printed; a diameter outside 10-2000 mm is refused (unless --force) with "
        "the --scale that would fix it.",
    )
    imp.add_argument("meshes", nargs="+", metavar="MESH", help="mesh files (.ply, .obj with .mtl, .glb, ...)")
    imp.add_argument("--out", required=True, metavar="MODELS_DIR", help="output models folder")
    imp.add_argument(
        "--ids", type=_ids, default=None, metavar="1,2,...", help="object ids, one per mesh (default 1..N)"
    )
    imp.add_argument(
        "--scale",
        action="append",
        default=None,
        metavar="[NAME=]FACTOR",
        help="multiply vertices by FACTOR (1000 for meshes in metres, 10 for centimetres); "
        "NAME=FACTOR applies to the mesh of that file name (or path as typed), a bare FACTOR to "
        "every other mesh; repeatable, e.g. --scale duck.obj=50 --scale 1000",
    )
    imp.add_argument(
        "--diameter",
        action="append",
        default=None,
        metavar="[NAME=]MM",
        help="rescale the mesh to this diameter in mm instead; NAME=MM or a bare MM as for --scale "
        "(a value named for a mesh wins over a bare one of the other flag)",
    )
    imp.add_argument(
        "--force",
        action="store_true",
        help=f"accept diameters outside the plausible {lo:g}-{hi:g} mm of a tabletop object "
        "(refused by default: almost always a unit mistake)",
    )
    imp.add_argument(
        "--symmetry",
        action="append",
        default=[],
        metavar="SPEC",
        help="ID:continuous:AXIS[@ox,oy,oz] (AXIS x|y|z or ax,ay,az) or ID:discrete:16 numbers "
        "(4x4 row-major, mm) or ID:discrete:z180[,x180] (the generated group); repeatable",
    )
    p.set_defaults(_models_parser=p)


def run(args: argparse.Namespace) -> int:
    import sys

    if getattr(args, "models_command", None) != "import":
        args._models_parser.print_help()
        return 2
    from scflow.models_import import import_models

    recs = import_models(
        args.meshes,
        args.out,
        ids=args.ids,
        scale=args.scale,
        diameter=args.diameter,
        symmetries=args.symmetry,
        force=args.force,
    )
    for r in recs:
        if r.warning:
            print(r.warning, file=sys.stderr)
        info = r.info
        sym = ""
        if r.symmetry_residual_mm is not None:
            n = len(info.symmetries_discrete) + len(info.symmetries_continuous)
            sym = f", {n} symmetries (surface gap {r.symmetry_residual_mm:.2f} mm"
            sym += ": CHECK the symmetry)" if r.symmetry_residual_mm > 0.05 * info.diameter else ")"
        size = " x ".join(f"{s:.1f}" for s in info.size)
        print(
            f"obj {r.obj_id}: {r.source} -> {r.path} (scale {r.scale:g}, diameter {info.diameter:.2f} mm, "
            f"size {size} mm{sym})"
        )
    print(f"wrote {len(recs)} model(s) and {args.out}/models_info.json")
    return 0

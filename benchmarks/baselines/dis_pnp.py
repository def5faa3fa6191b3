"""Learning-free baseline, "PFA with a classical flow": render, OpenCV DIS flow, RANSAC-PnP, repeat.

For each instance and iteration: a square crop around the object's projected box at the current pose
(`--crop-scale` x the box, resized to `--crop-size`^2, intrinsics K_crop = M @ K from scflow.crop), the
object rendered there with scflow's GL renderer, OpenCV DIS optical flow (MEDIUM preset) from the grey
render to the grey real crop, the render's silhouette pixels back-projected to model points
(geometry.depth_to_object_points) and matched to render pixel + flow, mapped back to full-image pixels,
then cv2.solvePnPRansac (SOLVEPNP_ITERATIVE, useExtrinsicGuess from the current pose, 3 px, full K).
Instances with too few correspondences or inliers (or an unusable pose) keep their pose. No training,
no learned weights: what a refiner has to beat. The baseline itself is `scflow.baseline` (so that `scflow demo`
can run it beside the refiner); this file is its benchmark and command line.

The flow input (variant `robust`, the default; `plain` switches it off): DIS on a render over black
against a photo aligns the render's black silhouette edge, an edge the photo does not have. Measured at
the GT pose on the shipped demo split (48 instances): `plain` gives a mean flow of (-3.0, +1.1) crop px
and a median -5.8% apparent scale change, so PnP pushes objects away (median 13 mm). Pasting the render
over the real crop, blurring it by about the camera's blur, normalising local contrast (the render's
shading is not the photo's) and a forward-backward check bring that to -0.35% and 1.2 mm. These settings
were chosen on the shipped demo split (scflow.assets.demo_dataset_dir), not on the benchmark split.

    # refine one init CSV (e.g. from `scflow perturb`), writes a BOP19 CSV (time = seconds per image)
    python benchmarks/baselines/dis_pnp.py refine DATASET --split test --init init.csv --out refined.csv
    # the benchmark: perturb (both protocols, seed 123), refine (both variants), score initial and refined
    python benchmarks/baselines/dis_pnp.py evaluate [--data /work/data/demo_synth] [--split test]

`evaluate` writes benchmarks/baselines/results.json and results.md (CSVs and reports under --work).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2
import torch

from scflow.baseline import Params, refine_estimates  # the baseline itself; this file is its benchmark

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
DEFAULT_DATA = "/work/data/demo_synth"
PROTOCOL_NAMES = ("detector", "paper")


# --------------------------------------------------------------------------------------------- commands
def cmd_refine(args) -> int:
    from scflow.bop.dataset import BopDataset
    from scflow.bop.results import read_results_csv, write_results_csv
    from scflow.io_utils import check_output_file

    check_output_file(args.out)
    ds = BopDataset(Path(args.dataset))
    split = ds.split(args.split)
    init = read_results_csv(args.init)
    if not init:
        from scflow.errors import InputError

        raise InputError(args.init, "no pose rows to refine")
    params = replace(params_from(args), **VARIANTS[args.variant])
    refined, summary = refine_estimates(split, ds.models_dir, init, params, log=lambda m: print(m, file=sys.stderr))
    write_results_csv(args.out, refined)
    print(
        f"refined {summary['instances'] - summary['passed_through']} of {summary['instances']} instances in "
        f"{summary['images']} images ({summary['ms_per_object']:.1f} ms/object median) -> {args.out}",
        file=sys.stderr,
    )
    return 0


def _metrics(report: dict) -> dict:
    ov = report.get("overall", {})
    return {
        "add_0.1d": ov.get("add_0.1d"),
        "ar": ov.get("ar"),
        "ar_vsd": ov.get("ar_vsd"),
        "ar_mssd": ov.get("ar_mssd"),
        "ar_mspd": ov.get("ar_mspd"),
    }


def git_commit() -> tuple[str | None, bool | None]:
    """(HEAD commit, whether the work tree has uncommitted changes), None where git cannot tell."""
    try:
        head = (
            subprocess.run(
                ["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, timeout=30
            ).stdout.strip()
            or None
        )
        if head is None and os.environ.get("SCFLOW_COMMIT"):  # a clean snapshot has no .git (test_eval.sh)
            return os.environ["SCFLOW_COMMIT"], False
        dirty = (
            subprocess.run(
                ["git", "status", "--porcelain"], cwd=REPO, capture_output=True, text=True, timeout=60
            ).stdout.strip()
            != ""
        )
        return head, dirty
    except (OSError, subprocess.SubprocessError):
        return None, None


SOURCES = ("baseline", "crop", "refine", "geometry", "render.gl", "render.base", "protocols", "eval.api", "eval.bop19")


def source_digests() -> dict[str, str]:
    """sha256 (first 16 hex) of the scflow modules this benchmark runs, as files on disk now. Taken after
    importing them and again at the end: a difference means the files changed during the run (another
    process editing the tree), so the loaded code may not be what the digest names."""
    import hashlib
    import importlib

    out = {}
    for name in SOURCES:
        mod = importlib.import_module(f"scflow.{name}")
        out[name] = hashlib.sha256(Path(mod.__file__).read_bytes()).hexdigest()[:16]
    return out


VARIANTS = {
    # The default: the flow input made robust to what a render does not share with a photo (see flow_pair).
    "robust": {},
    # The recipe as first written: grey render on black vs grey real crop, no blur / normalisation / check.
    "plain": {"background": "black", "render_blur_px": 0.0, "lcn_sigma": 0.0, "fb_px": 0.0},
}


def cmd_evaluate(args) -> int:
    from scflow.bop.dataset import BopDataset
    from scflow.bop.results import read_results_csv, write_results_csv
    from scflow.cli import main as scflow_main
    from scflow.errors import InputError
    from scflow.eval.api import evaluate
    from scflow.hardware import describe
    from scflow.io_utils import write_json_atomic, write_text_atomic
    from scflow.protocols import PROTOCOLS

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    # Mesa's llvmpipe rasterises with one thread per core unless told; read when the GL context is made.
    os.environ.setdefault("LP_NUM_THREADS", "1")
    import scflow

    digests = source_digests()
    data, work, out = Path(args.data), Path(args.work), Path(args.out)
    variants = [v for v in args.variants.split(",") if v]
    for v in variants:
        if v not in VARIANTS:
            raise InputError("--variants", f"unknown variant {v!r} (known: {', '.join(VARIANTS)})")
    ds = BopDataset(data)
    split = ds.split(args.split)
    base = params_from(args)
    runs = []
    for proto in args.protocols.split(","):
        init_csv = work / f"{proto}_init.csv"
        code = scflow_main(
            [
                "perturb",
                str(data),
                "--split",
                args.split,
                "--out",
                str(init_csv),
                "--protocol",
                proto,
                "--seed",
                str(args.seed),
            ]
        )
        if code != 0:
            return code
        init = read_results_csv(init_csv)
        rep0 = _metrics(evaluate(data, args.split, init, out_json=work / f"{proto}_report_init.json"))
        for var in variants:
            params = replace(base, **VARIANTS[var])
            t0 = time.perf_counter()
            refined, summary = refine_estimates(
                split, ds.models_dir, init, params, log=lambda m: print(m, file=sys.stderr)
            )
            wall = time.perf_counter() - t0
            write_results_csv(work / f"{proto}_{var}_refined.csv", refined)
            rep1 = _metrics(evaluate(data, args.split, refined, out_json=work / f"{proto}_{var}_report_refined.json"))
            run = {
                "protocol": proto,
                "variant": var,
                "params": vars(params),
                "noise": dict(zip(("rot_std_deg", "xy_std_mm", "z_std_mm"), PROTOCOLS[proto])),
                "initial": rep0,
                "refined": rep1,
                **summary,
                "refine_wall_s": wall,
            }
            runs.append(run)
            print(
                f"{proto} / {var}: ADD(-S)-0.1d {rep0['add_0.1d']:.3f} -> {rep1['add_0.1d']:.3f}, "
                f"AR {rep0['ar']:.3f} -> {rep1['ar']:.3f}, {run['ms_per_object']:.1f} ms/object",
                flush=True,
            )
    commit, dirty = git_commit()
    changed = source_digests() != digests
    if changed:
        print(
            "warning: scflow source files changed during the run; the numbers may not match the digests",
            file=sys.stderr,
        )
    res = {
        "method": "DIS optical flow (OpenCV, MEDIUM) + RANSAC-PnP (iterative, extrinsic guess), learning-free",
        "data": str(data),
        "split": args.split,
        "seed": args.seed,
        "params": vars(base),
        "variants": {v: VARIANTS[v] for v in variants},
        "runs": runs,
        "hardware": describe(),
        "commit": commit,
        "uncommitted_changes": dirty,
        "lp_num_threads": os.environ.get("LP_NUM_THREADS"),
        "scflow_package": str(Path(scflow.__file__).parent),
        "source_sha256": digests,
        "sources_changed_during_run": changed,
        "note": args.note,
        "command": " ".join(["python", os.path.relpath(__file__, REPO), *sys.argv[1:]]),
    }
    write_json_atomic(out / "results.json", res)
    write_text_atomic(out / "results.md", format_md(res))
    print(f"wrote {out / 'results.json'} and results.md")
    return 0


def format_md(res: dict) -> str:
    def f3(v):
        return "n/a" if v is None else f"{v:.3f}"

    hw = res["hardware"]
    p = res["params"]
    lines = [
        f"# Learning-free baseline: DIS flow + RANSAC-PnP on {res['data']} ({res['split']})",
        "",
        f"{res['method']}: {p['iters']} iterations, crop {p['crop_size']}^2 at {p['crop_scale']}x the "
        f"projected box, PnP {p['reproj_px']:g} px / {p['ransac_iters']} RANSAC iterations / <= "
        f"{p['max_points']} correspondences. Initial poses: `scflow perturb --seed {res['seed']}` "
        "under each protocol (scflow/protocols.py). Scores: `scflow.eval.api.evaluate` (BOP19 rules).",
        "",
        "Variants: `robust` (default) pastes the render over the real crop, blurs it by "
        f"{p['render_blur_px']:g} image px, normalises both images' local contrast (sigma {p['lcn_sigma']:g} px) "
        f"and keeps only pixels passing a {p['fb_px']:g} px forward-backward check; `plain` is grey render "
        "on black vs grey real crop with none of these.",
        "",
        "| protocol | noise (deg / xy mm / z mm) | variant | instances | ADD(-S)-0.1d initial | refined | "
        "AR initial | refined | ms/object wall (median over images) | ms/object CPU |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["runs"]:
        n = r["noise"]
        lines.append(
            f"| {r['protocol']} | {n['rot_std_deg']:g} / {n['xy_std_mm']:g} / {n['z_std_mm']:g} | "
            f"{r['variant']} | {r['instances']} | {f3(r['initial']['add_0.1d'])} | "
            f"{f3(r['refined']['add_0.1d'])} | {f3(r['initial']['ar'])} | {f3(r['refined']['ar'])} | "
            f"{r['ms_per_object']:.1f} | {r['cpu_ms_per_object']:.1f} |"
        )
    lines += ["", "AR components, initial -> refined:", ""]
    for r in res["runs"]:
        a, b = r["initial"], r["refined"]
        lines.append(
            f"- {r['protocol']} / {r['variant']}: "
            + ", ".join(f"{k[3:].upper()} {f3(a[k])} -> {f3(b[k])}" for k in ("ar_vsd", "ar_mssd", "ar_mspd"))
        )
    lines += [
        "",
        "Timing: wall time per image of crop + render + DIS + PnP (image loading excluded), divided by "
        "its instances; median over the images, after one untimed warm-up image, in the same process, "
        "one thread for torch, OpenCV and Mesa's llvmpipe (LP_NUM_THREADS=1); CPU = the process's CPU time "
        "over the same span (the machine was shared with other jobs, see the load average, so wall time "
        "overstates the cost).",
        "",
        f"Hardware: {hw.get('cpu')}, {hw.get('cpu_count')} cores, torch {hw.get('torch')}, "
        f"OpenCV {hw.get('opencv')}, GPU {hw.get('gpu')}, load average at the end {hw.get('load_average')}.",
        "",
        f"Commit: {res['commit']}{' (with uncommitted changes)' if res.get('uncommitted_changes') else ''}.",
        "",
        f"Command: `{res['command']}`",
        "",
    ]
    if res.get("note"):
        lines += [f"Note: {res['note']}", ""]
    return "\n".join(lines)


def params_from(args) -> Params:
    from scflow.errors import InputError

    if args.iters < 1:
        raise InputError("--iters", f"must be >= 1, got {args.iters}")
    if args.crop_size < 16:
        raise InputError("--crop-size", f"must be >= 16, got {args.crop_size}")
    return Params(iters=args.iters, crop_size=args.crop_size, crop_scale=args.crop_scale, max_points=args.max_points)


def main(argv: list[str] | None = None) -> int:
    from scflow.errors import ScflowError

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("refine", help="refine an init CSV on a BOP split")
    r.add_argument("dataset", metavar="DATASET_DIR")
    r.add_argument("--split", default="test")
    r.add_argument("--init", required=True, metavar="INIT.csv")
    r.add_argument("--out", required=True, metavar="OUT.csv")
    r.add_argument("--variant", default="robust", choices=tuple(VARIANTS), help="flow input (default robust)")
    e = sub.add_parser("evaluate", help="perturb under both protocols, refine, score, write results.json/md")
    e.add_argument("--data", default=DEFAULT_DATA)
    e.add_argument("--split", default="test")
    e.add_argument("--seed", type=int, default=123, help="perturbation seed (default 123)")
    e.add_argument("--protocols", default=",".join(PROTOCOL_NAMES))
    e.add_argument("--variants", default="robust,plain", help="flow-input variants to run (robust, plain)")
    e.add_argument("--work", default=str(HERE / "work"), help="init/refined CSVs and reports (default ./work)")
    e.add_argument("--out", default=str(HERE), help="folder of results.json / results.md")
    e.add_argument("--note", default=None, help="a line of provenance for results.json / .md")
    for p in (r, e):
        p.add_argument("--iters", type=int, default=3, help="render-flow-PnP iterations (default 3)")
        p.add_argument("--crop-size", type=int, default=256)
        p.add_argument("--crop-scale", type=float, default=1.2)
        p.add_argument("--max-points", type=int, default=2000, help="correspondences per PnP (random subset)")
    args = ap.parse_args(argv)
    try:
        return cmd_refine(args) if args.cmd == "refine" else cmd_evaluate(args)
    except ScflowError as err:
        print(f"dis_pnp: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())

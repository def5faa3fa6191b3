"""Why scflow polishes the network's pose, and how the polish's settings were chosen (`scflow.polish`).

Two measurements, both with the shipped demo refiner (network weights as shipped, its 2 cycles):

- `fixed_point`: every GT instance of a split (up to --limit) is given to the refiner AT its GT pose. A refiner
  that is precise stays there. The error along the camera ray after each cycle (mean = bias, std = precision)
  and after the polish, per object.
- `choose`: the polish's settings, chosen on the `val` split of the own data (never on a test split): the
  network refines the detector-protocol initial poses (seed 123) once, then each candidate `Params` polishes
  those poses; ADD(-S)-0.1d, AR, ADD(-S)-0.05d and CPU ms per object of each (--only NAME;NAME runs a subset
  and merges it into the recorded table). With --name, --split and --seeds the same on another validation set,
  e.g. the foreign-like one made by `benchmarks/foreign_split/make_split.py --seed 8` (never a test split),
  as the mean over several initial-pose draws.
- `cycles`: on the same `val` split (or, with --name/--split/--seeds, another validation set), both protocols,
  1-3 network cycles each without and with the polish (the shipped settings): how many cycles the polished
  refiner should run.

    python benchmarks/polish/polish_eval.py fixed_point --data /work/data/demo_synth --name own
    python benchmarks/polish/polish_eval.py fixed_point --data /work/data/foreign --name foreign
    python benchmarks/polish/polish_eval.py choose --data /work/data/demo_synth
    python benchmarks/polish/polish_eval.py choose --data /work/data/foreign_val --split test \
        --name foreign_val --seeds 123,124 --only "NAME;NAME"
    python benchmarks/polish/polish_eval.py cycles --data /work/data/demo_synth
    python benchmarks/polish/polish_eval.py cycles --data /work/data/foreign_val --split test \
        --name foreign_val --seeds 123,124

Results merge into benchmarks/polish/results.json and .md (written atomically). The test-split numbers
(network alone and polished, both protocols) are those of benchmarks/demo_refiner/evaluate.py.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
_SHIPPED = {"fb_px": 1.0, "fit_light": True, "iters": 2, "occlusion": True}  # session 12's; now + min_box_px 60
CANDIDATES = {  # name -> scflow.baseline.Params overrides (iters is 1 unless named)
    "baseline settings, 1 round": {},
    "2 rounds": {"iters": 2},
    "crop 320": {"crop_size": 320},
    "crop 384": {"crop_size": 384},
    "crop 448": {"crop_size": 448},
    "crop scale 1.1": {"crop_scale": 1.1},
    "crop 320, scale 1.1": {"crop_size": 320, "crop_scale": 1.1},
    "reprojection 2 px": {"reproj_px": 2.0},
    "render blur 0.5 px": {"render_blur_px": 0.5},
    "forward-backward 1 px": {"fb_px": 1.0},
    "forward-backward 0.5 px": {"fb_px": 0.5},
    "forward-backward 1 px, crop 320": {"fb_px": 1.0, "crop_size": 320},
    "baseline settings, RANSAC seed 1": {"seed": 1},
    "forward-backward 1 px, RANSAC seed 1": {"fb_px": 1.0, "seed": 1},
    # session 10: the render under the light fitted to the image (scflow.shading), 1 px check
    "fitted light, 1 round": {"fb_px": 1.0, "fit_light": True},
    "fitted light, 2 rounds": {"fb_px": 1.0, "fit_light": True, "iters": 2},
    "fitted light, 3 rounds": {"fb_px": 1.0, "fit_light": True, "iters": 3},
    "fitted light, 2 rounds, render blur 0.7 px": {"fb_px": 1.0, "fit_light": True, "iters": 2, "render_blur_px": 0.7},
    "fitted light, 2 rounds, render blur 1.3 px": {"fb_px": 1.0, "fit_light": True, "iters": 2, "render_blur_px": 1.3},
    # session 11: the other instances of the image, rendered at their current poses, hide what they cover
    "fitted light, 2 rounds, occlusion": {"fb_px": 1.0, "fit_light": True, "iters": 2, "occlusion": True},
    "fitted light, 2 rounds, occlusion 5 mm": {
        "fb_px": 1.0,
        "fit_light": True,
        "iters": 2,
        "occlusion": True,
        "occlusion_mm": 5.0,
    },
    "fitted light, 2 rounds, occlusion 20 mm": {
        "fb_px": 1.0,
        "fit_light": True,
        "iters": 2,
        "occlusion": True,
        "occlusion_mm": 20.0,
    },
    # session 12: RANSAC's subsample seeded per instance (from its correspondences; the runs above drew from one
    # stream shared by all instances), then variance reduction: LM on all correspondences, several draws
    "shipped (occlusion), RANSAC seed 1": {**_SHIPPED, "seed": 1},
    "shipped, refit on all": {**_SHIPPED, "refit_all": True},
    "shipped, refit on all, RANSAC seed 1": {**_SHIPPED, "refit_all": True, "seed": 1},
    "shipped, 3 draws": {**_SHIPPED, "draws": 3},
    "shipped, 3 draws, refit on all": {**_SHIPPED, "draws": 3, "refit_all": True},
    "shipped, all points": {**_SHIPPED, "max_points": 10**6},
    # session 13: an instance whose projected box is under X px keeps the network's pose (shipped: 60)
    "shipped, box gate 50 px": {**_SHIPPED, "min_box_px": 50.0},
    "shipped, box gate 60 px": {**_SHIPPED, "min_box_px": 60.0},
    "shipped, box gate 70 px": {**_SHIPPED, "min_box_px": 70.0},
}


def gt_rows(split, limit: int | None):
    from scflow.bop.results import PoseEstimate

    rows = [
        PoseEstimate(scene_id=s, im_id=im, obj_id=g.obj_id, score=1.0, R=np.asarray(g.R), t=np.asarray(g.t), time=-1)
        for s in split.scene_ids
        for im in split.image_ids(s)
        for g in split.gt(s, im)
    ]
    return rows[:: max(1, len(rows) // limit)] if limit else rows


def fixed_point(args) -> dict:
    from scflow.bop.dataset import BopDataset
    from scflow.polish import Polisher
    from scflow.refine import Refiner, refine_estimates

    ds = BopDataset(args.data)
    split = ds.split("test")
    rows = gt_rows(split, args.limit)
    ref = Refiner.from_checkpoint(args.checkpoint, meshes=ds.models_dir, device="cpu", polish="none")
    _, summ = refine_estimates(ref, split, rows, progress=False, keep_iterations=True)
    last = torch.from_numpy(np.stack([summ["iter_poses"][i][-1] for i in range(len(rows))]))
    keys = sorted({(r.scene_id, r.im_id) for r in rows})
    images = [torch.from_numpy(split.rgb(*k)).permute(2, 0, 1).float() / 255.0 for k in keys]
    K = torch.stack([torch.as_tensor(np.asarray(split.camera(*k)[0], np.float64)) for k in keys])
    index = torch.tensor([keys.index((r.scene_id, r.im_id)) for r in rows])
    ids = [int(r.obj_id) for r in rows]
    pol = Polisher(ref.renderer, ref.points)(images, K, ids, last, index, list(range(len(rows))))
    it = summ["iter_poses"]
    stages = {
        "network, cycle 1": np.stack([it[i][ref.iters - 1][:3, 3] for i in range(len(rows))]),
        f"network, cycle {ref.cycles}": last[:, :3, 3].numpy(),
        "network + polish": pol[:, :3, 3].numpy(),
    }
    t_gt = np.stack([np.asarray(r.t, np.float64).reshape(3) for r in rows])
    ray = t_gt / np.linalg.norm(t_gt, axis=1, keepdims=True)
    out: dict = {"instances": len(rows), "per_object": {}, "all": {}}

    def stats(e: np.ndarray) -> dict:
        a = np.abs(e)
        return {
            "mean_mm": float(e.mean()),
            "median_abs_mm": float(np.median(a)),
            "p90_abs_mm": float(np.percentile(a, 90)),
            "std_mm": float(e.std()),
        }

    for name, t in stages.items():
        e = ((t - t_gt) * ray).sum(1)
        out["all"][name] = stats(e)
        for o in sorted(set(ids)):
            m = np.array(ids) == o
            out["per_object"].setdefault(str(o), {"n": int(m.sum())})[name] = stats(e[m])
    return out


def _mean(scores: list[dict]) -> dict:
    """The per-key mean of several initial-pose draws' scores."""
    return {k: float(np.mean([x[k] for x in scores])) for k in scores[0]}


def choose(args) -> dict:
    from scflow.baseline import Params
    from scflow.baseline import refine_estimates as dis_pnp
    from scflow.bop.dataset import BopDataset
    from scflow.eval.api import evaluate
    from scflow.protocols import perturbed_initial_poses
    from scflow.refine import Refiner, refine_estimates

    ds = BopDataset(args.data)
    split = ds.split(args.split)
    seeds = [int(x) for x in args.seeds.split(",")]

    def score(rows) -> dict:
        o = evaluate(args.data, args.split, rows, vsd="auto")["overall"]
        return {k: o[k] for k in ("add_0.1d", "add_0.05d", "ar")}

    ref = Refiner.from_checkpoint(args.checkpoint, meshes=ds.models_dir, device="cpu", polish="none")
    inits = [perturbed_initial_poses(split, "detector", seed, ds.models_info) for seed in seeds]
    nets = [refine_estimates(ref, split, init, progress=False)[0] for init in inits]
    res = {
        "instances": len(inits[0]),
        "split": args.split,
        "seeds": seeds,
        "initial": _mean([score(x) for x in inits]),
        "network": _mean([score(x) for x in nets]),
        "candidates": {},
    }
    for name, kw in CANDIDATES.items():
        if args.only and name not in args.only.split(";"):
            continue
        params = dataclasses.replace(Params(iters=1), **kw)
        per_seed, ms = [], []
        for net in nets:
            rows, s = dis_pnp(split, ds.models_dir, net, params, log=lambda *a, **k: None)
            per_seed.append(score(rows))
            ms.append(s["cpu_ms_per_object"])
        res["candidates"][name] = {
            **_mean(per_seed),
            "params": kw,
            "cpu_ms_per_object": float(np.mean(ms)),
            "network_add_0.1d": res["network"]["add_0.1d"],  # rows merged from other runs may polish another
        }
        if len(seeds) > 1:
            res["candidates"][name]["per_seed_add_0.1d"] = [x["add_0.1d"] for x in per_seed]
        print(name, res["candidates"][name], flush=True)
    return res


def cycles(args) -> dict:
    from scflow.bop.dataset import BopDataset
    from scflow.eval.api import evaluate
    from scflow.protocols import perturbed_initial_poses
    from scflow.refine import Refiner, refine_estimates

    ds = BopDataset(args.data)
    split = ds.split(args.split)
    seeds = [int(x) for x in args.seeds.split(",")]
    res: dict = {"runs": {}, "split": args.split, "seeds": seeds}
    for proto in ("detector", "paper"):
        inits = [perturbed_initial_poses(split, proto, seed, ds.models_info) for seed in seeds]
        res["instances"] = len(inits[0])
        for c in (1, 2, 3):
            for polish in ("none", "dis"):
                ref = Refiner.from_checkpoint(
                    args.checkpoint, meshes=ds.models_dir, device="cpu", cycles=c, polish=polish
                )
                scores = []
                for init in inits:
                    rows, _ = refine_estimates(ref, split, init, progress=False)
                    o = evaluate(args.data, args.split, rows, vsd="auto")["overall"]
                    scores.append({k: o[k] for k in ("add_0.1d", "add_0.05d", "ar")})
                res["runs"][f"{proto}|{c}|{polish}"] = _mean(scores)
                print(proto, c, polish, res["runs"][f"{proto}|{c}|{polish}"], flush=True)
    return res


def _cell(v: dict) -> str:
    return f"{v['mean_mm']:+.1f} / {v['median_abs_mm']:.1f} / {v['p90_abs_mm']:.1f}"


def _where(key: str, c: dict) -> tuple[str, str]:
    """A `choose` / `cycles` entry's split and initial-pose draws, as the report's headings name them: the bare
    key is the own data's val split, "KIND NAME" another validation set."""
    name = key.partition(" ")[2]
    where = f"`{name}` ({c['split']} split, a validation set)" if name else "the own data's `val` split"
    seeds = c.get("seeds", [123])
    if len(seeds) == 1:
        return where, f"seed {seeds[0]}"
    return where, f"seeds {', '.join(map(str, seeds))}: the mean over the draws"


def report(doc: dict) -> str:
    from scflow.polish import POLISH_PARAMS

    lines = ["# The polish stage (`scflow.polish`): why, and its settings (`polish_eval.py`)", ""]
    for name, r in doc.items():
        if name.startswith(("choose", "cycles")):
            continue
        lines += [
            f"## Started at the GT pose: {name} ({r['instances']} instances; {r['hardware']['cpu']}, CPU)",
            "",
            "Error along the camera ray (mm, + = too far), per object: mean (bias) / median |error| / 90th "
            "percentile of |error|.",
            "",
            "| object | n | " + " | ".join(r["all"]) + " |",
            "|---|---|" + "---|" * len(r["all"]),
        ]
        for o, v in r["per_object"].items():
            cells = " | ".join(_cell(v[s]) for s in r["all"])
            lines.append(f"| {o} | {v['n']} | {cells} |")
        cells = " | ".join(_cell(a) for a in r["all"].values())
        lines += [f"| all | {r['instances']} | {cells} |", ""]
    for key, c in doc.items():
        if not key.startswith("choose"):
            continue
        where, draws = _where(key, c)
        lines += [
            f"## Settings, chosen on {where} ({c['instances']} instances, detector protocol, {draws}; "
            f"{c['hardware']['cpu']}, CPU)",
            "",
            f"Initial {c['initial']['add_0.1d']:.3f} (AR {c['initial']['ar']:.3f}); the network alone "
            f"{c['network']['add_0.1d']:.3f} (AR {c['network']['ar']:.3f}, "
            f"ADD(-S)-0.05d {c['network']['add_0.05d']:.3f}).",
            "",
            "The network each row polished: its own ADD(-S)-0.1d in the first column (the shipped network changed"
            " between sessions; compare rows that polish the same network).",
            "",
            "| network alone | polish | ADD(-S)-0.1d | AR | ADD(-S)-0.05d | CPU ms/object |",
            "|---|---|---|---|---|---|",
        ]
        for name, v in c["candidates"].items():
            per = v.get("per_seed_add_0.1d")
            each = f" ({' / '.join(f'{x:.3f}' for x in per)})" if per else ""
            lines.append(
                f"| {v['network_add_0.1d']:.3f} | {name} | {v['add_0.1d']:.3f}{each} | {v['ar']:.3f} | "
                f"{v['add_0.05d']:.3f} | {v['cpu_ms_per_object']:.0f} |"
            )
        lines += ["", f"Shipped (`scflow.polish.POLISH_PARAMS`): {dataclasses.asdict(POLISH_PARAMS)}.", ""]
    for key, c in doc.items():
        if not key.startswith("cycles"):
            continue
        where, draws = _where(key, c)
        lines += [
            f"## Network cycles before the polish, on {where} ({c['instances']} instances per protocol, {draws}; "
            f"{c['hardware']['cpu']}, CPU)",
            "",
            "ADD(-S)-0.1d (BOP AR); the polish is the one shipped when the table was written.",
            "",
            "| protocol | cycles | network alone | network + polish |",
            "|---|---|---|---|",
        ]
        for run, v in c["runs"].items():
            proto, cyc, polish = run.split("|")
            if polish == "none":
                w = c["runs"][f"{proto}|{cyc}|dis"]
                lines.append(
                    f"| {proto} | {cyc} | {v['add_0.1d']:.3f} ({v['ar']:.3f}) | {w['add_0.1d']:.3f} ({w['ar']:.3f}) |"
                )
        lines.append("")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("fixed_point", "choose", "cycles"))
    ap.add_argument("--data", required=True)
    ap.add_argument("--name", default=None, help="row name of fixed_point (e.g. own, foreign)")
    ap.add_argument("--checkpoint", default="demo")
    ap.add_argument("--limit", type=int, default=140, help="fixed_point: about this many GT instances")
    ap.add_argument("--only", default=None, help="choose: candidate names separated by ';'")
    ap.add_argument("--split", default="val", help="choose / cycles: the split to choose on (a validation set)")
    ap.add_argument("--seeds", default="123", help="choose / cycles: initial-pose noise seeds, e.g. 123,124")
    ap.add_argument("--out", default=str(HERE / "results"))
    args = ap.parse_args(argv)
    import cv2

    from scflow.hardware import describe
    from scflow.io_utils import write_json_atomic, write_text_atomic

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    t0 = time.time()
    res = {"fixed_point": fixed_point, "choose": choose, "cycles": cycles}[args.what](args)
    res.update(wall_s=time.time() - t0, hardware=describe(), data=args.data, checkpoint=args.checkpoint)
    out = Path(args.out)
    doc = json.loads(out.with_suffix(".json").read_text()) if out.with_suffix(".json").is_file() else {}
    key = args.what if args.what != "fixed_point" else (args.name or Path(args.data).name)
    if args.what in ("choose", "cycles") and args.name:  # another validation set (e.g. the foreign-like one)
        key = f"{args.what} {args.name}"
    if args.what == "choose" and args.only and key in doc:  # a subset: merge into the earlier candidates
        res["candidates"] = {**doc[key]["candidates"], **res["candidates"]}
    doc[key] = res
    write_json_atomic(out.with_suffix(".json"), doc)
    write_text_atomic(out.with_suffix(".md"), report(doc))
    print(report(doc))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

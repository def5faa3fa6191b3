"""Regressor vs Gauss-Newton vs RANSAC-PnP on one trained network's flow, and where the pose error is left.

Issue 14 item 7 asks for regressor vs PnP vs Gauss-Newton pose. Training each from scratch costs hours; this
benchmark asks the cheaper question first: given the flow of a trained regressor checkpoint (default: the
shipped demo refiner), does solving the pose from that flow beat the learned pose head? Each variant is the
same weights with another `pose` step (model/pose_step.py) at inference, plus one hybrid that is not in the
library ("split": rotation and line of sight from a Gauss-Newton solve on the flow, depth from the
regressor). For every variant the medians of the rotation error and of |x|, |y|, |z| (mm, camera frame)
before and after say which part of the pose each one corrects.

    python benchmarks/recipe/pose_steps.py --out benchmarks/recipe --splits own,foreign

`own` is the demo objects' synthetic test split (/work/data/demo_synth, built by long_run/run.sh),
`foreign` the pyrender-over-photographs split (benchmarks/foreign_split/make_split.py). Detector protocol,
one cycle, one torch thread, CPU.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import hashlib
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

SPLITS = {"own": "/work/data/demo_synth", "foreign": "/work/data/foreign"}
VARIANTS = ("regressor", "gn", "pnp", "split")


def variant_checkpoint(src: str, pose: str, tmp: Path) -> str:
    """The checkpoint `src` (a stem, run folder's `best`/`last`, or the shipped `demo`) with ModelConfig.pose
    replaced; the pose head's weights are dropped for gn / pnp, which build none."""
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    from scflow.checkpoint import _named_checkpoint, read_checkpoint_json

    named = _named_checkpoint(src) if "/" not in src else None
    stem, doc = read_checkpoint_json(named or src)
    weights = stem.with_name(stem.name + ".safetensors")
    with safe_open(str(weights), "pt") as f:
        meta = f.metadata()
    tensors = {
        k: v for k, v in load_file(str(weights)).items() if pose == "regressor" or not k.startswith("pose_head.")
    }
    doc["model_config"]["pose"] = pose
    out = tmp / f"v_{pose}"
    save_file(tensors, f"{out}.safetensors", metadata=meta)
    doc["sha256"] = hashlib.sha256(Path(f"{out}.safetensors").read_bytes()).hexdigest()
    Path(f"{out}.json").write_text(json.dumps(doc))
    return str(out)


@contextlib.contextmanager
def split_step():
    """While active, `pose="regressor"` models are built with the "split" hybrid (rotation and line of sight
    from Gauss-Newton on the flow, depth from the regressor): a benchmark-only patch of pose_step_for."""
    import scflow.model.scflow as S
    from scflow.geometry import make_pose
    from scflow.model.pose_step import GaussNewtonStep

    orig = S.pose_step_for

    class Split:
        needs_full_flow = False

        def __init__(self, reg, gn):
            self.reg, self.gn = reg, gn

        def start(self, frame):
            return self.gn.start(frame)

        def __call__(self, frame, it, T):
            Tr, Tg = self.reg(frame, it, T), self.gn(frame, it, T)
            tg = Tg[:, :3, 3]
            return make_pose(Tg[:, :3, :3], tg * (Tr[:, 2:3, 3] / tg[:, 2:3]))

    S.pose_step_for = lambda cfg, head: Split(
        orig(cfg, head), GaussNewtonStep(cfg.gn_steps, cfg.gn_huber_px, cfg.pnp_min_points)
    )
    try:
        yield
    finally:
        S.pose_step_for = orig


def _poses(path: Path) -> dict:
    out: dict = {}
    for r in csv.DictReader(open(path)):
        R = np.array([float(x) for x in r["R"].split()]).reshape(3, 3)
        t = np.array([float(x) for x in r["t"].split()])
        out.setdefault((int(r["scene_id"]), int(r["im_id"]), int(r["obj_id"])), []).append((R, t))
    return out


def component_errors(data: Path, split: str, work: Path) -> dict:
    """Medians of rotation error (deg) and |dx|, |dy|, |dz| (mm) per GT instance, initial and refined; each GT
    is paired with the estimate of its image and object nearest in translation (instances repeat)."""
    init, ref = _poses(work / "init.csv"), _poses(work / "refined.csv")
    rows = []
    for sd in sorted(p for p in (data / split).iterdir() if p.is_dir()):
        for im, lst in json.loads((sd / "scene_gt.json").read_text()).items():
            for g in lst:
                key = (int(sd.name), int(im), g["obj_id"])
                if key not in init or key not in ref:
                    continue
                Rg, tg = np.array(g["cam_R_m2c"]).reshape(3, 3), np.array(g["cam_t_m2c"])

                def err(cands):
                    R, t = min(cands, key=lambda c: np.linalg.norm(c[1] - tg))
                    c = np.clip((np.trace(R.T @ Rg) - 1) / 2, -1, 1)
                    return [math.degrees(math.acos(c)), *np.abs(t - tg)]

                rows.append(err(init[key]) + err(ref[key]))
    a = np.array(rows)
    names = ("rot_deg", "x_mm", "y_mm", "z_mm")
    return {
        "initial": {n: float(np.median(a[:, i])) for i, n in enumerate(names)},
        "refined": {n: float(np.median(a[:, 4 + i])) for i, n in enumerate(names)},
        "instances": len(rows),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default="demo")
    ap.add_argument("--splits", default="own,foreign")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--noise-seed", type=int, default=123)
    ap.add_argument("--out", default="benchmarks/recipe")
    ap.add_argument("--name", default="pose_steps")
    args = ap.parse_args(argv)

    import torch

    from scflow.demo import run_demo
    from scflow.hardware import describe
    from scflow.io_utils import write_json_atomic, write_text_atomic

    torch.set_num_threads(1)
    runs = []
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        for split_name in args.splits.split(","):
            data = Path(SPLITS[split_name])
            for v in args.variants.split(","):
                ck = args.checkpoint if v in ("regressor", "split") else variant_checkpoint(args.checkpoint, v, tmp)
                work = tmp / f"{split_name}_{v}"
                with split_step() if v == "split" else contextlib.nullcontext():
                    r = run_demo(
                        out_dir=work,
                        checkpoint=ck,
                        device="cpu",
                        seed=args.noise_seed,
                        protocol="detector",
                        figures=False,
                        progress=False,
                        log=lambda m: None,
                        dataset_dir=data,
                    )
                comp = component_errors(data, "test", work)
                runs.append(
                    {
                        "split": split_name,
                        "variant": v,
                        "initial": r["initial"],
                        "refined": r["refined"],
                        "ms_per_object": r["ms_per_object"],
                        "medians": comp,
                    }
                )
                m = comp["refined"]
                print(
                    f"{split_name} {v}: ADD(-S)-0.1d {r['refined']['add_0.1d']:.3f}, AR {r['refined']['ar']:.3f}; "
                    f"median rot {m['rot_deg']:.2f} deg, x {m['x_mm']:.2f}, y {m['y_mm']:.2f}, z {m['z_mm']:.2f} mm",
                    flush=True,
                )
    hw = describe()
    res = {"checkpoint": args.checkpoint, "protocol": "detector", "noise_seed": args.noise_seed, "runs": runs}
    res["hardware"] = hw
    lines = [
        f"# Pose from one trained network's flow: regressor, Gauss-Newton, RANSAC-PnP (`{args.checkpoint}`)",
        "",
        f"Detector protocol, seed {args.noise_seed}, one cycle; {hw['cpu']}, 1 thread, torch {hw['torch']}, CPU. "
        "Medians per GT instance (rotation error; |x|, |y|, |z| of the translation error, camera frame).",
        "`python benchmarks/recipe/pose_steps.py` (see its docstring for the variants).",
        "",
        "| split | pose step | ADD(-S)-0.1d initial | refined | AR initial | refined | rot deg | x mm | y mm | z mm "
        "| ms/object |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        i, m = r["medians"]["initial"], r["medians"]["refined"]
        lines.append(
            f"| {r['split']} | {r['variant']} | {r['initial']['add_0.1d']:.3f} | {r['refined']['add_0.1d']:.3f} | "
            f"{r['initial']['ar']:.3f} | {r['refined']['ar']:.3f} | {i['rot_deg']:.2f} -> {m['rot_deg']:.2f} | "
            f"{i['x_mm']:.2f} -> {m['x_mm']:.2f} | {i['y_mm']:.2f} -> {m['y_mm']:.2f} | "
            f"{i['z_mm']:.2f} -> {m['z_mm']:.2f} | {r['ms_per_object']:.1f} |"
        )
    out = Path(args.out)
    write_json_atomic(out / f"{args.name}.json", res)
    write_text_atomic(out / f"{args.name}.md", "\n".join(lines) + "\n")
    print(f"wrote {out / args.name}.json and .md")
    return 0


if __name__ == "__main__":
    sys.exit(main())

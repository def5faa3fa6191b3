"""The network alone on small objects: the instances the shipped polish leaves at the network's pose.

The gated polish (`scflow.polish.POLISH_PARAMS.min_box_px`, 60 px) keeps the network's pose for an instance
whose projected box at that pose is under 60 px, so there the network alone sets the shipped accuracy. The
validation splits hold few of them (38 on own val, 17 on the foreign-like one), too few to compare recipes;
this script scores candidates on the small instances of a larger synthetic split made for it
(`scflow synth --split test --images 400 --seed 31`, never trained on), network alone (the checkpoint's
cycles, no polish), same initial poses for every candidate.

    python benchmarks/long_run/small_objects.py --data /work/data/small_val \
        --candidate "M192e7 at 1,500=/work/runs/M192e7/last.json" --candidate "ship=demo" --out DIR

Writes DIR/small_objects.json and .md (appending candidates already there, keyed by name).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from scflow.bop.dataset import BopDataset
from scflow.bop.models import model_path
from scflow.crop import crop_transform
from scflow.eval.api import read_ply_vertices
from scflow.eval.metrics import add_s
from scflow.io_utils import write_text_atomic
from scflow.protocols import perturbed_initial_poses
from scflow.refine import Refiner
from scflow.refine_bop import refine_estimates

GATE_PX = 60.0


def _T(e) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = np.asarray(e.R, float).reshape(3, 3), np.asarray(e.t, float).reshape(3)
    return T


def _box(points: np.ndarray, T: np.ndarray, K: np.ndarray) -> float:
    """Longest side (px) of the projected box of points (N,3) at pose T (4,4), camera K (3,3), as the gate."""
    ct = crop_transform(torch.from_numpy(points)[None], torch.from_numpy(T)[None], torch.from_numpy(K)[None], 64, 1.0)
    return float(ct.box[0, 2] - ct.box[0, 0])


def small_instances(split, ds, protocol: str, seed: int, max_gt_box: float):
    """-> (initial rows whose GT box is under max_gt_box, their GTs, Ks, the per-object points)."""
    pts = {o: read_ply_vertices(model_path(ds.models_dir, o)) for o in ds.models_info}
    init = perturbed_initial_poses(split, protocol, seed, ds.models_info)
    rows, gts, Ks = [], [], []
    for e in init:
        K = np.asarray(split.camera(e.scene_id, e.im_id)[0], float)
        cands = [g for g in split.gt(e.scene_id, e.im_id) if g.obj_id == e.obj_id]
        g = min(
            cands, key=lambda g: np.linalg.norm(np.asarray(g.t, float).reshape(3) - np.asarray(e.t, float).reshape(3))
        )
        if _box(pts[e.obj_id], _T(g), K) < max_gt_box:
            rows.append(e), gts.append(g), Ks.append(K)
    return rows, gts, Ks, pts


def score(ref, split, ds, rows, gts, Ks, pts) -> dict:
    net, _ = refine_estimates(ref, split, rows, progress=False)
    ok, n_gate = {}, 0
    for e, n, g, K in zip(rows, net, gts, Ks):
        Tn = _T(n)
        if _box(pts[e.obj_id], Tn, K) >= GATE_PX:
            continue  # the polish would take this one
        n_gate += 1
        mi = ds.models_info[e.obj_id]
        sym = bool(mi.symmetries_discrete or mi.symmetries_continuous)
        d = (
            add_s(
                Tn[:3, :3],
                Tn[:3, 3],
                np.asarray(g.R, float).reshape(3, 3),
                np.asarray(g.t, float).reshape(3),
                pts[e.obj_id],
                sym,
            )
            / mi.diameter
        )
        ok.setdefault(e.obj_id, []).append(d < 0.1)
    every = [x for v in ok.values() for x in v]
    return {
        "instances": n_gate,
        "add01": float(np.mean(every)) if every else float("nan"),
        "add01_per_object_mean": float(np.mean([np.mean(v) for v in ok.values()])) if ok else float("nan"),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--candidate", action="append", required=True, help="NAME=CHECKPOINT (a path or 'demo')")
    ap.add_argument("--protocols", default="detector,paper")
    ap.add_argument("--seed", type=int, default=123)
    ap.add_argument("--cycles", type=int, default=2, help="render-refine cycles (the shipped refiner runs 2)")
    ap.add_argument("--max-gt-box", type=float, default=80.0, help="refine only instances whose GT box is smaller")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    ds = BopDataset(a.data)
    split = ds.split(a.split)
    a.out.mkdir(parents=True, exist_ok=True)
    jpath = a.out / "small_objects.json"
    doc = json.loads(jpath.read_text()) if jpath.exists() else {"candidates": {}}
    doc.update(
        data=str(a.data),
        split=a.split,
        seed=a.seed,
        cycles=a.cycles,
        gate_px=GATE_PX,
        max_gt_box=a.max_gt_box,
        machine=os.environ.get("SCFLOW_MACHINE", "2-core AMD EPYC (Zen 3), CPU, 1 thread"),
    )
    probs = {p: small_instances(split, ds, p, a.seed, a.max_gt_box) for p in a.protocols.split(",")}
    for spec in a.candidate:
        name, ck = spec.split("=", 1)
        ref = Refiner.from_checkpoint(ck, meshes=ds.models_dir, device="cpu", cycles=a.cycles, polish="none")
        t0 = time.process_time()
        res = {p: score(ref, split, ds, *probs[p]) for p in probs}
        res["checkpoint"], res["cpu_s"] = ck, round(time.process_time() - t0, 1)
        doc["candidates"][name] = res
        print(name, json.dumps(res), flush=True)
        write_text_atomic(jpath, json.dumps(doc, indent=2))
    lines = [
        f"# Network alone on small objects (projected box at its pose < {GATE_PX:.0f} px)",
        "",
        f"`{doc['data']}` split `{doc['split']}`, initial-pose seed {doc['seed']}, {doc['cycles']} cycles, "
        f"{doc['machine']}; "
        "ADD(-S)-0.1d share over the instances (per-object mean in brackets).",
        "",
        "| candidate | " + " | ".join(f"{p} (n)" for p in probs) + " |",
        "|---|" + "---|" * len(probs),
    ]
    for name, r in doc["candidates"].items():
        cells = [
            f"{r[p]['add01']:.3f} ({r[p]['add01_per_object_mean']:.3f}; n {r[p]['instances']})" if p in r else "-"
            for p in probs
        ]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    write_text_atomic(a.out / "small_objects.md", "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""What test-time changes do to a refiner, and where its remaining error comes from (session 8's probes).

On an `evaluate.py` work folder (its init.csv: the GT perturbed under one protocol, fixed seed), each probe
refines the same initial poses with the checkpoint (its recommended cycles and iterations) and scores them
with scflow's BOP evaluator (ADD(-S)-0.1d and AR, mean over objects):

- `crop_scale`: the crop's side over the projected box (refinement uses 1.1; training draws U(1.0, 1.25));
- `ensemble`: refine N starts (the initial pose and N-1 copies jittered by 2 deg / 2 mm / 8 mm) and average
  them (chordal mean of the rotations, mean of the translations): if the error were variance, this lifts it;
- `own_flow_pnp`: the same weights with `pose=pnp`, i.e. RANSAC-PnP on the network's own flow instead of the
  pose regressor (PFA-style): is the flow precise enough to give the pose by geometry?
- `polish`: the learning-free DIS + PnP (scflow.baseline, 3 iterations) started from the refined poses, and a
  gate that keeps the polished pose only when it moved less than tau x diameter (ADD(-S) between the two);
- `depth_bias`: the refined translation error along the viewing ray (signed: + = too far) and its slope
  against the initial error along the ray.

    python benchmarks/recipe/test_time_probes.py --data /work/data/demo_synth \
        --work benchmarks/demo_refiner/_work_detector_c2 --name own --out benchmarks/recipe/test_time_probes
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np

PROBES = ("crop_scale", "ensemble", "own_flow_pnp", "polish", "depth_bias")


def score(data: str, rows) -> dict:
    from scflow.eval.api import evaluate

    o = evaluate(data, "test", rows, vsd="auto")["overall"]
    return {"add_0.1d": o["add_0.1d"], "add_0.05d": o["add_0.05d"], "ar": o["ar"], "re_median_deg": o["re_median_deg"]}


def refine(checkpoint: str, data: str, rows, **kw):
    from scflow.bop.dataset import BopDataset
    from scflow.refine import Refiner, refine_estimates

    ds = BopDataset(data)
    ref = Refiner.from_checkpoint(checkpoint, meshes=ds.models_dir, device="cpu", **kw)
    out, summary = refine_estimates(ref, ds.split("test"), rows, progress=False)
    return out, summary["ms_per_object"]


def _Rt(e):
    return np.asarray(e.R, np.float64).reshape(3, 3), np.asarray(e.t, np.float64).reshape(3)


def chordal_mean(rows) -> tuple[np.ndarray, np.ndarray]:
    """Rows of one instance -> (R, t): the rotation nearest the sum of the R's (SVD), the mean t."""
    Rs, ts = zip(*(_Rt(r) for r in rows))
    U, _, Vt = np.linalg.svd(np.sum(Rs, 0))
    return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt, np.mean(ts, 0)


def jitter(rows, rng, rot_deg=2.0, xy_mm=2.0, z_mm=8.0):
    import cv2

    out = []
    for e in rows:
        R, t = _Rt(e)
        dR = cv2.Rodrigues(np.radians(rot_deg) * rng.standard_normal(3))[0]
        out.append(dataclasses.replace(e, R=dR @ R, t=t + rng.standard_normal(3) * np.array([xy_mm, xy_mm, z_mm])))
    return out


def gt_of(split, e):
    """The GT instance of e's object in its image nearest to e's translation -> (R, t)."""
    gts = [g for g in split.gt(e.scene_id, e.im_id) if g.obj_id == e.obj_id]
    t = _Rt(e)[1]
    g = min(gts, key=lambda g: np.linalg.norm(np.asarray(g.t, np.float64).reshape(3) - t))
    return np.asarray(g.R, np.float64).reshape(3, 3), np.asarray(g.t, np.float64).reshape(3)


def pnp_checkpoint(checkpoint: str, dst: Path) -> str:
    """The checkpoint's weights with pose=pnp (the pose head dropped) -> a checkpoint stem under dst."""
    from scflow import checkpoint as ck
    from scflow.model.scflow import SCFlow

    model, cfg, meta = ck.load_checkpoint(checkpoint, "cpu")
    cfg2 = dataclasses.replace(cfg, pose="pnp")
    net = SCFlow(cfg2)
    net.load_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith("pose_head.")})
    keep = {
        k: getattr(meta, k) for k in ("object_ids", "diameters", "symmetric", "step", "train_config", "novel_objects")
    }
    ck.save_checkpoint(dst / "pnp", net, cfg2, keep, extra=dict(meta.extra))
    return str(dst / "pnp")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--work", required=True, help="an evaluate.py work folder (init.csv, refined.csv)")
    ap.add_argument("--name", required=True, help="row label (e.g. own, foreign)")
    ap.add_argument("--checkpoint", default="src/scflow/assets/demo_refiner")
    ap.add_argument("--probes", default=",".join(PROBES))
    ap.add_argument("--scales", default="1.0,1.05,1.1,1.15,1.2")
    ap.add_argument("--ensemble", type=int, default=4)
    ap.add_argument("--limit", type=int, default=None, help="the first N initial poses only (a smoke test)")
    ap.add_argument("--out", default="benchmarks/recipe/test_time_probes", help="JSON/MD stem; rows are merged in")
    args = ap.parse_args(argv)
    import tempfile

    import torch

    from scflow.bop.dataset import BopDataset
    from scflow.bop.models import is_symmetric, load_models
    from scflow.bop.results import read_results_csv
    from scflow.eval.metrics import add_s
    from scflow.hardware import describe
    from scflow.io_utils import merge_results

    torch.set_num_threads(1)
    init = read_results_csv(Path(args.work) / "init.csv")[: args.limit]
    probes = [p for p in args.probes.split(",") if p]
    res: dict = {"work": args.work, "checkpoint": args.checkpoint, "instances": len(init)}
    t0 = time.time()
    base, ms = refine(args.checkpoint, args.data, init)
    res["refined"] = {**score(args.data, base), "ms_per_object": ms}
    ds = BopDataset(args.data)
    split, info = ds.split("test"), ds.models_info
    meshes = load_models(ds.models_dir, sorted({e.obj_id for e in init}))

    def add_over_d(a, b) -> float:  # ADD(-S) between two rows' poses / diameter
        v = meshes[a.obj_id].vertices.astype(np.float64)
        return add_s(*_Rt(a), *_Rt(b), v, is_symmetric(info[a.obj_id])) / info[a.obj_id].diameter

    if "crop_scale" in probes:
        res["crop_scale"] = {
            s: score(args.data, refine(args.checkpoint, args.data, init, crop_scale=float(s))[0])
            for s in args.scales.split(",")
        }
    if "ensemble" in probes:
        rng = np.random.default_rng(0)
        runs = [base] + [refine(args.checkpoint, args.data, jitter(init, rng))[0] for _ in range(args.ensemble - 1)]
        mean = [dataclasses.replace(r, R=R, t=t) for r, (R, t) in zip(base, (chordal_mean(x) for x in zip(*runs)))]
        res["ensemble"] = {
            "starts": args.ensemble,
            "single_jittered": score(args.data, runs[-1]),
            "mean": score(args.data, mean),
        }
    if "own_flow_pnp" in probes:
        with tempfile.TemporaryDirectory() as tmp:
            res["own_flow_pnp"] = score(
                args.data, refine(pnp_checkpoint(args.checkpoint, Path(tmp)), args.data, init)[0]
            )
    if "polish" in probes:
        from scflow.baseline import refine_estimates as dis_pnp

        pol, _ = dis_pnp(split, ds.models_dir, base, log=lambda *a, **k: None)
        gt = [gt_of(split, e) for e in base]
        err = lambda rows: np.array([add_over_d(r, dataclasses.replace(r, R=g[0], t=g[1])) for r, g in zip(rows, gt)])  # noqa: E731
        ea, eb = err(base), err(pol)
        moved = np.array([add_over_d(a, b) for a, b in zip(base, pol)])
        gate = {}
        for tau in (0.02, 0.05, 0.1, 0.2):
            rows = [b if m < tau else a for a, b, m in zip(base, pol, moved)]
            gate[tau] = {**score(args.data, rows), "share_polished": float((moved < tau).mean())}
        res["polish"] = {
            "polished": score(args.data, pol),
            "oracle_instances_0.1d": float((np.minimum(ea, eb) < 0.1).mean()),
            "refined_instances_0.1d": float((ea < 0.1).mean()),
            "gate": gate,
        }
    if "depth_bias" in probes:

        def ray_err(rows):
            out = []
            for e in rows:
                tg = gt_of(split, e)[1]
                out.append(float((_Rt(e)[1] - tg) @ (tg / np.linalg.norm(tg))))
            return np.array(out)

        zi, zr = ray_err(init), ray_err(base)
        slope = float(np.polyfit(zi, zr, 1)[0])
        res["depth_bias"] = {
            "init_median_abs_mm": float(np.median(abs(zi))),
            "refined_median_abs_mm": float(np.median(abs(zr))),
            "refined_mean_mm": float(zr.mean()),
            "refined_median_mm": float(np.median(zr)),
            "slope_refined_on_init": slope,
        }
    res["wall_s"] = time.time() - t0
    res["hardware"] = describe()

    print(merge_results(args.out, args.name, res, report))
    return 0


def report(doc: dict) -> str:
    f = lambda s: f"{s['add_0.1d']:.3f} ({s['ar']:.3f})"  # noqa: E731
    lines = [
        "# Test-time probes of the shipped refiner (`test_time_probes.py`)",
        "",
        "ADD(-S)-0.1d (BOP AR), mean over objects, on the initial poses of each work folder.",
        "",
    ]
    for name, r in doc.items():
        hw = r.get("hardware", {})
        lines += [
            f"## {name}: `{r['work']}`, {r['instances']} instances, checkpoint `{r['checkpoint']}`",
            "",
            f"CPU {hw.get('cpu', '?')}, 1 thread; {r['wall_s'] / 60:.0f} min.",
            "",
            f"- refined (as shipped): {f(r['refined'])}, ADD(-S)-0.05d {r['refined']['add_0.05d']:.3f}, "
            f"median rotation error {r['refined']['re_median_deg']:.2f} deg",
        ]
        if "crop_scale" in r:
            lines.append("- crop scale: " + ", ".join(f"{s}: {f(v)}" for s, v in r["crop_scale"].items()))
        if "ensemble" in r:
            e = r["ensemble"]
            lines.append(
                f"- ensemble of {e['starts']} starts: one jittered start {f(e['single_jittered'])}, mean {f(e['mean'])}"
            )
        if "own_flow_pnp" in r:
            lines.append(f"- RANSAC-PnP on the network's own flow (pose=pnp, same weights): {f(r['own_flow_pnp'])}")
        if "polish" in r:
            p = r["polish"]
            lines.append(
                f"- DIS + PnP polish of the refined poses: {f(p['polished'])}, ADD(-S)-0.05d "
                f"{p['polished']['add_0.05d']:.3f}, median rotation {p['polished']['re_median_deg']:.2f} deg; "
                f"per instance under 0.1 d: refined {p['refined_instances_0.1d']:.3f}, best of the two (oracle) "
                f"{p['oracle_instances_0.1d']:.3f}; gate (polish kept when it moved < tau d): "
                + ", ".join(f"{t}: {f(g)} ({g['share_polished']:.0%} kept)" for t, g in p["gate"].items())
            )
        if "depth_bias" in r:
            d = r["depth_bias"]
            lines.append(
                f"- depth along the ray: median |error| {d['init_median_abs_mm']:.1f} -> "
                f"{d['refined_median_abs_mm']:.1f} mm, "
                f"refined mean {d['refined_mean_mm']:+.1f} mm (median {d['refined_median_mm']:+.1f}; + = too far), "
                f"slope on the initial error {d['slope_refined_on_init']:.2f}"
            )
        lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())

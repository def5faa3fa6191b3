"""How far a test split's ADD(-S)-0.1d can be trusted: 95% bootstrap intervals over images.

A split of ~30 images and ~130-260 targets measures a share of correct poses with a sampling error of a few
hundredths (a binomial 0.75 over 133 targets has a standard deviation of 0.038), and the instances of one
image share its lighting and background. This resamples whole images (with replacement, 2000 times, seed 0),
recomputes the BOP ADD(-S)-0.1d (greedy matching per target, `scflow.eval`; mean over the objects present in
the resample) and reports the 2.5 / 97.5 percentiles. With --against, the same resamples give the paired
difference of two results files on the same split (e.g. the refiner against the baseline, or two settings).

    python benchmarks/demo_refiner/confidence.py --data /work/data/foreign --split test \\
        --results refined.csv --against baseline.csv --name foreign --out benchmarks/demo_refiner/confidence

Results merge into OUT.json / OUT.md (written atomically), one entry per --name.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def image_hits(data: str, split: str, results: str, threshold: float = 0.1) -> dict[tuple[int, int], dict]:
    """(scene, image) -> {obj_id: (hits, targets)} of ADD(-S) < threshold * diameter under the BOP matching."""
    from scflow.eval import bop19
    from scflow.eval.api import evaluate_detailed

    res = evaluate_detailed(data, split, results, vsd=False)
    out: dict[tuple[int, int], dict] = {}
    for g in res.groups:
        per = out.setdefault((g.scene_id, g.im_id), {})
        s = bop19.score([g], "ad", [threshold])
        tp, n = per.get(g.obj_id, (0, 0))
        per[g.obj_id] = (tp + s.tp, n + s.n)
    return out


def add01(per_image: list[dict]) -> float:
    """Mean over objects (with at least one target) of hits / targets, summed over the given images."""
    tp: dict[int, int] = {}
    n: dict[int, int] = {}
    for per in per_image:
        for o, (a, b) in per.items():
            tp[o] = tp.get(o, 0) + a
            n[o] = n.get(o, 0) + b
    objs = [o for o in n if n[o] > 0]
    return float(np.mean([tp[o] / n[o] for o in objs])) if objs else float("nan")


def bootstrap(a: dict, b: dict | None = None, draws: int = 2000, seed: int = 0) -> dict:
    """a, b: image_hits of two results on the same split -> value, 95% interval (and b's and a - b's)."""
    keys = sorted(a)
    if b is not None and sorted(b) != keys:
        raise ValueError("the two results files cover different images")
    rng = np.random.default_rng(seed)
    va, vb = [], []
    for _ in range(draws):
        idx = rng.integers(len(keys), size=len(keys))
        va.append(add01([a[keys[i]] for i in idx]))
        if b is not None:
            vb.append(add01([b[keys[i]] for i in idx]))
    va = np.array(va)

    def ci(x):
        return [float(np.percentile(x, 2.5)), float(np.percentile(x, 97.5))]

    out = {"images": len(keys), "targets": sum(n for per in a.values() for _, n in per.values())}
    out["results"] = {"add_0.1d": add01([a[k] for k in keys]), "ci95": ci(va)}
    if b is not None:
        vb = np.array(vb)
        out["against"] = {"add_0.1d": add01([b[k] for k in keys]), "ci95": ci(vb)}
        out["difference"] = {"add_0.1d": out["results"]["add_0.1d"] - out["against"]["add_0.1d"], "ci95": ci(va - vb)}
    return out


def report(doc: dict) -> str:
    lines = [
        "# ADD(-S)-0.1d with 95% bootstrap intervals over images (`confidence.py`)",
        "",
        "Whole images resampled 2000 times (seed 0); mean over objects as `scflow eval`.",
        "",
        "| split | images | targets | results | 95% interval | against | 95% interval | difference | 95% interval |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in doc.items():
        x = r["results"]
        row = (
            f"| {name} | {r['images']} | {r['targets']} | {x['add_0.1d']:.3f} | {x['ci95'][0]:.3f}-{x['ci95'][1]:.3f} |"
        )
        if "against" in r:
            y, d = r["against"], r["difference"]
            row += (
                f" {y['add_0.1d']:.3f} | {y['ci95'][0]:.3f}-{y['ci95'][1]:.3f} | {d['add_0.1d']:+.3f} |"
                f" {d['ci95'][0]:+.3f} to {d['ci95'][1]:+.3f} |"
            )
        else:
            row += " | | | |"
        lines.append(row)
    lines += ["", "Files: " + "; ".join(f"{n}: {r['files']}" for n, r in doc.items()), ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--results", required=True, help="a BOP19 results CSV")
    ap.add_argument("--against", default=None, help="a second results CSV on the same split (paired difference)")
    ap.add_argument("--name", required=True, help="the row's name, e.g. own detector")
    ap.add_argument("--draws", type=int, default=2000)
    ap.add_argument("--out", default=str(HERE / "confidence"))
    args = ap.parse_args(argv)
    from scflow.io_utils import merge_results

    a = image_hits(args.data, args.split, args.results)
    b = image_hits(args.data, args.split, args.against) if args.against else None
    res = bootstrap(a, b, args.draws)
    res["files"] = f"{args.results}" + (f" against {args.against}" if args.against else "")
    print(merge_results(args.out, args.name, res, report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

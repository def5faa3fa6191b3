"""Judge a training candidate the way the ship is chosen: the refiner as shipped (2 cycles, then the polish) on
both validation sets, both protocols, never a test split.

    python benchmarks/long_run/judge.py --checkpoint benchmarks/long_run/state_crop192_wideenc4/best.json \
        --name "M192e4 best (2,750)"
    python benchmarks/long_run/judge.py --checkpoint demo --name ship
    python benchmarks/long_run/judge.py --checkpoint demo --name "ship, depth blend 0.2" --polish-set depth_blend=0.2

Validation sets: the own data's `val` split (/work/data/demo_synth) and the foreign-like one
(`benchmarks/foreign_split/make_split.py --out /work/data/foreign_val --seed 8`, its `test` split), each with two
initial-pose draws (seeds 123 and 124, the mean reported; until session 13 the own val set had seed 123 only).
From session 15 a second foreign-like set (seed 11, 60 images) is pooled with the first (`--sets "foreign-like
val A+B"`, 393 targets, `OTHER_SETS`), because the first one's two draws differ by 0.03-0.05 for one candidate.
A candidate replaces the ship only when it is ahead on all four numbers (own / foreign-like, detector / paper
ADD(-S)-0.1d; from session 15 the foreign-like numbers are A+B's, `judge_fvab.md`, ship and candidates alike).
Results merge into judge.json / judge.md beside this file (atomic writes).
One thread; ~10 CPU-minutes per checkpoint.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

HERE = Path(__file__).resolve().parent
SETS = (
    ("own val", "/work/data/demo_synth", "val", (123, 124)),
    ("foreign-like val", "/work/data/foreign_val", "test", (123, 124)),
)
# Session 15: the foreign-like val set (141 instances) moves a candidate's score by 0.03-0.05 between its two
# draws, more than the candidates differ, so a second one (make_split.py --seed 11 --images 60) is pooled with it
# (../foreign_split/pool_splits.py --out /work/data/foreign_val_ab /work/data/foreign_val /work/data/foreign_val_b).
OTHER_SETS = (("foreign-like val A+B", "/work/data/foreign_val_ab", "test", (123, 124)),)


def judge(checkpoint: str, sets=SETS, cycles: int = 2) -> dict:
    """-> {"own val": {"detector": {"add_0.1d", "ar", "per_seed"}, "paper": {...}}, "foreign-like val": ...}."""
    from scflow.bop.dataset import BopDataset
    from scflow.eval.api import evaluate
    from scflow.protocols import perturbed_initial_poses
    from scflow.refine import Refiner, refine_estimates

    out: dict = {}
    for name, data, split, seeds in sets:
        ds = BopDataset(data)
        sp = ds.split(split)
        ref = Refiner.from_checkpoint(checkpoint, meshes=ds.models_dir, device="cpu", cycles=cycles, polish="dis")
        for proto in ("detector", "paper"):
            scores = []
            for seed in seeds:
                rows, _ = refine_estimates(
                    ref, sp, perturbed_initial_poses(sp, proto, seed, ds.models_info), progress=False
                )
                o = evaluate(data, split, rows, vsd="auto")["overall"]
                scores.append((o["add_0.1d"], o["ar"]))
            out.setdefault(name, {})[proto] = {
                "add_0.1d": sum(s[0] for s in scores) / len(scores),
                "ar": sum(s[1] for s in scores) / len(scores),
                "per_seed": [s[0] for s in scores],
            }
            print(name, proto, out[name][proto], flush=True)
    return out


def report(doc: dict) -> str:
    names = list(dict.fromkeys(n for r in doc.values() for n in r["scores"]))  # the sets judged, in order
    lines = [
        "# Candidates judged as the ship is chosen (`judge.py`): 2 cycles + polish, validation sets only",
        "",
        "ADD(-S)-0.1d (BOP AR); the mean of two noise draws (own val: one draw, seed 123, in rows before session 13).",
        "",
        "Box gate: the polish's `min_box_px` (instances with a smaller projected box keep the network's pose, or with",
        "`small_keep` depth only its depth; shipped 60 px since session 13, rows without it were judged before).",
        "Depth blend: the polish's `depth_blend`, the network's share of each polished instance's final depth.",
        "",
        "Machines: the same checkpoint judges up to 0.013 apart on two CPUs (session 17: the ship 0.790 on an AVX-512",
        "EPYC against 0.803 on the AVX2 one of sessions 4-16, same software; the network alone repeats the training's",
        "validation there to the third decimal, so presumably OpenCV's CPU-dispatched AVX-512 code in the polish),",
        "while one machine repeats itself exactly: compare a candidate with the ship judged on the same machine (the",
        "`hardware` of each row, below).",
        "",
        "| checkpoint | polish: box gate, depth blend | "
        + " | ".join(f"{n} {p}" for n in names for p in ("detector", "paper"))
        + " |",
        "|---|---|" + "---|" * (2 * len(names)),
    ]
    for name, r in doc.items():
        cells = [
            f"{r['scores'][s][p]['add_0.1d']:.3f} ({r['scores'][s][p]['ar']:.3f})" if s in r["scores"] else "-"
            for s in names
            for p in ("detector", "paper")
        ]
        pol = r.get("polish", {})
        gate = pol.get("min_box_px", 0.0)
        keep = ", depth only" if pol.get("small_keep") == "depth" else ""
        blend = f", depth blend {pol['depth_blend']:g}" if pol.get("depth_blend") else ""
        cell = (f"{gate:g} px{keep}" if gate else "none") + blend
        lines.append(f"| {name} | {cell} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Checkpoints: " + "; ".join(f"{n}: `{r['checkpoint']}` ({r['hardware']})" for n, r in doc.items()),
        "",
    ]
    return "\n".join(lines)


def _sets(names: str) -> tuple:
    by_name = {s[0]: s for s in SETS + OTHER_SETS}
    unknown = [n for n in names.split(",") if n not in by_name]
    if unknown:
        raise SystemExit(f"--sets: unknown {unknown}; known: {list(by_name)}")
    return tuple(by_name[n] for n in names.split(","))


def polish_params(base, sets: list[str]):
    """base `scflow.baseline.Params` with "KEY=VALUE" fields replaced (cast to the field's default's type)."""
    changes = {}
    for kv in sets:
        key, sep, value = kv.partition("=")
        if not sep or key not in {f.name for f in dataclasses.fields(base)}:
            raise SystemExit(f"--polish-set {kv!r}: expected KEY=VALUE with KEY a field of scflow.baseline.Params")
        kind = type(getattr(base, key))
        changes[key] = value.lower() in ("1", "true", "yes") if kind is bool else kind(value)
    return dataclasses.replace(base, **changes)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True, help="a checkpoint .json, its folder, or demo")
    ap.add_argument("--name", required=True)
    ap.add_argument("--out", default=str(HERE / "judge"))
    ap.add_argument(
        "--sets",
        default=",".join(n for n, *_ in SETS),
        help="comma-separated validation sets, of: " + ", ".join(n for n, *_ in SETS + OTHER_SETS),
    )
    ap.add_argument(
        "--polish-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="judge with this scflow.baseline.Params field of the polish changed (a candidate setting)",
    )
    args = ap.parse_args(argv)
    import cv2
    import torch

    import scflow.polish
    from scflow.hardware import cpu_flags, describe
    from scflow.io_utils import merge_results

    scflow.polish.POLISH_PARAMS = polish_params(scflow.polish.POLISH_PARAMS, args.polish_set)
    POLISH_PARAMS = scflow.polish.POLISH_PARAMS

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    hw = describe()
    res = {
        "checkpoint": args.checkpoint,
        "scores": judge(args.checkpoint, _sets(args.sets)),
        "polish": dataclasses.asdict(POLISH_PARAMS),
        "hardware": f"{hw['cpu']} ({'AVX-512' if 'avx512f' in cpu_flags() else 'AVX2'}), CPU",
    }
    print(merge_results(args.out, args.name, res, report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

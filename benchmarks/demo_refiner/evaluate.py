"""Accuracy of a refiner checkpoint on a held-out synthetic split of the demo objects, under both protocols.

Initial poses: the GT perturbed under each evaluation protocol (scflow/protocols.py; `detector`: Euler
N(0,5 deg) each, xy N(0,5 mm), z N(0,20 mm); `paper`: 15 deg / 15 / 15 / 50 mm), fixed seed. Refined with
1..C cycles, then polished (scflow.polish) where the checkpoint recommends it or `--polish dis` asks (the
network's own poses are scored too: one network run gives both rows), evaluated with scflow's BOP evaluator
(ADD(-S)-0.1d, BOP AR). The learning-free baseline's
results on the same split and seed (benchmarks/baselines/results.json, when present) go in the same table.
Also plots the training log (loss and the last-iteration point error on training crops).

    python benchmarks/demo_refiner/evaluate.py --checkpoint runs/demo_cpu --data /work/data/demo_synth \
        --split test --cycles 1,2,3 --out benchmarks/demo_refiner

The held-out split is made by `scflow synth --models <demo models> --out DATA --split test --images 60 --seed 2
--objects-per-image 3-6` when missing (training used seed 1, the shipped demo split seed 0).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import time
from pathlib import Path


def hardware() -> dict:
    from scflow.hardware import describe

    hw = describe()
    hw["threads"] = hw.pop("torch_threads")
    return hw


def ensure_split(data: Path, split: str, images: int, seed: int) -> None:
    if (data / split).is_dir():
        return
    from scflow.assets import demo_models_dir
    from scflow.synth import synthesize

    synthesize(demo_models_dir(), data, split=split, n_images=images, seed=seed, objects_per_image=(3, 6))


def plot_training(metrics_csv: Path, out_png: Path) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(open(metrics_csv)))
    step = [int(r["step"]) for r in rows]
    loss = [float(r["loss"]) for r in rows]
    add = [float(r["add_mm"]) for r in rows]
    add0 = [float(r["add0_mm"]) for r in rows]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    ax[0].plot(step, loss, lw=0.8)
    ax[0].set(xlabel="step", ylabel="training loss", title="loss")
    ax[1].plot(step, add0, lw=0.8, label="initial (pseudo pose)")
    ax[1].plot(step, add, lw=0.8, label="after 8 iterations")
    ax[1].set(xlabel="step", ylabel="mean point error on training crops (mm)", title="training crops")
    ax[1].legend()
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    k = max(1, len(rows) // 10)
    return {
        "steps": step[-1] if step else 0,
        "final_loss_mean_last10pct": sum(loss[-k:]) / k,
        "train_add_mm_last10pct": sum(add[-k:]) / k,
        "train_add0_mm_last10pct": sum(add0[-k:]) / k,
    }


def baseline_rows(path: Path, split: str, seed: int) -> dict[str, list[dict]]:
    """The learning-free baseline's rows per protocol from its results.json (benchmarks/baselines/dis_pnp.py),
    when it was run on the same split and noise seed; {} otherwise."""
    if not path.is_file():
        return {}
    doc = json.loads(path.read_text())
    if doc.get("split") not in (None, split) or int(doc.get("seed", seed)) != int(seed):
        return {}
    out: dict[str, list[dict]] = {}
    for r in doc.get("runs", []):
        if r.get("variant", "robust") != "robust":  # the default variant; results.md has the others
            continue
        out.setdefault(r["protocol"], []).append(
            {
                "iters": r["params"]["iters"],
                "initial_add": r["initial"]["add_0.1d"],
                "refined_add": r["refined"]["add_0.1d"],
                "initial_ar": r["initial"]["ar"],
                "refined_ar": r["refined"]["ar"],
                "ms_per_object": r["ms_per_object"],
            }
        )
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--data", default="/work/data/demo_synth")
    ap.add_argument("--split", default="test")
    ap.add_argument("--images", type=int, default=60)
    ap.add_argument("--split-seed", type=int, default=2)
    ap.add_argument("--noise-seed", type=int, default=123)
    ap.add_argument("--cycles", default="1,2,3")
    ap.add_argument("--iters", type=int, default=None, help="GRU iterations per cycle (default: the checkpoint's)")
    ap.add_argument("--metrics", default=None, help="training metrics.csv (default: CHECKPOINT/metrics.csv)")
    ap.add_argument("--out", default="benchmarks/demo_refiner")
    ap.add_argument("--name", default="results")
    ap.add_argument("--protocols", default="detector,paper")
    ap.add_argument("--polish", default=None, choices=("none", "dis"), help="default: the checkpoint's")
    ap.add_argument(
        "--baseline",
        default="benchmarks/baselines/results.json",
        help="the learning-free baseline's results.json to show beside (skipped when missing)",
    )
    args = ap.parse_args(argv)

    from scflow.demo import run_demo
    from scflow.io_utils import write_json_atomic, write_text_atomic
    from scflow.protocols import PROTOCOLS

    data, out = Path(args.data), Path(args.out)
    ensure_split(data, args.split, args.images, args.split_seed)
    runs = []
    for proto in args.protocols.split(","):
        for c in [int(x) for x in args.cycles.split(",")]:
            t0 = time.perf_counter()
            r = run_demo(
                out_dir=out / f"_work_{proto}_c{c}",
                checkpoint=args.checkpoint,
                device="cpu",
                seed=args.noise_seed,
                protocol=proto,
                cycles=c,
                iters=args.iters,
                polish=args.polish,
                figures=False,
                progress=False,
                log=lambda m: None,
                dataset_dir=data,
                split_name=args.split,
            )
            runs.append(
                {
                    "protocol": proto,
                    "cycles": c,
                    "iters": r["iters"],
                    "instances": r["instances"],
                    "passed_through": r["passed_through"],
                    "initial": r["initial"],
                    "refined": r["refined"],
                    "polish": r["polish"],
                    "network": r.get("network"),
                    "ms_per_object": r["ms_per_object"],
                    "wall_s": time.perf_counter() - t0,
                }
            )
            print(
                f"{proto}, cycles {c}: ADD(-S)-0.1d {r['initial']['add_0.1d']:.3f} -> "
                f"{r['refined']['add_0.1d']:.3f}, AR {r['initial']['ar']:.3f} -> {r['refined']['ar']:.3f}, "
                f"{r['ms_per_object']:.1f} ms/object"
                + (f" (network {r['network']['add_0.1d']:.3f}, AR {r['network']['ar']:.3f})" if "network" in r else ""),
                flush=True,
            )
    ckpt = Path(args.checkpoint)
    metrics = Path(args.metrics) if args.metrics else (ckpt if ckpt.is_dir() else ckpt.parent) / "metrics.csv"
    train = plot_training(metrics, out / "training_curve.png") if metrics.is_file() else None
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    except OSError:
        commit = ""
    commit = commit or os.environ.get("SCFLOW_COMMIT", "")  # a clean snapshot has no .git (test_eval.sh)
    res = {
        "checkpoint": str(args.checkpoint),
        "data": str(data),
        "split": args.split,
        "protocols": {p: list(PROTOCOLS[p]) for p in args.protocols.split(",")},
        "noise_seed": args.noise_seed,
        "runs": runs,
        "training": train,
        "hardware": hardware(),
        "commit": commit,
        "command": " ".join([os.path.basename(sys.executable), *sys.argv]),
    }
    lines = [
        f"# Demo refiner accuracy on a held-out synthetic split ({args.split}, {runs[0]['instances']} instances)",
        "",
        f"Checkpoint `{args.checkpoint}`; initial poses: the GT perturbed under each protocol "
        f"(scflow/protocols.py: {', '.join(f'{p} {v}' for p, v in res['protocols'].items())}; Euler deg, "
        f"x/y mm, z mm), seed {args.noise_seed}.",
        f"Hardware: {res['hardware']['cpu']}, {res['hardware']['threads']} threads, torch "
        f"{res['hardware']['torch']}, GPU: {res['hardware']['gpu']}. Commit {commit[:10]}.",
        "",
        "| protocol | method | cycles | iterations | ADD(-S)-0.1d initial | refined | BOP AR initial | refined "
        "| ms/object (CPU) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    base = baseline_rows(Path(args.baseline), args.split, args.noise_seed)
    for proto in args.protocols.split(","):
        for r in [r for r in runs if r["protocol"] == proto]:
            if r["network"]:  # the same run's poses before the polish; its time is inside the polished row's
                n = r["network"]
                lines.append(
                    f"| {proto} | scflow network | {r['cycles']} | {r['iters']} | {r['initial']['add_0.1d']:.3f} | "
                    f"{n['add_0.1d']:.3f} | {r['initial']['ar']:.3f} | {n['ar']:.3f} | – |"
                )
            method = "scflow + DIS polish" if r["polish"] == "dis" else "scflow"
            lines.append(
                f"| {proto} | {method} | {r['cycles']} | {r['iters']} | {r['initial']['add_0.1d']:.3f} | "
                f"{r['refined']['add_0.1d']:.3f} | {r['initial']['ar']:.3f} | {r['refined']['ar']:.3f} | "
                f"{r['ms_per_object']:.1f} |"
            )
        for b in base.get(proto, []):
            lines.append(
                f"| {proto} | learning-free DIS + RANSAC-PnP | – | {b['iters']} | {b['initial_add']:.3f} | "
                f"{b['refined_add']:.3f} | {b['initial_ar']:.3f} | {b['refined_ar']:.3f} | "
                f"{b['ms_per_object']:.1f} |"
            )
    res["baseline"] = base
    write_json_atomic(out / f"{args.name}.json", res)
    if train:
        lines += [
            "",
            f"Training: {train['steps']} steps; last 10% of the log: loss {train['final_loss_mean_last10pct']:.2f}, "
            f"point error on training crops {train['train_add0_mm_last10pct']:.1f} mm initial -> "
            f"{train['train_add_mm_last10pct']:.1f} mm refined. Curve: `training_curve.png`.",
        ]
    write_text_atomic(out / f"{args.name}.md", "\n".join(lines) + "\n")
    print(f"wrote {out / (args.name + '.json')} and .md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

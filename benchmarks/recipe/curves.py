"""Same-budget learning curves of training recipes: held-out ADD(-S)-0.1d against training CPU minutes.

Reads the `val.csv` that `scflow train --val-data ...` writes in each run folder (validation inside the loop:
the same fixed held-out crops in every run, both evaluation protocols) and writes, to --out:
curves.png (detector and paper protocol ADD(-S)-0.1d, and the flow error, against CPU minutes),
curves.csv (all rows of all runs, with the run's name) and curves.md (per run: the value at the budget, the
best value up to it, and where the best was).

    python benchmarks/recipe/curves.py --run A_today=/work/runs/A_today --run B=/work/runs/B_authors_mix \
        --budget-min 60 --out benchmarks/recipe
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path


def read_val(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return [{k: float(v) for k, v in r.items() if v not in ("", None)} for r in csv.DictReader(f)]


def at_budget(rows: list[dict], key: str, budget_s: float) -> dict:
    """The last validation at or before `budget_s` CPU seconds, and the best one up to it."""
    upto = [r for r in rows if r["cpu_s"] <= budget_s * 1.02]  # 2% slack: validations land between steps
    if not upto:
        return {"value": float("nan"), "best": float("nan"), "cpu_min": float("nan"), "step": 0}
    last = upto[-1]
    best = max(upto, key=lambda r: r[key])
    return {
        "value": last[key],
        "best": best[key],
        "best_step": int(best["step"]),
        "cpu_min": last["cpu_s"] / 60,
        "step": int(last["step"]),
        "crops": int(last.get("crops", 0)),
    }


def plot(runs: dict[str, list[dict]], out_png: Path, budget_min: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(14, 4))
    for name, rows in runs.items():
        x = [r["cpu_s"] / 60 for r in rows]
        for i, proto in enumerate(("detector", "paper")):
            ax[i].plot(x, [r[f"{proto}_add01"] for r in rows], marker="o", ms=3, lw=1.2, label=name)
        ax[2].plot(x, [r["detector_epe_px"] for r in rows], marker="o", ms=3, lw=1.2, label=name)
    first = next(iter(runs.values()))
    for i, proto in enumerate(("detector", "paper")):
        if first:
            ax[i].axhline(first[0][f"{proto}_add01_0"], color="grey", ls="--", lw=0.8, label="initial poses")
        ax[i].set(xlabel="training CPU minutes", ylabel="held-out ADD(-S)-0.1d", title=f"{proto} protocol")
        ax[i].axvline(budget_min, color="k", lw=0.5, ls=":")
    if first:
        ax[2].axhline(first[0]["detector_epe_px_0"], color="grey", ls="--", lw=0.8, label="zero flow")
    ax[2].set(xlabel="training CPU minutes", ylabel="flow end-point error (px, crop)", title="flow (detector)")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--run",
        action="append",
        required=True,
        metavar="NAME=DIR[+CPU_S]",
        help="a run folder with val.csv; +CPU_S shifts its CPU axis (a run that starts from another "
        "run's checkpoint: that run's CPU seconds up to it)",
    )
    ap.add_argument("--budget-min", type=float, default=60.0)
    ap.add_argument("--out", default="benchmarks/recipe")
    args = ap.parse_args(argv)

    from scflow.io_utils import atomic_path, write_text_atomic

    runs = {}
    for item in args.run:
        name, _, d = item.partition("=")
        d, _, off = d.partition("+")
        rows = read_val(Path(d) / "val.csv")
        for r in rows:
            r["cpu_s"] += float(off or 0.0)
        runs[name] = rows
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    plot(runs, out / "curves.png", args.budget_min)
    keys = sorted({k for rows in runs.values() for r in rows for k in r})
    with atomic_path(out / "curves.csv") as tmp, open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["run", *keys])
        w.writeheader()
        for name, rows in runs.items():
            for r in rows:
                w.writerow({"run": name, **{k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()}})
    b = args.budget_min * 60
    lines = [
        f"| run | CPU min (last validation <= {args.budget_min:g}) | step | crops | detector ADD(-S)-0.1d "
        "| best so far (step) | paper ADD(-S)-0.1d | detector mean ADD(-S) mm | detector flow EPE px |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, rows in runs.items():
        d = at_budget(rows, "detector_add01", b)
        p = at_budget(rows, "paper_add01", b)
        m = at_budget(rows, "detector_add_mm", b)
        e = at_budget(rows, "detector_epe_px", b)
        lines.append(
            f"| {name} | {d['cpu_min']:.1f} | {d['step']} | {d.get('crops', 0)} | {d['value']:.3f} | "
            f"{d['best']:.3f} ({d.get('best_step', 0)}) | {p['value']:.3f} | {m['value']:.1f} | "
            f"{e['value']:.2f} |"
        )
    if runs and next(iter(runs.values())):
        r0 = next(iter(runs.values()))[0]
        lines.append(
            f"| initial poses | | | | {r0['detector_add01_0']:.3f} | | {r0['paper_add01_0']:.3f} | "
            f"{r0['detector_add_mm_0']:.1f} | {r0['detector_epe_px_0']:.2f} (zero flow) |"
        )
    write_text_atomic(out / "curves.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

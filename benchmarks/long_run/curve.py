"""The shipped refiner's lineage as one learning curve: held-out ADD(-S)-0.1d (detector and paper protocols)
and flow end-point error against cumulative training CPU-hours, every run drawn from the point where it
started (its parent's CPU time at the checkpoint it was initialised from).

    python benchmarks/long_run/curve.py --out benchmarks/long_run/curve.png

Reads the committed val.csv of each run (state*/ and logs/). The held-out set is the same in every run
(256 fixed crops per protocol of the demo objects' `val` split), at each run's own crop size.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

HERE = Path(__file__).resolve().parent

# Phase 1 of the original demo refiner: 59 wall-minutes on 2 cores from scratch (benchmarks/demo_refiner/).
PHASE1_CPU_S = 2 * 3600.0
L2_AT_500_CPU_S = 238.3  # L2 (--init-from demo, lr 1e-3): training CPU at its best step 500 (session 4)

# name: (val.csv, parent name or None, parent step it started from, label, crop size)
RUNS = {
    "L3": ("state/val.csv", None, None, "L3: 64 px, from L2's best", 64),
    "L3a": ("logs/L3a_val.csv", "L3", 4000, "L3a: 64 px annealed", 64),
    "M128": ("state_crop128/val.csv", "L3", 4000, "M128: 128 px, from L3's best", 128),
    "M128a": ("logs/M128a_val.csv", "M128", 1500, "M128a: 128 px annealed", 128),
    "M128s": ("state_crop128_shading/val.csv", "M128", 1500, "M128s: 128 px + shading/blur aug.", 128),
    "M192a": ("state_crop192/val.csv", "M128", 1500, "M192a: 192 px annealed", 192),
    "M192s": ("state_crop192_shading/val.csv", "M192a", 750, "M192s: 192 px + shading (session-5 ship: 1000)", 192),
    "M192d": ("state_crop192_moredata/val.csv", "M192s", 1000, "M192d: + 2,500 more images", 192),
    "M192w": ("state_crop192_widehead/val.csv", "M192s", 1000, "M192w: M192d + 4x wider pose head", 192),
    "M192g": ("state_crop192_gn/val.csv", "M192s", 1000, "M192g: M192d with the Gauss-Newton pose", 192),
    "M256s": ("state_crop256_shading/val.csv", "M192s", 1000, "M256s: 256 px", 256),
    "M192w2": ("state_crop192_widehead2/val.csv", "M192w", 2750, "M192w2: M192w + 2nd anneal (shipped: 1250)", 192),
    "M192wz": ("state_crop192_widehead_disent/val.csv", "M192w", 2750, "M192wz: M192w2 + disentangled loss", 192),
    "M192w3": (
        "state_crop192_w3/val.csv",
        "M192w2",
        1250,
        "M192w3: 3rd anneal, 2,500 more images (shipped: 3000)",
        192,
    ),
    "M192e": ("state_crop192_wideenc/val.csv", "M192w2", 1250, "M192e: M192w3 with a 2x wider feature encoder", 192),
    "M192w4": ("state_crop192_w4/val.csv", "M192w3", 3000, "M192w4: 4th anneal from the session-8 ship", 192),
    "M192e2": ("state_crop192_wideenc2/val.csv", "M192e", 3000, "M192e2: M192e's 2nd anneal", 192),
    "M192c": ("state_crop192_cropscale/val.csv", "M192w2", 1250, "M192c: M192w3 with crop scale U(1.05, 1.15)", 192),
    "M192p": ("state_crop192_coarse/val.csv", "M192w3", 3000, "M192p: M192w4 with 1/4 detector noise", 192),
    "M192e3": ("state_crop192_wideenc3/val.csv", "M192e2", 3000, "M192e3: M192e's 3rd anneal", 192),
    "M192e4": ("state_crop192_wideenc4/val.csv", "M192e3", 3000, "M192e4: 4th anneal (session-13 ship: 3000)", 192),
    "M192e5": ("state_crop192_wideenc5/val.csv", "M192e4", 3000, "M192e5: 5th anneal", 192),
    "M192e6": ("state_crop192_wideenc6/val.csv", "M192e5", 3000, "M192e6: 6th anneal, 2,500 more images", 192),
    "M192e7": ("state_crop192_wideenc7/val.csv", "M192e6", 3000, "M192e7: 7th anneal, 2,500 more images", 192),
    "M192e7s": ("state_crop192_wideenc7s/val.csv", "M192e6", 3000, "M192e7s: M192e7 + small-object loss weight", 192),
    "M192e8": ("state_crop192_wideenc8/val.csv", "M192e7", 3000, "M192e8: 8th anneal, 2,500 more images", 192),
    "M192e9": ("state_crop192_wideenc9/val.csv", "M192e8", 3000, "M192e9: 9th anneal (session-18 ship: 3000)", 192),
    # A new lineage from scratch (parent "SCRATCH": its own CPU-hours from 0, drawn beside the tiny lineage's).
    "C128": ("state_cpu128/val.csv", "SCRATCH", None, "C128: `cpu` preset from scratch, 128 px, 7 roots", 128),
    "C192": ("state_cpu192/val.csv", "SCRATCH", None, "C192: C128 at 192 px (stopped, step 1,531)", 192),
    "C192f": ("state_cpu192f/val.csv", "C128", 10000, "C192f: C128's best at 192 px (session-22 ship: 3000)", 192),
    "C192g": ("state_cpu192g/val.csv", "C192f", 3000, "C192g: C192f's 2nd anneal, 2,500 more images", 192),
}
SCRATCH_COLOURS = {"C128": "black", "C192": "dimgrey", "C192f": "crimson", "C192g": "darkorange"}


def read(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return [{k: float(v) for k, v in row.items() if v not in ("", None)} for row in csv.DictReader(f)]


def offsets(rows: dict[str, list[dict]]) -> dict[str, float]:
    """Cumulative CPU seconds at each run's start."""
    out = {}
    for name, (_, parent, step, _, _) in RUNS.items():
        if parent is None:
            out[name] = PHASE1_CPU_S + L2_AT_500_CPU_S
            continue
        if parent == "SCRATCH":
            out[name] = 0.0
            continue
        prow = next(r for r in rows[parent] if int(r["step"]) == step)
        out[name] = out[parent] + prow["cpu_s"]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(HERE / "curve.png"))
    args = ap.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = {n: read(HERE / spec[0]) for n, spec in RUNS.items() if (HERE / spec[0]).is_file()}
    off = offsets(rows)
    plt.rcParams["axes.prop_cycle"] = plt.cycler(color=plt.cm.tab20.colors)  # one colour per run
    fig, axes = plt.subplots(1, 3, figsize=(15, 6.2))
    for name, rs in rows.items():
        x = [(off[name] + r["cpu_s"]) / 3600.0 for r in rs]
        lab = RUNS[name][3]
        # the from-scratch lineages stand out from the tiny lineage's 20+ colours
        style = dict(color=SCRATCH_COLOURS[name], lw=2.2) if name in SCRATCH_COLOURS else {}
        axes[0].plot(x, [r["detector_add01"] for r in rs], marker="o", ms=3, label=lab, **style)
        axes[1].plot(x, [r["paper_add01"] for r in rs], marker="o", ms=3, label=lab, **style)
        per64 = 64.0 / RUNS[name][4]  # EPE in pixels of a 64 px crop: comparable across crop sizes
        axes[2].plot(x, [r["detector_epe_px"] * per64 for r in rs], marker="o", ms=3, label=lab, **style)
    first = rows["L3"][0]
    for ax, key, title in (
        (axes[0], "detector_add01_0", "detector protocol: ADD(-S)-0.1d"),
        (axes[1], "paper_add01_0", "paper protocol: ADD(-S)-0.1d"),
    ):
        ax.axhline(first[key], color="grey", ls=":", label="initial poses")
        ax.set_title(title)
    axes[2].set_title("detector protocol: flow EPE (px of a 64 px crop)")
    for ax in axes:
        ax.set_xlabel("cumulative training CPU-hours (2-core AMD EPYC)")
        ax.grid(alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()  # one legend under the plots: 20+ runs cover any axes
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=7, frameon=False)
    fig.suptitle("Held-out crops of the demo objects (256 per protocol), the shipped refiner's lineage")
    fig.tight_layout(rect=(0, 0.27, 1, 1))
    fig.savefig(args.out, dpi=90)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

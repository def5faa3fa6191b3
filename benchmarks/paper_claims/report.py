"""Markdown report + PNG plots of a paper-claims run, rebuilt from its results.json alone (no training).

    python benchmarks/paper_claims/report.py OUT_DIR/results.json [--out DIR]

Writes DIR/report.md, robustness.png (Fig. 7a), iterations.png (Fig. 7b), training_curve.png (Fig. 8) and
occlusion.png (Fig. 9); DIR defaults to the folder of results.json. Every number comes from results.json;
accuracies are stored as fractions and shown in percent (points).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

ORDER = ("pfa", "free_regressor", "shape_pnp", "scflow")  # the paper's rows, weakest to strongest
PLOTTED = ("pfa", "scflow")
AGREE, DISAGREE, NA = "agrees", "disagrees", "not measured"


def pct(x) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100.0 * x:.1f}"


def _get(d: dict, *keys):
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


# ------------------------------------------------------------------------------------------ claims
def claims(res: dict) -> list[dict]:
    """[{claim, paper, ours, verdict, core}] for every claim; `core` marks the three of the spec."""
    v, paper = res.get("variants", {}), res.get("paper", {})
    out = []
    a, b = _get(v, "pfa", "table", "add_0.1d"), _get(v, "scflow", "table", "add_0.1d")
    need = paper.get("scflow_minus_pfa_min_points", 5.0)
    pa, pb = _get(paper, "ablation", "pfa", "add_0.1d"), _get(paper, "ablation", "scflow", "add_0.1d")
    out.append(
        {
            "claim": f"SCFlow beats PFA by >= {need:g} points ADD(-S)-0.1d",
            "core": True,
            "paper": f"{pct(pb)} vs {pct(pa)} (+{100 * (pb - pa):.1f})" if pa is not None and pb is not None else "-",
            "ours": "-" if a is None or b is None else f"{pct(b)} vs {pct(a)} ({100 * (b - a):+.1f})",
            "verdict": NA if a is None or b is None else (AGREE if 100 * (b - a) >= need else DISAGREE),
        }
    )
    accs = {n: _get(v, n, "table", "add_0.1d") for n in ORDER}
    if all(x is not None for x in accs.values()):
        ours = sorted(ORDER, key=lambda n: accs[n])
        strict = len(set(accs.values())) == len(ORDER)
        verdict = AGREE if strict and tuple(ours) == ORDER else DISAGREE
        ours_s = " < ".join(f"{n} {pct(accs[n])}" for n in ours)
    else:
        verdict, ours_s = NA, "-"
    out.append(
        {
            "claim": "ablation row ordering (ADD(-S)-0.1d) matches the paper",
            "core": True,
            "paper": " < ".join(ORDER),
            "ours": ours_s,
            "verdict": verdict,
        }
    )
    drops = {}
    for n in PLOTTED:
        rob = _get(v, n, "robustness") or {}
        lv = sorted(rob, key=float)
        if len(lv) >= 2 and rob[lv[0]].get("add_0.1d") is not None and rob[lv[-1]].get("add_0.1d") is not None:
            drops[n] = (lv[0], lv[-1], 100 * (rob[lv[0]]["add_0.1d"] - rob[lv[-1]]["add_0.1d"]))
    pd = paper.get("robustness_drop_points", {})
    out.append(
        {
            "claim": "SCFlow's ADD(-S)-0.1d drop from the smallest to the largest noise is smaller than PFA's",
            "core": True,
            "paper": f"{pd.get('scflow', '-')} vs {pd.get('pfa', '-')} points",
            "ours": "-"
            if len(drops) < 2
            else f"{drops['scflow'][2]:.1f} vs {drops['pfa'][2]:.1f} points "
            f"(noise x{drops['pfa'][0]} -> x{drops['pfa'][1]})",
            "verdict": NA if len(drops) < 2 else (AGREE if drops["scflow"][2] < drops["pfa"][2] else DISAGREE),
        }
    )
    i_p, i_s = _get(v, "pfa", "iterations", "2", "add_0.1d"), _get(v, "scflow", "iterations", "2", "add_0.1d")
    out.append(
        {
            "claim": "SCFlow beats PFA after 2 test iterations (Fig. 7b)",
            "core": False,
            "paper": "yes",
            "ours": "-" if i_p is None or i_s is None else f"{pct(i_s)} vs {pct(i_p)}",
            "verdict": NA if i_p is None or i_s is None else (AGREE if i_s > i_p else DISAGREE),
        }
    )
    occ_p, occ_s = _get(v, "pfa", "occlusion") or [], _get(v, "scflow", "occlusion") or []
    pairs = [(p, s) for p, s in zip(occ_p, occ_s) if p.get("add_0.1d") is not None and s.get("add_0.1d") is not None]
    wins = sum(s["add_0.1d"] >= p["add_0.1d"] for p, s in pairs)
    out.append(
        {
            "claim": "SCFlow at least as accurate as PFA in every visible-fraction bin (Fig. 9)",
            "core": False,
            "paper": "yes",
            "ours": f"{wins} of {len(pairs)} bins" if pairs else "-",
            "verdict": NA if not pairs else (AGREE if wins == len(pairs) else DISAGREE),
        }
    )
    cp, cs = _get(v, "pfa", "training_curve") or [], _get(v, "scflow", "training_curve") or []
    frac = paper.get("training_fraction_to_match_pfa", 0.2)
    steps = _get(res, "settings", "steps")
    if cp and cs and steps:
        target = max(cp, key=lambda r: r["step"])["add_0.1d"]
        reached = [r["step"] for r in sorted(cs, key=lambda r: r["step"]) if r["add_0.1d"] >= target]
        ours = f"first at step {reached[0]} of {steps}" if reached else "never"
        verdict = AGREE if reached and reached[0] <= frac * steps else DISAGREE
    else:
        ours, verdict = "-", NA
    out.append(
        {
            "claim": f"SCFlow reaches fully-trained PFA's accuracy within {frac:.0%} of the steps (Fig. 8)",
            "core": False,
            "paper": "20k of 100k steps",
            "ours": ours,
            "verdict": verdict,
        }
    )
    return out


# ------------------------------------------------------------------------------------------ plots
def _plot(path: Path, series: dict, xlabel: str, title: str, hline: tuple | None = None, xlog=False) -> None:
    """series {label: (xs, ys fractions)} -> PNG with accuracy in percent."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from scflow.io_utils import atomic_path

    fig, ax = plt.subplots(figsize=(5.5, 4), dpi=100)
    for label, (xs, ys) in series.items():
        pts = [(x, 100 * y) for x, y in zip(xs, ys) if y is not None]
        if pts:
            ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", label=label)
    if hline is not None:
        ax.axhline(100 * hline[1], color="grey", ls="--", lw=1, label=hline[0])
    if xlog:
        ax.set_xscale("log", base=2)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("ADD(-S)-0.1d [%]")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def _label(v: dict, n: str) -> str:
    return v[n].get("label", n) if n in v else n


def plots(res: dict, out: Path) -> dict[str, str]:
    v = res.get("variants", {})
    names = [n for n in PLOTTED if n in v]
    made = {}
    rob = {
        _label(v, n): (
            [float(k) for k in sorted(v[n].get("robustness", {}), key=float)],
            [v[n]["robustness"][k]["add_0.1d"] for k in sorted(v[n].get("robustness", {}), key=float)],
        )
        for n in names
    }
    if any(xs for xs, _ in rob.values()):
        _plot(
            out / "robustness.png",
            rob,
            "initial-noise scale (x paper's 15 deg / 15 mm / 50 mm)",
            "Robustness to initial-pose noise (Fig. 7a)",
        )
        made["robustness"] = "robustness.png"
    its = {
        _label(v, n): (
            [int(k) for k in sorted(v[n].get("iterations", {}), key=int)],
            [v[n]["iterations"][k]["add_0.1d"] for k in sorted(v[n].get("iterations", {}), key=int)],
        )
        for n in names
    }
    if any(xs for xs, _ in its.values()):
        _plot(out / "iterations.png", its, "test iterations", "Accuracy vs test iterations (Fig. 7b)", xlog=True)
        made["iterations"] = "iterations.png"
    occ = {
        _label(v, n): (
            [0.5 * (b["lo"] + b["hi"]) for b in v[n].get("occlusion", [])],
            [b["add_0.1d"] for b in v[n].get("occlusion", [])],
        )
        for n in names
    }
    if any(xs for xs, _ in occ.values()):
        _plot(
            out / "occlusion.png", occ, "visible fraction of the object (bin centre)", "Accuracy vs visibility (Fig. 9)"
        )
        made["occlusion"] = "occlusion.png"
    cur = {
        _label(v, n): (
            [r["step"] for r in v[n].get("training_curve", [])],
            [r["add_0.1d"] for r in v[n].get("training_curve", [])],
        )
        for n in names
    }
    if any(xs for xs, _ in cur.values()):
        final = _get(v, "pfa", "table", "add_0.1d")
        _plot(
            out / "training_curve.png",
            cur,
            "training step",
            "Held-out accuracy during training (Fig. 8)",
            hline=("PFA, fully trained", final) if final is not None else None,
        )
        made["training_curve"] = "training_curve.png"
    return made


# ------------------------------------------------------------------------------------------ markdown
def markdown(res: dict, made: dict) -> str:
    v, s, paper = res.get("variants", {}), res.get("settings", {}), res.get("paper", {})
    L = ["# SCFlow paper claims: reproduction report", ""]
    if res.get("status") != "complete":
        L += ["**Partial run**: some stages have not finished; missing numbers are shown as -.", ""]
    L += [
        f"Dataset `{s.get('dataset')}` (train split `{s.get('train_split')}`, test split `{s.get('test_split')}`, "
        f"{s.get('n_test_instances')} test instances); preset `{s.get('config')}`, crop {s.get('crop_size')} px, "
        f"{s.get('steps')} training steps (paper: {paper.get('steps', 100000):,}), batch {s.get('batch_size')}, "
        f"seed {s.get('seed')}; initial poses: {s.get('init_source')}.",
        "Accuracies in percent; ADD(-S) = ADD, or ADD-S for symmetric objects; AR = BOP19 average recall "
        "(- when the test split has no depth). The paper's numbers are YCB-V with PoseCNN initial poses.",
        "",
    ]
    L += ["## Claims", "", "| claim | paper | ours | verdict |", "|---|---|---|---|"]
    for c in claims(res):
        L.append(
            f"| {c['claim']}{'' if c['core'] else ' (additional)'} | {c['paper']} | {c['ours']} | **{c['verdict']}** |"
        )
    L += [
        "",
        "## Ablation table",
        "",
        "| variant | lookup | pose | test iters | ADD(-S) 0.05d | ADD(-S) 0.1d | BOP AR | paper 0.05d | paper 0.1d |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for n in ORDER:
        d, pp = v.get(n, {}), _get(paper, "ablation", n) or {}
        t = d.get("table", {})
        L.append(
            f"| {d.get('label', n)} | {d.get('lookup', '-')} | {d.get('pose', '-')} | {d.get('table_iters', '-')} | "
            f"{pct(t.get('add_0.05d'))} | {pct(t.get('add_0.1d'))} | {pct(t.get('ar'))} | "
            f"{pct(pp.get('add_0.05d'))} | {pct(pp.get('add_0.1d'))} |"
        )
    ini = res.get("initial") or {}
    if ini.get("main"):
        L.append(
            f"| initial poses (no refinement) | - | - | 0 | {pct(ini['main'].get('add_0.05d'))} | "
            f"{pct(ini['main'].get('add_0.1d'))} | - | - | - |"
        )
    names = [n for n in PLOTTED if n in v]

    def section(title, key, fig, head, rows):
        L.extend(["", f"## {title}", ""])
        if key in made:
            L.append(f"![{title}]({made[key]})")
            L.append("")
        L.append("| " + " | ".join(head) + " |")
        L.append("|" + "---|" * len(head))
        L.extend(rows)

    lv = sorted({k for n in names for k in v[n].get("robustness", {})}, key=float)
    section(
        "Robustness to initial noise (Fig. 7a)",
        "robustness",
        "",
        ["noise scale", "initial poses"] + [_label(v, n) for n in names],
        [
            f"| x{k} | {pct(_get(ini, 'levels', k, 'add_0.1d'))} | "
            + " | ".join(pct(_get(v, n, "robustness", k, "add_0.1d")) for n in names)
            + " |"
            for k in lv
        ],
    )
    its = sorted({k for n in names for k in v[n].get("iterations", {})}, key=int)
    section(
        "Test iterations (Fig. 7b)",
        "iterations",
        "",
        ["iterations"] + [_label(v, n) for n in names],
        [f"| {k} | " + " | ".join(pct(_get(v, n, "iterations", k, "add_0.1d")) for n in names) + " |" for k in its],
    )
    bins = v[names[0]].get("occlusion", []) if names else []
    section(
        "Occlusion (Fig. 9)",
        "occlusion",
        "",
        ["visible fraction"] + [f"{_label(v, n)} (n)" for n in names],
        [
            f"| {b['lo']:g}-{b['hi']:g} | "
            + " | ".join(
                f"{pct(_get(v, n, 'occlusion')[i]['add_0.1d'])} ({_get(v, n, 'occlusion')[i]['n']})"
                if i < len(_get(v, n, "occlusion") or [])
                else "-"
                for n in names
            )
            + " |"
            for i, b in enumerate(bins)
        ],
    )
    steps = sorted({r["step"] for n in names for r in v[n].get("training_curve", [])})
    cur = {n: {r["step"]: r["add_0.1d"] for r in v[n].get("training_curve", [])} for n in names}
    section(
        "Training curve (Fig. 8)",
        "training_curve",
        "",
        ["step"] + [_label(v, n) for n in names],
        [f"| {st} | " + " | ".join(pct(cur[n].get(st)) for n in names) + " |" for st in steps],
    )
    L += [
        "",
        "## Provenance",
        "",
        f"- command: `{res.get('command')}`",
        f"- git commit: {res.get('git_commit')}",
        f"- torch {res.get('torch')}; hardware: "
        + ", ".join(f"{k} {val}" for k, val in (res.get("hardware") or {}).items()),
        f"- stage wall times (s), total {res.get('total_seconds', 0):.0f}: "
        + ", ".join(f"{k} {val:.0f}" for k, val in (res.get("timings") or {}).items()),
    ]
    return "\n".join(L) + "\n"


def write_report(results_json: str | Path, out_dir: str | Path | None = None) -> Path:
    """Rebuild report.md and the PNGs from results.json; returns the report path."""
    from scflow.io_utils import write_text_atomic

    results_json = Path(results_json)
    res = json.loads(results_json.read_text())
    out = Path(out_dir) if out_dir is not None else results_json.parent
    out.mkdir(parents=True, exist_ok=True)
    made = plots(res, out)
    path = out / "report.md"
    write_text_atomic(path, markdown(res, made))
    return path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("results", help="results.json of a run (or its folder)")
    p.add_argument("--out", default=None, help="output folder (default: next to results.json)")
    a = p.parse_args(argv)
    path = Path(a.results)
    if path.is_dir():
        path = path / "results.json"
    if not path.is_file():
        print(f"error: {path}: results file not found", file=sys.stderr)
        return 2
    print(write_report(path, a.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Report assembly: ADD(-S) accuracies, AUC, per-object / overall dicts, table, plots, REPORT.json, ERRORS.csv.

Choices (documented for users in `scflow eval --help` and the report's "meta"):
- ADD(-S) accuracy at k*d uses BOP matching with error type `ad` (ADI for symmetric objects, ADD otherwise,
  inf when ||t_e - t_g|| >= d): per target instance, the estimate matched greedily (descending score,
  lowest error, strict e/d < k); accuracy = matched / n_targets of the object. Overall = mean over objects.
- Per-target rows (ERRORS.csv, the re/te medians, AUC): one estimate per target instance, never one given to
  another instance of the object (`bop19.pair_targets`): the estimate the BOP matching on ADD(-S) at 0.1 d
  assigns to it (status "matched"), else one the matching left unused, handed out in descending score to
  the free target with the lowest raw ADD(-S) ("paired"), else none ("unmatched": empty error columns,
  left out of the re/te medians, counted in n_unmatched = n_targets - n_with_estimate).
- AUC of ADD(-S): per target, the ADD(-S) error e (mm) of the estimate listed in ERRORS.csv (inf when
  none); accuracy(th) = fraction of targets with e < th; AUC = (1/100) * integral_0^100 accuracy(th) dth,
  computed exactly: mean over targets of max(0, 100 - e) / 100. (The PoseCNN "VOCap" variant takes the
  accuracy at the right end of each step and is larger by at most (largest e below 100) / (100 n).)
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from scflow.eval import bop19

ERROR_COLUMNS = ("add", "adds", "re", "te", "proj", "mssd", "mspd")
# gt_id: index in the image's scene_gt list; est_id: 0-based index of the paired estimate in the
# estimates given (the results file's rows in order), empty when unmatched; status: ErrorRow.status.
CSV_HEADER = "scene_id,im_id,obj_id," + ",".join(ERROR_COLUMNS) + ",gt_id,est_id,status"
AUC_MAX_MM = 100.0


@dataclass
class ErrorRow:
    """One target instance (a valid GT) and the raw errors (mm, deg, px) of the estimate paired with it
    (module docstring), or None when it has none."""

    scene_id: int
    im_id: int
    obj_id: int
    gt_id: int
    errors: dict[str, float] | None  # keys ERROR_COLUMNS + "ad" (the ADD(-S) value); None: no estimate
    matched: bool = False  # the estimate is the one the BOP matching on ADD(-S) at 0.1d gives this target
    est_id: int | None = None  # index of the paired estimate in the estimates given; None: unmatched

    @property
    def status(self) -> str:
        """'matched' (BOP ADD(-S)-0.1d match), 'paired' (a leftover estimate) or 'unmatched' (none)."""
        if self.errors is None:
            return "unmatched"
        return "matched" if self.matched else "paired"


def auc(errors_mm: Sequence[float], max_mm: float = AUC_MAX_MM) -> float:
    """Exact area under accuracy(th) = mean(e < th) for th in [0, max_mm], normalised to [0, 1]."""
    e = np.asarray(errors_mm, dtype=np.float64)
    if e.size == 0:
        return 0.0
    return float(np.mean(np.clip(max_mm - e, 0.0, max_mm) / max_mm))


def auc_vocap(errors_mm: Sequence[float], max_mm: float = AUC_MAX_MM) -> float:
    """The PoseCNN/DeepIM "VOCap" AUC (right-end step accuracy), for comparison with published tables."""
    e = np.sort(np.asarray(errors_mm, dtype=np.float64))
    n = e.size
    if n == 0:
        return 0.0
    acc = np.arange(1, n + 1) / n
    keep = e <= max_mm
    e, acc = e[keep], acc[keep]
    if e.size == 0:
        return 0.0
    mrec = np.concatenate([[0.0], e, [max_mm]])
    mpre = np.concatenate([[0.0], acc, [acc[-1]]])
    idx = np.nonzero(mrec[1:] != mrec[:-1])[0] + 1
    return float(np.sum((mrec[idx] - mrec[idx - 1]) * mpre[idx]) / max_mm)


def _median(values: list[float]) -> float | None:
    return float(np.median(values)) if values else None


def _mean(values: list[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def build_report(
    groups: Sequence[bop19.TargetGroup], rows: Sequence[ErrorRow], ar: bop19.AverageRecalls, meta: dict
) -> dict:
    """{"overall": {...}, "per_object": {"<obj_id>": {...}}, "meta": meta}; all accuracies in [0, 1]."""
    add_scores = {name: bop19.score(groups, "ad", [k]) for name, k in bop19.ADD_THRESHOLDS.items()}
    rete = bop19.score(groups, "rete", [5.0, 50.0])
    obj_ids = sorted(o for o, n in add_scores["0.1d"].obj_n.items() if n > 0)
    per_object: dict[str, dict] = {}
    for o in obj_ids:
        orows = [r for r in rows if r.obj_id == o]
        est = [r.errors for r in orows if r.errors is not None]
        ad = [r.errors["ad"] if r.errors is not None else math.inf for r in orows]
        adsv = [r.errors["adds"] if r.errors is not None else math.inf for r in orows]
        d = {f"add_{name}": s.obj_recall(o) for name, s in add_scores.items()}
        d.update(
            auc_add=auc(ad),
            auc_adds=auc(adsv),
            auc_add_vocap=auc_vocap(ad),
            ar_vsd=None if ar.obj_ar_vsd is None else ar.obj_ar_vsd[o],
            ar_mssd=ar.obj_ar_mssd[o],
            ar_mspd=ar.obj_ar_mspd[o],
            ar=ar.obj_ar(o),
            acc_5deg_5cm=rete.obj_recall(o),
            re_median_deg=_median([e["re"] for e in est]),
            te_median_mm=_median([e["te"] for e in est]),
            n_targets=add_scores["0.1d"].obj_n[o],
            n_with_estimate=len(est),
            n_unmatched=len(orows) - len(est),
        )
        per_object[str(o)] = d
    objs = list(per_object.values())
    est_all = [r.errors for r in rows if r.errors is not None]
    overall = {f"add_{name}": _mean([d[f"add_{name}"] for d in objs]) for name in bop19.ADD_THRESHOLDS}
    overall.update(
        auc_add=_mean([d["auc_add"] for d in objs]),
        auc_adds=_mean([d["auc_adds"] for d in objs]),
        auc_add_vocap=_mean([d["auc_add_vocap"] for d in objs]),
        ar_vsd=ar.ar_vsd,
        ar_mssd=ar.ar_mssd,
        ar_mspd=ar.ar_mspd,
        ar=ar.ar,
        acc_5deg_5cm=_mean([d["acc_5deg_5cm"] for d in objs]),
        re_median_deg=_median([e["re"] for e in est_all]),
        te_median_mm=_median([e["te"] for e in est_all]),
        n_targets=int(sum(d["n_targets"] for d in objs)),
        n_with_estimate=len(est_all),
        n_unmatched=int(sum(d["n_unmatched"] for d in objs)),
        n_objects=len(objs),
    )
    for k in ("add_0.05d", "add_0.1d", "add_0.2d", "add_0.5d", "auc_add", "auc_adds", "auc_add_vocap", "acc_5deg_5cm"):
        if overall[k] is None:
            overall[k] = 0.0
    return {"overall": overall, "per_object": per_object, "meta": meta}


# ------------------------------------------------------------------------------------------------ output
def _fmt(x: float) -> str:
    return repr(float(x)) if math.isfinite(x) else ("inf" if x > 0 else "nan")


def errors_csv_text(rows: Sequence[ErrorRow]) -> str:
    lines = [CSV_HEADER]
    for r in rows:
        vals = ["" for _ in ERROR_COLUMNS] if r.errors is None else [_fmt(r.errors[c]) for c in ERROR_COLUMNS]
        vals += [str(r.gt_id), "" if r.est_id is None else str(r.est_id), r.status]
        lines.append(f"{r.scene_id},{r.im_id},{r.obj_id}," + ",".join(vals))
    return "\n".join(lines) + "\n"


def write_errors_csv(path: str | os.PathLike, rows: Sequence[ErrorRow]) -> None:
    from scflow.io_utils import write_text_atomic

    write_text_atomic(path, errors_csv_text(rows))


def write_report_json(path: str | os.PathLike, report: dict) -> None:
    from scflow.io_utils import write_json_atomic

    write_json_atomic(path, report)


def _pct(x: float | None) -> str:
    return "   -" if x is None else f"{100.0 * x:5.1f}"


def _num(x: float | None, w: int = 6) -> str:
    return " " * (w - 1) + "-" if x is None else f"{x:{w}.2f}"


def format_table(report: dict) -> str:
    """Human-readable table (percentages), one row per object, then Avg. (ADD over objects, AR over targets)."""
    head = (
        f"{'obj':>6} {'n':>6} {'unm.':>5} {'.05d':>5} {'0.1d':>5} {'0.2d':>5} {'0.5d':>5} {'AUC':>5} "
        f"{'5/5':>5} {'VSD':>5} {'MSSD':>5} {'MSPD':>5} {'AR':>5} {'re°':>6} {'te mm':>6}"
    )
    lines = [
        "ADD(-S) accuracy [%] at k*diameter, AUC of ADD(-S) 0-100 mm, 5deg/5cm, BOP19 average recalls [%],",
        "median rotation / translation errors of the targets' paired estimates",
        head,
        "-" * len(head),
    ]

    def row(name: str, d: dict) -> str:
        unm = "-" if d.get("n_unmatched") is None else d["n_unmatched"]
        return (
            f"{name:>6} {d['n_targets']:>6} {unm:>5} {_pct(d['add_0.05d'])} {_pct(d['add_0.1d'])} "
            f"{_pct(d['add_0.2d'])} {_pct(d['add_0.5d'])} {_pct(d['auc_add'])} {_pct(d['acc_5deg_5cm'])} "
            f"{_pct(d['ar_vsd'])} {_pct(d['ar_mssd'])} {_pct(d['ar_mspd'])} {_pct(d['ar'])} "
            f"{_num(d['re_median_deg'])} {_num(d['te_median_mm'])}"
        )

    for o, d in sorted(report["per_object"].items(), key=lambda kv: int(kv[0])):
        lines.append(row(o, d))
    lines.append("-" * len(head))
    lines.append(row("Avg.", report["overall"]))
    lines.append("Avg.: ADD(-S), AUC, 5/5 = mean over objects; VSD, MSSD, MSPD, AR = BOP recalls over all targets")
    lines.append("unm. = targets left without an estimate (one estimate per target; not in the re/te medians)")
    return "\n".join(lines)


def curves(groups: Sequence[bop19.TargetGroup], key: str, thresholds: Sequence[float]) -> dict:
    """{"thresholds": [...], "overall": [...], "per_object": {obj: [...]}} recalls at each threshold."""
    scores = [bop19.score(groups, key, [th]) for th in thresholds]
    objs = sorted({g.obj_id for g in groups})
    return {
        "thresholds": list(thresholds),
        "overall": [s.recall for s in scores],
        "per_object": {o: [s.obj_recall(o) for s in scores] for o in objs},
    }


def write_plots(plot_dir: str | os.PathLike, groups: Sequence[bop19.TargetGroup], n_steps: int = 50) -> list[Path]:
    """accuracy vs threshold PNGs for ADD(-S) (fraction of d), MSSD (fraction of d), MSPD (px @ 640 px width)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from scflow.io_utils import atomic_path

    plot_dir = Path(plot_dir)
    plot_dir.mkdir(parents=True, exist_ok=True)
    frac = [0.5 * (i + 1) / n_steps for i in range(n_steps)]
    px = [50.0 * (i + 1) / n_steps for i in range(n_steps)]
    specs = [
        ("add", "ad", frac, "ADD(-S) threshold [fraction of diameter]"),
        ("mssd", "mssd", frac, "MSSD threshold [fraction of diameter]"),
        ("mspd", "mspd", px, "MSPD threshold [px at 640 px width]"),
    ]
    out = []
    for name, key, ths, xlabel in specs:
        c = curves(groups, key, ths)
        fig, ax = plt.subplots(figsize=(6, 4.5), dpi=100)
        if len(c["per_object"]) <= 30:
            for o, ys in c["per_object"].items():
                ax.plot(ths, ys, lw=0.8, alpha=0.6, label=f"obj {o}")
        ax.plot(ths, c["overall"], "k", lw=2.2, label="all targets")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("accuracy (recall)")
        ax.set_ylim(0, 1.02)
        ax.set_xlim(0, ths[-1])
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, ncol=2, loc="lower right")
        fig.tight_layout()
        path = plot_dir / f"{name}.png"
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png")
        plt.close(fig)
        out.append(path)
    return out

"""Collect benchmarks/finetune_own/run.sh's outputs (WORK/report_*.json, times.txt, the run's val.csv) into
results.json and results.md next to this file.

    python benchmarks/finetune_own/summarize.py /work/finetune_own
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path


def main(work: str) -> int:
    from scflow.hardware import describe
    from scflow.io_utils import write_json_atomic, write_text_atomic

    w, here = Path(work), Path(__file__).resolve().parent
    rep = {}
    for proto in ("detector", "paper"):
        for name in ("init", "demo", "best"):
            d = json.loads((w / f"report_{proto}_{name}.json").read_text())
            o = d["overall"]
            rep[f"{proto}/{name}"] = {
                "add_0.1d": o["add_0.1d"],
                "ar": o["ar"],
                "re_median_deg": o["re_median_deg"],
                "te_median_mm": o["te_median_mm"],
                "n_targets": o["n_targets"],
                "per_object_add_0.1d": {k: v["add_0.1d"] for k, v in d["per_object"].items()},
            }
    val = list(csv.DictReader(open(w / "runs" / "mine" / "val.csv")))
    best = json.loads((w / "runs" / "mine" / "best.json").read_text())["step"]
    times = (w / "times.txt").read_text().splitlines()
    res = {"reports": rep, "val": val, "best_step": best, "times": times, "hardware": describe()}
    write_json_atomic(here / "results.json", res)
    names = {"init": "initial poses (`scflow perturb`)", "demo": "demo refiner, untouched", "best": "fine-tuned"}
    lines = [
        "# Fine-tuning the demo refiner on two new objects (duck id 8, domino id 9): results",
        "",
        f"Test split ({rep['detector/init']['n_targets']} targets), `scflow eval`, one cycle. Hardware: "
        f"{res['hardware']['cpu']}, torch {res['hardware']['torch']}, CPU. Fine-tuned = `runs/mine/best` (step "
        f"{best} of 1,000).",
        "",
        "| protocol | poses | ADD(-S)-0.1d | BOP AR | median rotation error deg | median translation error mm "
        "| ADD(-S)-0.1d duck / domino |",
        "|---|---|---|---|---|---|---|",
    ]
    for key, r in rep.items():
        proto, name = key.split("/")
        po = r["per_object_add_0.1d"]
        lines.append(
            f"| {proto} | {names[name]} | {r['add_0.1d']:.3f} | {r['ar']:.3f} | {r['re_median_deg']:.2f} | "
            f"{r['te_median_mm']:.1f} | {po.get('8', 0):.3f} / {po.get('9', 0):.3f} |"
        )
    lines += ["", "Validation inside training (256 crops of `val`, in-loop ADD(-S)-0.1d):", ""]
    lines += ["| step | training CPU s | detector | paper |", "|---|---|---|---|"]
    lines += [
        f"| {v['step']} | {float(v['cpu_s']):.0f} | {float(v['detector_add01']):.3f} (from "
        f"{float(v['detector_add01_0']):.3f}) | {float(v['paper_add01']):.3f} |"
        for v in val
    ]
    lines += ["", "Wall time of each command (`times.txt`):", "", *[f"- {t}" for t in times]]
    write_text_atomic(here / "results.md", "\n".join(lines) + "\n")
    print(f"wrote {here / 'results.json'} and results.md")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1] if len(sys.argv) > 1 else "/work/finetune_own"))

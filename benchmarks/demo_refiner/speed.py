"""Speed of the shipped refiner against the learning-free baseline, as a user meets it: `scflow demo`.

Each run is a fresh `scflow demo --init-noise detector --no-figures --threads T` process, which refines the demo
split's 80 instances and runs the baseline on the same initial poses in the same process (mean time per object
of each: total / instances). Runs alternate `--polish dis` (the shipped default) and `--polish none` (the
network alone), `--runs` of each; the ratio is baseline time / refiner time within one process, its median over
the runs is the number reported. Nothing else should run on the machine (pause trainings with SIGSTOP).

    python benchmarks/demo_refiner/speed.py --runs 3 --out benchmarks/demo_refiner/speed
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from evaluate import hardware  # noqa: E402


def run_demo(out: Path, polish: str, threads: str, checkpoint: str, cycles: int | None) -> dict:
    cmd = [sys.executable, "-m", "scflow", "demo", "--init-noise", "detector", "--no-figures", "--no-progress"]
    cmd += ["--threads", threads, "--polish", polish, "--checkpoint", checkpoint, "--out", str(out)]
    cmd += [] if cycles is None else ["--cycles", str(cycles)]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    s = json.loads((out / "summary.json").read_text())
    return {
        "polish": polish,
        "cycles": s["cycles"],  # what ran, as `scflow demo` reports it
        "ms_per_object": s["ms_per_object"],
        "baseline_ms_per_object": s["baseline"]["ms_per_object"],
        "ratio": s["baseline"]["ms_per_object"] / s["ms_per_object"],
        "add_0.1d": s["refined"]["add_0.1d"],
        "instances": s["instances"],
        "stages_s": s["stages_s"],
    }


def summarise(rows: list[dict], polish: str) -> dict:
    sel = [r for r in rows if r["polish"] == polish]
    out = {}
    for k in ("ms_per_object", "baseline_ms_per_object", "ratio"):
        v = [r[k] for r in sel]
        out[k] = {"median": statistics.median(v), "min": min(v), "max": max(v)}
    return out


def write_md(path: Path, doc: dict) -> None:
    hw = doc["hardware"]
    lines = [
        "# Shipped refiner vs the learning-free baseline: time per object (`scflow demo`)",
        "",
        f"Machine: {hw.get('cpu', '?')} ({hw.get('cpu_count', '?')} cores), GPU: none used (device cpu), torch "
        f"{hw.get('torch', '?')}; `--threads {doc['threads']}`, cycles run {doc['cycles']}; "
        f"{doc['runs']} fresh processes per mode, alternating; "
        f"load average before / after {doc['load_before']} / {doc['load_after']}. "
        "Ratio = baseline ms / refiner ms in the same process (above 1: the refiner is faster).",
        "",
        "| mode | refiner ms/object (median, range) | baseline ms/object | ratio (median, range) | ADD(-S)-0.1d |",
        "|---|---|---|---|---|",
    ]
    for mode, label in (("dis", "network + polish (default)"), ("none", "network alone (`--polish none`)")):
        s = doc["summary"][mode]
        acc = next(r["add_0.1d"] for r in doc["runs_detail"] if r["polish"] == mode)
        a, b, c = s["ms_per_object"], s["baseline_ms_per_object"], s["ratio"]
        lines.append(
            f"| {label} | {a['median']:.1f} ({a['min']:.1f}-{a['max']:.1f}) | {b['median']:.1f} "
            f"({b['min']:.1f}-{b['max']:.1f}) | **{c['median']:.2f}x** ({c['min']:.2f}-{c['max']:.2f}) | {acc:.3f} |"
        )
    lines += ["", f"`{doc['command']}`", ""]
    from scflow.io_utils import write_text_atomic

    write_text_atomic(path, "\n".join(lines))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--threads", default="1")
    ap.add_argument("--checkpoint", default="demo")
    # A training checkpoint carries no inference record, so `scflow demo` runs it with 1 cycle: session 22 timed
    # its candidate that way and reported the 2-cycle ship at about half its real network time. Give --cycles
    # for such a candidate; the cycles that ran are written beside the times.
    ap.add_argument("--cycles", type=int, default=None, help="refinement cycles (default: the checkpoint's)")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/demo_refiner/speed"))
    a = ap.parse_args(argv)
    load_before = [round(x, 2) for x in os.getloadavg()]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(a.runs):
            for polish in ("dis", "none"):
                rows.append(run_demo(Path(tmp) / f"{polish}_{r}", polish, a.threads, a.checkpoint, a.cycles))
                print(polish, r, f"{rows[-1]['ms_per_object']:.1f} ms vs {rows[-1]['baseline_ms_per_object']:.1f}")
    doc = {
        "command": "python benchmarks/demo_refiner/speed.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "hardware": {k: v for k, v in hardware().items() if k != "threads"},  # this process's, not the runs'
        "threads": a.threads,
        "cycles": sorted({r["cycles"] for r in rows}),
        "runs": a.runs,
        "load_before": load_before,
        "load_after": [round(x, 2) for x in os.getloadavg()],
        "summary": {m: summarise(rows, m) for m in ("dis", "none")},
        "runs_detail": rows,
    }
    from scflow.io_utils import write_json_atomic

    a.out.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(a.out.with_suffix(".json"), doc)
    write_md(a.out.with_suffix(".md"), doc)
    print(a.out.with_suffix(".md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

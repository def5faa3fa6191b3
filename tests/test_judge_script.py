"""benchmarks/long_run/judge.py: its table puts each number under its own heading."""

from __future__ import annotations

import importlib.util
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "long_run" / "judge.py"
spec = importlib.util.spec_from_file_location("judge", SCRIPT)
judge = importlib.util.module_from_spec(spec)
spec.loader.exec_module(judge)


def test_report_columns_follow_the_heading_order():
    v = {"own val": {"detector": 0.1, "paper": 0.2}, "foreign-like val": {"detector": 0.3, "paper": 0.4}}
    scores = {s: {p: {"add_0.1d": x, "ar": x + 0.5, "per_seed": [x]} for p, x in d.items()} for s, d in v.items()}
    md = judge.report(
        {
            "cand": {"checkpoint": "demo", "scores": scores, "hardware": "cpu", "polish": {"min_box_px": 60.0}},
            "old": {"checkpoint": "demo", "scores": scores, "hardware": "cpu"},
        }
    )
    head = next(line for line in md.splitlines() if line.startswith("| checkpoint"))
    row = next(line for line in md.splitlines() if line.startswith("| cand"))
    assert head.split(" | ")[1:] == [
        "box gate",
        "own val detector",
        "own val paper",
        "foreign-like val detector",
        "foreign-like val paper |",
    ]
    assert row == "| cand | 60 px | 0.100 (0.600) | 0.200 (0.700) | 0.300 (0.800) | 0.400 (0.900) |"
    assert "| old | none | 0.100" in md
    assert set(judge.SETS[1][3]) == {123, 124} and judge.SETS[0][2] == "val"  # never a test split of the own data

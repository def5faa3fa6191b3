"""benchmarks/long_run/netval.py: each number sits under its own heading; it never scores the own data's test split."""

from __future__ import annotations

import importlib.util
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "long_run" / "netval.py"
spec = importlib.util.spec_from_file_location("netval", SCRIPT)
netval = importlib.util.module_from_spec(spec)
spec.loader.exec_module(netval)


def test_report_columns_follow_the_heading_order():
    v = {"own val": {"detector": 0.1, "paper": 0.2}, "foreign-like val A+B": {"detector": 0.3, "paper": 0.4}}
    scores = {s: {p: {"add_0.1d": x, "ar": x + 0.5} for p, x in d.items()} for s, d in v.items()}
    md = netval.report(
        {
            "cand": {"checkpoint": "a.json", "step": 5500, "cpu_h": 4.0444, "scores": scores, "hardware": "cpu"},
            "ship": {"checkpoint": "demo", "step": None, "cpu_h": None, "scores": scores, "hardware": "cpu"},
        }
    )
    head = next(line for line in md.splitlines() if line.startswith("| checkpoint"))
    assert head.split(" | ")[1:] == [
        "step",
        "training CPU-h",
        "own val detector",
        "own val paper",
        "foreign-like val A+B detector",
        "foreign-like val A+B paper |",
    ]
    assert "| cand | 5,500 | 4.04 | 0.100 (0.600) | 0.200 (0.700) | 0.300 (0.800) | 0.400 (0.900) |" in md
    assert "| ship |  |  | 0.100 (0.600)" in md


def test_validation_sets_only():
    own = [s for s in netval.SETS if s[1].endswith("demo_synth")]
    assert own and all(split == "val" for _, _, split in own)
    assert all("foreign_val" in data for name, data, _ in netval.SETS if name.startswith("foreign"))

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
        "polish: box gate, depth blend",
        "own val detector",
        "own val paper",
        "foreign-like val detector",
        "foreign-like val paper |",
    ]
    assert row == "| cand | 60 px | 0.100 (0.600) | 0.200 (0.700) | 0.300 (0.800) | 0.400 (0.900) |"
    assert "| old | none | 0.100" in md
    blend = judge.report(
        {
            "b": {
                "checkpoint": "demo",
                "scores": scores,
                "hardware": "cpu",
                "polish": {"min_box_px": 60.0, "depth_blend": 0.2},
            }
        }
    )
    assert "| b | 60 px, depth blend 0.2 | 0.100" in blend


def test_polish_set_changes_one_field_with_its_type():
    import dataclasses

    import pytest

    from scflow.polish import POLISH_PARAMS

    p = judge.polish_params(POLISH_PARAMS, ["depth_blend=0.2", "iters=3", "occlusion=false", "small_keep=depth"])
    assert (p.depth_blend, p.iters, p.occlusion, p.small_keep) == (0.2, 3, False, "depth")
    assert dataclasses.replace(p, depth_blend=0.0, iters=2, occlusion=True, small_keep="pose") == POLISH_PARAMS
    with pytest.raises(SystemExit, match="no_such"):
        judge.polish_params(POLISH_PARAMS, ["no_such=1"])
    assert set(judge.SETS[1][3]) == {123, 124} and judge.SETS[0][2] == "val"  # never a test split of the own data

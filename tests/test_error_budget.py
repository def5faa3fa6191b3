"""benchmarks/error_budget.py: replacing parts of a pose keeps the others exactly."""

import importlib.util
from pathlib import Path

import numpy as np

from scflow.bop.results import PoseEstimate

spec = importlib.util.spec_from_file_location(
    "error_budget", Path(__file__).resolve().parents[1] / "benchmarks" / "error_budget.py"
)
eb = importlib.util.module_from_spec(spec)
spec.loader.exec_module(eb)


def test_mix_takes_exactly_the_chosen_parts():
    R0, R1 = np.eye(3), np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    e0 = PoseEstimate(1, 2, 3, 0.5, R0, np.array([30.0, -20.0, 600.0]), 0.1)
    gt = PoseEstimate(1, 2, 3, 1.0, R1, np.array([10.0, 40.0, 800.0]))
    m = eb.mix(e0, gt, rot=False, direction=False, depth=True)
    assert np.allclose(m.t, [40.0, -80.0 / 3.0, 800.0]) and np.array_equal(m.R, R0)  # same ray, GT depth
    m = eb.mix(e0, gt, rot=True, direction=True, depth=False)
    assert np.allclose(m.t, [7.5, 30.0, 600.0]) and np.array_equal(m.R, R1)  # GT ray, initial depth
    m = eb.mix(e0, gt, True, True, True)
    assert np.allclose(m.t, gt.t) and (m.score, m.time) == (0.5, 0.1)  # the estimate's own fields stay
    assert len(eb.PARTS) == 8 and len({p[1:] for p in eb.PARTS}) == 8  # every combination once

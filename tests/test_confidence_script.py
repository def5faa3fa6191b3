"""benchmarks/demo_refiner/confidence.py: the bootstrap over images, on hand-made hit counts."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "demo_refiner" / "confidence.py"
spec = importlib.util.spec_from_file_location("confidence", SCRIPT)
conf = importlib.util.module_from_spec(spec)
spec.loader.exec_module(conf)


def test_add01_is_the_mean_over_objects_of_hits_over_targets():
    # object 1: 3 of 4 over two images, object 2: 0 of 1 -> (0.75 + 0) / 2
    assert conf.add01([{1: (2, 2), 2: (0, 1)}, {1: (1, 2)}]) == 0.375
    assert conf.add01([{1: (0, 0)}]) != conf.add01([{1: (0, 0)}])  # no targets: NaN, not 0


def test_bootstrap_interval_covers_the_value_and_a_paired_difference_of_equal_results_is_zero():
    rng = np.random.default_rng(1)
    a = {(0, i): {1 + i % 3: (int(rng.integers(0, 4)), 3)} for i in range(40)}
    r = conf.bootstrap(a, a, draws=300)
    lo, hi = r["results"]["ci95"]
    assert lo < r["results"]["add_0.1d"] < hi and 0.05 < hi - lo < 0.5
    assert r["difference"]["add_0.1d"] == 0.0 and r["difference"]["ci95"] == [0.0, 0.0]
    assert r["images"] == 40 and r["targets"] == 120
    better = {k: {o: (n, n) for o, (_, n) in v.items()} for k, v in a.items()}  # every target hit
    d = conf.bootstrap(better, a, draws=300)["difference"]
    assert d["ci95"][0] > 0 and np.isclose(d["add_0.1d"], 1.0 - r["results"]["add_0.1d"])


def test_results_merge_keeps_the_other_entries_and_writes_nothing_when_the_report_fails(tmp_path):
    import json

    import pytest

    from scflow.io_utils import merge_results

    def report(doc):
        return "|".join(f"{k}={v}" for k, v in sorted(doc.items()))

    out = tmp_path / "res"
    assert merge_results(out, "a", 1, report) == "a=1"
    assert merge_results(out, "b", 2, report) == "a=1|b=2"
    assert merge_results(out, "a", 3, report) == "a=3|b=2"
    assert json.loads(out.with_suffix(".json").read_text()) == {"a": 3, "b": 2}
    with pytest.raises(ZeroDivisionError):
        merge_results(out, "c", 4, lambda doc: 1 / 0)
    assert json.loads(out.with_suffix(".json").read_text()) == {"a": 3, "b": 2}
    assert out.with_suffix(".md").read_text() == "a=3|b=2"

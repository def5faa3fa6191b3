"""benchmarks/speed.py: the whole script at toy scale (tiny preset, --quick) and its JSON schema; the
target verdicts and ratios (closed forms); the Refiner's --precision / --channels-last options, and
float32 pose geometry under bf16 autocast."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def _load(name: str):
    if str(BENCH) not in sys.path:
        sys.path.insert(0, str(BENCH))
    spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


REPORT = _load("speed_report")


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("speed")
    cmd = [
        sys.executable,
        str(BENCH / "speed.py"),
        "--presets",
        "tiny",
        "--batch-sizes",
        "1,2",
        "--quick",
        "--device",
        "cpu",
        "--memory-instances",
        "5",
        "--out",
        str(out),
    ]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    return json.loads((out / "speed.json").read_text()), (out / "speed.md").read_text()


def test_quick_run_json_schema(quick_run):
    res, md = quick_run
    assert res["schema"] == 1
    for k in ("cpu", "cpu_count", "torch_threads", "torch", "gpu", "device"):
        assert k in res["meta"]
    rows = {(r["preset"], r["method"], r["batch"]): r for r in res["results"]}
    assert set(rows) == {("tiny", m, b) for m in ("scflow", "pfa") for b in (1, 2)}
    for (_, method, b), r in rows.items():
        e = r["e2e"]
        assert e["runs"] >= 1 and e["median_s_per_call"] > 0
        assert e["ms_per_object"] == pytest.approx(1000 * e["median_s_per_call"] / b)
        assert e["objects_per_s"] == pytest.approx(b / e["median_s_per_call"])
        assert r["iters"] == (12 if method == "pfa" else 3)
        prof = r["stages_ms_per_object"]
        assert {"crop", "render", "fnet", "cnet", "correlation", "lookup", "update"} <= set(prof)
        assert ("pnp" in prof) == (method == "pfa") and ("pose_head" in prof) == (method == "scflow")
        assert all(v >= 0 for v in prof.values())
        if b == 1:  # the stage-by-stage profile reproduces the model's own forward pass
            assert r["profile_check_max_abs_diff"] < 1e-3
    for q in res["ratios"]:
        s, p = rows[("tiny", "scflow", q["batch"])], rows[("tiny", "pfa", q["batch"])]
        assert q["ratio"] == pytest.approx(s["e2e"]["ms_per_object"] / p["e2e"]["ms_per_object"])
    steps = {a["step"] for a in res["ablations"]}
    assert {"batched rendering", "channels_last", "lookup without Python loops over pixels"} <= steps
    look = next(a for a in res["ablations"] if a["step"].startswith("lookup"))
    assert "max |diff| 0.0e+00" in look["note"] or float(look["note"].split("max |diff| ")[1]) < 1e-5
    mem = [q for q in res["memory"] if "error" not in q]
    assert {q["instances"] for q in mem} == {1, 2, 5}
    big = next(q for q in mem if q["instances"] == 5)
    assert big["budget_mb"] == 512 and big["within_budget"] == (big["peak_mb"] <= 512)
    assert {t["status"] for t in res["targets"]} <= {"pass", "miss", "not measured"}
    assert "## Targets" in md and "## Per stage" in md and "| tiny | scflow | 2 |" in md


def test_verdicts_and_ratios_closed_form():
    assert REPORT._verdict(24.0, "<=", 30.0) == ("pass", "20% under")
    assert REPORT._verdict(45.0, "<=", 30.0) == ("miss", "50% over")
    assert REPORT._verdict(30.0, ">=", 60.0) == ("miss", "50% short")
    assert REPORT._verdict(None, "<=", 1.0) == ("not measured", "")

    def row(method, ms, prof):
        return {
            "preset": "cpu",
            "method": method,
            "batch": 1,
            "stages_ms_per_object": prof,
            "e2e": {"ms_per_object": ms, "objects_per_s": 1000.0 / ms},
        }

    rows = [row("scflow", 40.0, {"update": 30.0, "render": 10.0}), row("pfa", 100.0, {"pnp": 1.0})]
    q = REPORT.ratios(rows)
    assert q == [{"preset": "cpu", "batch": 1, "scflow_ms_per_object": 40.0, "pfa_ms_per_object": 100.0, "ratio": 0.4}]
    res = {"meta": {"device": "cpu"}, "results": rows, "ratios": q}
    t = {x["target"]: x for x in REPORT.targets(res)}
    b1 = t["CPU preset, batch 1, 8 iterations, end to end with rendering"]
    assert (b1["status"], b1["by"], b1["dominant_stage"]) == ("miss", "33% over", "update")
    assert t["CPU preset, batch 32"]["status"] == "not measured"
    assert t["SCFlow time / PFA time, cpu batch 1"]["status"] == "pass"


def test_structural_ratio_closed_form():
    """shared 10 ms; PFA: 12 iterations of 2 ms + PnP 6 -> 40 ms; SCFlow: 8 iterations of 3 ms -> 34 ms.
    With PFA's iteration cost SCFlow would take 10 + 8*2 = 26 ms: structural 26/40, profiled 34/40."""

    def row(method, iters, prof):
        return {
            "preset": "cpu",
            "method": method,
            "batch": 8,
            "iters": iters,
            "stages_ms_per_object": prof,
            "e2e": {"ms_per_object": sum(prof.values()), "objects_per_s": 1.0},
        }

    rows = [
        row("scflow", 8, {"fnet": 6.0, "render": 4.0, "update": 16.0, "pose_head": 8.0}),
        row("pfa", 12, {"fnet": 6.0, "render": 4.0, "update": 18.0, "lookup": 6.0, "pnp": 6.0}),
    ]
    (q,) = REPORT.structural_ratios(rows)
    assert q["shared_ms"] == 10.0 and q["pfa_iteration_ms"] == 2.0 and q["scflow_iteration_ms"] == 3.0
    assert q["structural_ratio"] == pytest.approx(26.0 / 40.0) and q["profiled_ratio"] == pytest.approx(34.0 / 40.0)
    assert REPORT.structural_ratios(rows[:1]) == []


def test_precision_option_validation():
    from scflow.errors import InputError
    from scflow.runtime import check_precision

    cpu = torch.device("cpu")
    assert check_precision("fp32", cpu) == "fp32" and check_precision("bf16", cpu) == "bf16"
    with pytest.raises(InputError, match="fp16 needs a CUDA device"):
        check_precision("fp16", cpu)
    with pytest.raises(InputError, match="unknown precision"):
        check_precision("fp8", cpu)


def test_refine_cli_has_precision_and_channels_last():
    import argparse

    from scflow.commands import refine as cmd

    p = argparse.ArgumentParser()
    cmd.add_arguments(p)
    a = p.parse_args(["DS", "--init", "a.csv", "--out", "b.csv", "--precision", "bf16", "--channels-last", "--compile"])
    assert a.precision == "bf16" and a.channels_last is True and a.compile is True
    assert p.parse_args(["DS", "--init", "a.csv", "--out", "b.csv"]).precision == "fp32"


def test_pose_geometry_stays_float32_under_bf16_autocast():
    """An untrained head outputs the exact identity update, so under bf16 autocast the refined pose must
    still be T0 to float32 precision: a bf16 matmul dR @ R0 would round R0's entries by ~1e-3."""
    from scipy.spatial.transform import Rotation

    from scflow.config import get_preset
    from scflow.model.scflow import SCFlow

    torch.manual_seed(0)
    cfg, _ = get_preset("tiny")
    net = SCFlow(cfg).eval()
    S, B = cfg.crop_size, 2
    K = torch.tensor([[80.0, 0, 31.5], [0, 80.0, 31.5], [0, 0, 1]]).expand(B, 3, 3)
    T0 = torch.eye(4).repeat(B, 1, 1)
    T0[:, :3, :3] = torch.tensor(Rotation.random(B, random_state=1).as_matrix(), dtype=torch.float32)
    T0[:, :3, 3] = torch.tensor([3.7, -2.9, 601.3])
    depth = torch.zeros(B, S, S)
    depth[:, 20:44, 20:44] = 601.3
    img = torch.rand(B, 3, S, S)
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        poses = net(img, img, depth, K, T0, torch.zeros(B, dtype=torch.long))["poses"]
    assert poses[-1].dtype == torch.float32
    assert (poses[-1] - T0).abs().max() < 1e-4

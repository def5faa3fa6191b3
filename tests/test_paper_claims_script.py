"""benchmarks/paper_claims: the whole script end to end at toy scale (tiny preset, 4 steps, 11 synthetic
images), results.json structure and internal consistency, resume/skip, report rebuilt from results.json,
and the pieces with closed forms (initial-pose noise, target subsets, claim verdicts)."""

from __future__ import annotations

import copy
import importlib.util
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "paper_claims"


def _load(name: str):
    if str(BENCH) not in sys.path:
        sys.path.insert(0, str(BENCH))
    spec = importlib.util.spec_from_file_location(f"paper_claims_{name}", BENCH / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


RUN, REPORT = _load("run"), _load("report")
SCALES = ["0.5", "1", "1.5", "2"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Two small demo objects; 8 training and 3 test images (320x240) with depth, so AR is computed."""
    from scflow.assets import demo_models_dir
    from scflow.synth import synthesize

    root = tmp_path_factory.mktemp("pc_data")
    src = root / "models_src"
    src.mkdir()
    info = json.loads((demo_models_dir() / "models_info.json").read_text())
    for k in ("5", "6"):
        for ext in (".ply", ".png"):
            f = demo_models_dir() / f"obj_{int(k):06d}{ext}"
            if f.exists():
                shutil.copy(f, src)
    (src / "models_info.json").write_text(json.dumps({k: info[k] for k in ("5", "6")}))
    kw = dict(objects_per_image=(1, 2), width=320, height=240, progress=False)
    synthesize(src, root / "ds", "train", n_images=8, seed=0, **kw)
    synthesize(src, root / "ds", "test", n_images=3, seed=1, **kw)
    return root / "ds"


def _argv(ds, out, steps=4):
    return [
        "--dataset",
        str(ds),
        "--config",
        "tiny",
        "--steps",
        str(steps),
        "--batch-size",
        "2",
        "--seed",
        "0",
        "--out",
        str(out),
        "--eval-every",
        "2",
        "--iters",
        "1,2,4",
        "--free-iters",
        "4",
        "--shape-iters",
        "2",
        "--device",
        "cpu",
        "--no-progress",
    ]


@pytest.fixture(scope="module")
def run_dir(dataset, tmp_path_factory):
    n = torch.get_num_threads()
    torch.set_num_threads(1)  # the tiny model gains nothing from threads on a shared 2-core machine
    try:
        out = tmp_path_factory.mktemp("pc_out") / "run"
        assert RUN.main(_argv(dataset, out)) == 0
        yield out
    finally:
        torch.set_num_threads(n)


# ------------------------------------------------------------------------------------------ end to end
def test_results_json_structure_and_consistency(run_dir):
    res = json.loads((run_dir / "results.json").read_text())
    assert res["schema"] == RUN.SCHEMA and res["status"] == "complete"
    assert (
        res["command"].startswith("python benchmarks/paper_claims/run.py --dataset ") and "--steps 4" in res["command"]
    )
    assert res["torch"] == torch.__version__
    assert res["hardware"]["cpu_count"] >= 1 and res["hardware"]["torch_threads"] >= 1
    assert res["git_commit"] is None or len(res["git_commit"]) == 40
    s = res["settings"]
    assert (s["steps"], s["batch_size"], s["seed"], s["crop_size"], s["noise_scales"]) == (
        4,
        2,
        0,
        64,
        [0.5, 1, 1.5, 2],
    )
    n_inst = s["n_test_instances"]
    assert n_inst >= 3
    assert set(res["variants"]) == set(RUN.VARIANTS)
    for name, v in res["variants"].items():
        assert (v["lookup"], v["pose"]) == RUN.VARIANTS[name][:2]
        assert v["table_iters"] == (4 if v["lookup"] == "free" else 2)
        assert v["train"]["step"] == 4
        t = v["table"]
        for k in ("add_0.05d", "add_0.1d", "ar"):
            assert 0.0 <= t[k] <= 1.0
        assert t["add_0.05d"] <= t["add_0.1d"] <= t["add_0.2d"]
        assert t["n_targets"] == n_inst
        assert sorted(v["iterations"], key=int) == ["1", "2", "4"]
        # the table is the iterations study at the table count (same refinement, same poses)
        assert v["iterations"][str(v["table_iters"])]["auc_add"] == pytest.approx(t["auc_add"], abs=1e-12)
        assert len(v["occlusion"]) == 5 and sum(b["n"] for b in v["occlusion"]) == n_inst
        assert res["timings"][f"train/{name}"] > 0 and f"eval/{name}/main" in res["timings"]
    for name in ("pfa", "scflow"):
        v = res["variants"][name]
        assert list(v["robustness"]) == SCALES
        assert v["robustness"]["1"]["add_0.1d"] == v["table"]["add_0.1d"]
        # more initial noise, worse AUC (the same draws, scaled)
        aucs = [v["robustness"][k]["auc_add"] for k in SCALES]
        assert aucs[0] > aucs[-1]
        assert [r["step"] for r in v["training_curve"]] == [2, 4]
        # the last snapshot is the final checkpoint: evaluated independently, the same numbers
        assert v["training_curve"][-1]["auc_add"] == pytest.approx(v["table"]["auc_add"], abs=1e-12)
    # shape+pnp runs PnP inside its training loop (its lookup follows the PnP pose), so its weights, and
    # its results, differ from free+pnp's after the same steps on the same data
    it1 = {n: res["variants"][n]["iterations"]["1"]["auc_add"] for n in ("pfa", "shape_pnp")}
    assert it1["pfa"] != pytest.approx(it1["shape_pnp"], abs=1e-9)
    # the unrefined initial poses: one row per level, noisier levels worse, the main level = x1
    ini = res["initial"]
    assert sorted(ini["levels"], key=float) == SCALES and ini["main"]["n_targets"] == n_inst
    assert ini["levels"]["1"] == ini["main"]
    assert ini["levels"][SCALES[0]]["auc_add"] > ini["levels"][SCALES[-1]]["auc_add"]
    report = (run_dir / "report.md").read_text()
    assert "| initial poses (no refinement) |" in report


def test_init_csvs_written_first(run_dir):
    from scflow.bop.results import read_results_csv

    res = json.loads((run_dir / "results.json").read_text())
    rows = {k: read_results_csv(run_dir / "inits" / f"noise_x{k}.csv") for k in SCALES}
    assert all(len(r) == res["settings"]["n_test_instances"] for r in rows.values())
    refined = read_results_csv(run_dir / "evals" / "scflow" / "refined_it2.csv")
    assert [(e.scene_id, e.im_id, e.obj_id) for e in refined] == [(e.scene_id, e.im_id, e.obj_id) for e in rows["1"]]


def test_report_rebuilt_from_results_only(run_dir, tmp_path):
    text = (run_dir / "report.md").read_text()
    for png in ("robustness", "iterations", "occlusion", "training_curve"):
        assert (run_dir / f"{png}.png").stat().st_size > 1000
    (run_dir / "report.md").unlink()
    (run_dir / "robustness.png").unlink()
    assert REPORT.main([str(run_dir / "results.json")]) == 0
    assert (run_dir / "report.md").read_text() == text and (run_dir / "robustness.png").is_file()
    # numbers come from results.json: edit it, rebuild elsewhere, see the edit and the changed verdict
    res = json.loads((run_dir / "results.json").read_text())
    res["variants"]["scflow"]["table"]["add_0.1d"] = 0.987
    res["variants"]["pfa"]["table"]["add_0.1d"] = 0.123
    (tmp_path / "results.json").write_text(json.dumps(res))
    REPORT.write_report(tmp_path / "results.json")
    md = (tmp_path / "report.md").read_text()
    assert "98.7 vs 12.3 (+86.4) | **agrees**" in md


def test_rerun_skips_finished_stages_and_redoes_missing(run_dir, dataset):
    main_json = run_dir / "evals" / "scflow" / "main.json"
    before = json.loads(main_json.read_text())
    mtime = (run_dir / "evals" / "pfa" / "main.json").stat().st_mtime_ns
    (run_dir / "evals" / "scflow" / "step_0000004.json").unlink()
    main_json.unlink()
    torch.set_num_threads(1)
    assert RUN.main(_argv(dataset, run_dir)) == 0
    assert (run_dir / "evals" / "pfa" / "main.json").stat().st_mtime_ns == mtime  # skipped
    after = json.loads(main_json.read_text())
    assert after["table"] == before["table"] and after["iterations"] == before["iterations"]
    res = json.loads((run_dir / "results.json").read_text())
    assert [r["step"] for r in res["variants"]["scflow"]["training_curve"]] == [2, 4]
    # other settings in the same folder: refused with a one-line error, exit 2
    assert RUN.main(_argv(dataset, run_dir, steps=5)) == 2


# ------------------------------------------------------------------------------------------ pieces
def test_noise_statistics_and_scaling():
    from scflow.bop.results import PoseEstimate
    from scflow.geometry import geodesic_angle

    n = 20000
    base = [PoseEstimate(0, i, 1, 1.0, np.eye(3), np.array([0.0, 0.0, 1000.0])) for i in range(n)]
    a, b = RUN.noisy(base, 1.0, seed=3), RUN.noisy(base, 2.0, seed=3)
    dt1 = np.stack([e.t for e in a]) - base[0].t
    dt2 = np.stack([e.t for e in b]) - base[0].t
    np.testing.assert_allclose(dt2, 2 * dt1, rtol=0, atol=1e-9)  # same draws, scaled
    np.testing.assert_allclose(dt1.std(0), [15.0, 15.0, 50.0], rtol=0.03)
    assert np.abs(dt1.mean(0)).max() < 1.5
    # three independent N(0, s) angles: for small s the rotation angle's mean square is 3 s^2
    tiny = RUN.noisy(base[:4000], 0.02, seed=3)
    ang = geodesic_angle(
        torch.tensor(np.stack([e.R for e in tiny])), torch.eye(3, dtype=torch.float64).expand(4000, 3, 3)
    )
    s = np.radians(15 * 0.02)
    assert float((ang**2).mean()) == pytest.approx(3 * s * s, rel=0.06)
    same = RUN.noisy(base[:5], 0.0, seed=3)
    assert all(np.array_equal(e.R, np.eye(3)) and np.array_equal(e.t, base[0].t) for e in same)


def test_select_targets_subset():
    from scflow.bop.scene import Target

    class Split:
        def targets(self):
            return [Target(0, i, 1 + i % 3, 1 + i % 2) for i in range(20)]

    all_t = Split().targets()
    assert RUN.select_targets(Split(), None, 0) == all_t
    sub = RUN.select_targets(Split(), 7, 0)
    assert sum(t.inst_count for t in sub) <= 7 and sum(t.inst_count for t in sub) >= 6
    assert sub == RUN.select_targets(Split(), 7, 0) and all(t in all_t for t in sub)
    assert sub == sorted(sub, key=all_t.index)


def _fake(acc: dict, rob: dict | None = None):
    v = {n: {"table": {"add_0.1d": a}} for n, a in acc.items()}
    for n, levels in (rob or {}).items():
        v[n]["robustness"] = {k: {"add_0.1d": x} for k, x in levels.items()}
    return {"variants": v, "paper": copy.deepcopy(RUN.PAPER), "settings": {"steps": 10}}


def test_claim_verdicts():
    c = REPORT.claims(
        _fake(
            {"pfa": 0.60, "free_regressor": 0.62, "shape_pnp": 0.66, "scflow": 0.70},
            {"pfa": {"0.5": 0.70, "2": 0.55}, "scflow": {"0.5": 0.75, "2": 0.70}},
        )
    )
    assert [x["verdict"] for x in c[:3]] == ["agrees"] * 3
    assert "+10.0" in c[0]["ours"] and "5.0 vs 15.0" in c[2]["ours"]
    c = REPORT.claims(
        _fake(
            {"pfa": 0.60, "free_regressor": 0.67, "shape_pnp": 0.66, "scflow": 0.649},
            {"pfa": {"0.5": 0.70, "2": 0.65}, "scflow": {"0.5": 0.75, "2": 0.60}},
        )
    )
    assert [x["verdict"] for x in c[:3]] == ["disagrees"] * 3  # 4.9 < 5 points; rows 2/3 swapped; 15 > 5
    c = REPORT.claims(_fake({"pfa": 0.60, "scflow": 0.70}))
    assert [x["verdict"] for x in c[:3]] == ["agrees", "not measured", "not measured"]

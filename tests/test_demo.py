"""Contour overlays, iteration strips and the demo pipeline (on a small GT dataset made here)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from test_refine import GOOD, K_IMG, MESHES, H, W, pose, save_tiny

ASSETS = Path(__file__).resolve().parents[1] / "src" / "scflow" / "assets"


def test_mask_contour_of_a_square():
    from scflow.visualize import draw_contours, mask_contour

    m = np.zeros((30, 40), bool)
    m[5:15, 8:18] = True  # 10 x 10 square
    c = mask_contour(m, thickness=1)
    ring = m.copy()
    ring[6:14, 9:17] = False
    assert c.sum() == 36 and np.array_equal(c, ring)
    img = np.zeros((30, 40, 3), np.uint8)
    out = draw_contours(img, [m], [(1, 2, 3)], thickness=1)
    assert np.array_equal(out[c], np.tile([1, 2, 3], (36, 1))) and out[~c].max() == 0
    assert img.max() == 0  # input untouched
    assert mask_contour(np.zeros((5, 5), bool)).sum() == 0


@pytest.fixture(scope="module")
def renderer():
    from scflow.render import create_renderer

    r = create_renderer("torch", "cpu")
    for o, m in MESHES.items():
        r.add_mesh(o, m)
    return r


def test_refinement_figure_colours_and_layout(renderer):
    from scflow.visualize import GREEN, RED, refinement_figure

    img = np.full((H, W, 3), 128, np.uint8)
    T0 = torch.as_tensor(np.stack([pose(0.2, (-60, 0, 600)), GOOD[1]]))
    T1 = torch.as_tensor(np.stack([pose(0.2, (60, 0, 600)), GOOD[1]]))
    its = [T0 + (T1 - T0) * (k + 1) / 5 for k in range(5)]
    pts = [torch.from_numpy(MESHES[o].sample_points(300)) for o in (1, 2)]
    fig = refinement_figure(renderer, img, K_IMG, [1, 2], T0, T1, its, pts, tile=64)
    # Image on top, then one strip per instance: (1 + 5 iterations) tiles of 64 px.
    assert fig.shape == (H + 2 * (4 + 64), max(W, 6 * 64), 3)
    top = fig[:H, :W]
    red = np.all(top == RED, -1)
    green = np.all(top == GREEN, -1)
    # Object 1 moved 120 mm at 600 mm depth (100 px): red contour left of the image centre, green right.
    assert red[:, :150].sum() > 50 and green[:, 170:].sum() > 50
    assert red[:, 170:].sum() < green[:, 170:].sum()
    strip = fig[H + 4 : H + 4 + 64]
    assert np.all(strip[:, :64] == RED, -1).sum() > 20  # the input tile's contour
    assert np.all(strip[:, 64:] == GREEN, -1).sum() > 100  # iteration tiles


def make_gt_dataset(root: Path, n_images=2):
    from scflow.bop.images import write_rgb
    from scflow.bop.models import compute_model_info, save_models_info
    from scflow.bop.scene import save_scene_camera, save_scene_gt
    from scflow.mesh import save_ply
    from scflow.render import create_renderer

    for o, m in MESHES.items():
        save_ply(m, root / "models" / f"obj_{o:06d}.ply")
    save_models_info(root / "models" / "models_info.json", {o: compute_model_info(m) for o, m in MESHES.items()})
    scene = root / "test" / "000001"
    gts = {0: [(1, GOOD[0]), (2, GOOD[1])], 1: [(1, GOOD[2])]}
    ren = create_renderer("torch", "cpu")
    for o, m in MESHES.items():
        ren.add_mesh(o, m)
    rng = np.random.default_rng(3)
    for im, items in gts.items():
        bg = rng.uniform(0.2, 0.8, (H, W, 3)).astype(np.float32)
        for o, T in items:
            r = ren.render(
                [o],
                torch.as_tensor(T, dtype=torch.float32)[None],
                torch.as_tensor(K_IMG, dtype=torch.float32)[None],
                (H, W),
            )
            bg = np.where(r.mask[0, ..., None].numpy(), r.rgb[0].numpy(), bg)
        write_rgb(scene / "rgb" / f"{im:06d}.png", (bg * 255).astype(np.uint8))
    save_scene_camera(scene / "scene_camera.json", {i: {"cam_K": K_IMG, "depth_scale": 1.0} for i in gts})
    save_scene_gt(
        scene / "scene_gt.json",
        {
            i: [{"obj_id": o, "cam_R_m2c": T[:3, :3], "cam_t_m2c": T[:3, 3]} for o, T in items]
            for i, items in gts.items()
        },
    )


def test_demo_pipeline_writes_everything(tmp_path):
    from scflow.bop.results import read_results_csv
    from scflow.bop.dataset import BopDataset
    from scflow.demo import format_comparison, run_demo
    from scflow.protocols import PROTOCOLS, perturbed_initial_poses

    make_gt_dataset(tmp_path / "ds")
    ckpt = save_tiny(tmp_path / "ck" / "tiny")
    logs = []
    res = run_demo(
        tmp_path / "out",
        checkpoint=str(ckpt),
        device="cpu",
        iters=2,
        dataset_dir=tmp_path / "ds",
        progress=False,
        log=logs.append,
    )
    out = tmp_path / "out"
    for name in (
        "init.csv",
        "refined.csv",
        "report_init.json",
        "report_refined.json",
        "summary.json",
        "000001_000000.png",
        "000001_000001.png",
    ):
        assert (out / name).is_file(), name
    init, ref = read_results_csv(out / "init.csv"), read_results_csv(out / "refined.csv")
    assert len(init) == len(ref) == 3 and res["instances"] == 3 and res["figures"] == 2
    # Initial poses are the GT perturbed with the detector protocol's noise (the default since the
    # protocols moved to scflow.protocols; it was the paper's noise before): same seed -> same poses.
    gt_t = np.stack([GOOD[0][:3, 3], GOOD[1][:3, 3], GOOD[2][:3, 3]])
    d = np.stack([e.t for e in init]) - gt_t
    assert np.all(np.abs(d) < 200) and np.abs(d).max() > 0.1
    again = run_demo(
        tmp_path / "out2",
        checkpoint=str(ckpt),
        device="cpu",
        iters=2,
        figures=False,
        dataset_dir=tmp_path / "ds",
        progress=False,
        log=logs.append,
        baseline=True,
    )
    # The baseline refines the same initial poses; its row is in the table and in the comparison.
    base = read_results_csv(tmp_path / "out2" / "baseline.csv")
    assert [e.obj_id for e in base] == [e.obj_id for e in init] and len(base) == 3
    assert 0.0 <= again["baseline"]["add_0.1d"] <= 1.0 and again["baseline"]["ms_per_object"] > 0
    assert (tmp_path / "out2" / "report_baseline.json").is_file()
    assert again["table"].splitlines()[3].startswith("DIS+PnP")
    both = format_comparison([again, {**again, "protocol": "paper"}]).splitlines()
    assert "detector noise" in both[0] and "paper noise" in both[0] and both[4].startswith("DIS+PnP baseline")
    assert f"{100 * again['refined']['add_0.1d']:.1f}" in both[3] and "baseline" not in res
    assert np.array_equal(
        np.stack([e.t for e in read_results_csv(tmp_path / "out2" / "init.csv")]), np.stack([e.t for e in init])
    )
    ds = BopDataset(tmp_path / "ds")
    expect = perturbed_initial_poses(ds.split("test"), "detector", 0, ds.models_info)
    assert np.array_equal(np.stack([e.t for e in expect]), np.stack([e.t for e in init]))
    paper = perturbed_initial_poses(ds.split("test"), "paper", 0, ds.models_info)
    assert not np.allclose(np.stack([e.t for e in paper]), np.stack([e.t for e in init]))
    summary = json.loads((out / "summary.json").read_text())
    assert res["protocol"] == summary["protocol"] == "detector"
    assert summary["noise"] == {"rot_std_deg": 5.0, "xy_std_mm": 5.0, "z_std_mm": 20.0}
    assert PROTOCOLS["detector"] == (5.0, 5.0, 20.0) and PROTOCOLS["paper"] == (15.0, 15.0, 50.0)
    assert "detector noise" in res["table"].splitlines()[-1]
    rep = json.loads((out / "report_refined.json").read_text())
    assert 0.0 <= rep["overall"]["add_0.1d"] <= 1.0
    table = res["table"].splitlines()
    assert table[0].split()[:1] == ["poses"] and table[1].startswith("initial") and table[2].startswith("refined")
    assert f"{res['ms_per_object']:.1f}" in table[2]
    assert again["figures"] == 0
    # With the polish (scflow.polish; the demo checkpoint's default) the network's own poses get a row: they
    # are the unpolished run's poses (same weights and initial poses), and the polish moved them.
    pol = run_demo(
        tmp_path / "out3",
        checkpoint=str(ckpt),
        device="cpu",
        iters=2,
        figures=False,
        dataset_dir=tmp_path / "ds",
        progress=False,
        log=logs.append,
        polish="dis",
    )
    assert pol["polish"] == "dis" and res["polish"] == "none" and "network" not in res
    net = read_results_csv(tmp_path / "out3" / "network.csv")
    polished = read_results_csv(tmp_path / "out3" / "refined.csv")
    assert np.allclose(np.stack([e.t for e in net]), np.stack([e.t for e in ref]), atol=1e-4)
    assert not np.allclose(np.stack([e.t for e in polished]), np.stack([e.t for e in ref]), atol=1e-2)
    assert (tmp_path / "out3" / "report_network.json").is_file() and 0.0 <= pol["network"]["add_0.1d"] <= 1.0
    lines = pol["table"].splitlines()
    assert lines[1].startswith("initial") and lines[2].startswith("network") and lines[3].startswith("refined")
    comp = format_comparison([pol]).splitlines()
    assert comp[3].startswith("scflow network (") and comp[4].startswith("+ DIS polish (2 rounds)")


def test_demo_init_noise_option(tmp_path, monkeypatch, capsys):
    """`scflow demo` runs both protocols (detector first, with the pictures) unless --init-noise names one;
    bad names exit 2."""
    import scflow.demo
    from scflow.cli import main

    seen = []
    monkeypatch.setattr(
        scflow.demo,
        "run_demo",
        lambda out, **kw: seen.append((out, kw["protocol"], kw["figures"], kw["baseline"])) or {},
    )
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["demo", "--out", str(a)]) == 0
    # Default: both protocols with the baseline, the detector one (with the pictures) in --out.
    assert seen == [(a, "detector", True, True), (a / "paper_noise", "paper", False, True)]
    seen.clear()
    assert main(["demo", "--out", str(b), "--init-noise", "paper", "--no-baseline"]) == 0
    assert seen == [(b, "paper", True, False)]
    with pytest.raises(SystemExit) as e:
        main(["demo", "--init-noise", "nope"])
    assert e.value.code == 2 and "--init-noise" in capsys.readouterr().err
    monkeypatch.undo()
    from scflow.errors import InputError

    with pytest.raises(InputError, match="protocol"):
        scflow.demo.run_demo(tmp_path / "c", protocol="nope", log=lambda m: None)
    assert not (tmp_path / "c").exists()


@pytest.mark.skipif(
    not (ASSETS / "demo_refiner.safetensors").is_file() or not os.environ.get("SCFLOW_SLOW_TESTS"),
    reason="needs the shipped demo checkpoint and SCFLOW_SLOW_TESTS=1 (runs the full demo)",
)
def test_full_demo_cli(tmp_path):
    from scflow.cli import main

    assert main(["demo", "--out", str(tmp_path / "d"), "--no-progress"]) == 0
    s = json.loads((tmp_path / "d" / "summary.json").read_text())
    assert s["images"] == 20 and s["figures"] == 20 and s["protocol"] == "detector" and s["cycles"] == 2
    # Detector noise: measured AR 0.580 -> 0.933, ADD(-S)-0.1d 34.6% -> 88.0% with the refiner of session 23
    # (C192g last, the `cpu` preset at 192 px; alone 83.7%, 0.899; 2 cycles, then two polish rounds under the
    # fitted light, occluded pixels left out, objects under 60 px kept at the network's pose; a 2-core AMD EPYC
    # with AVX-512); session 22's (C192f last) 83.9%, 0.928, alone 82.4%; session 18's (M192e9 last, tiny
    # lineage) 86.1%, 0.918, alone 75.2%; session 16's (M192e7 best) 81.3%, 0.908, alone 78.7%; session 13's
    # (M192e4) 79.0%, 0.889, alone 73.4%; session 7's 0.786 / 64.5%; baseline 59.7%, 0.749. On these 80
    # instances the larger network leaves the polish little to add (+4.3 points, +0.034 AR; session 22: +1.5;
    # session 18: +10.9): the bars ask that it does not lose. The bars sit below the measurement by more than
    # the 1-2 points the same checkpoint moves between CPUs.
    assert s["polish"] == "dis" and s["refined"]["ar"] > s["initial"]["ar"] + 0.25
    assert s["refined"]["add_0.1d"] >= s["initial"]["add_0.1d"] + 0.40
    assert s["refined"]["add_0.1d"] > s["baseline"]["add_0.1d"] + 0.15 and s["refined"]["ar"] > s["baseline"]["ar"]
    assert s["network"]["add_0.1d"] >= s["initial"]["add_0.1d"] + 0.40  # the network alone: measured +49.1 points
    assert s["refined"]["add_0.1d"] >= s["network"]["add_0.1d"] - 0.02 and s["refined"]["ar"] > s["network"]["ar"]
    # The paper's noise: measured 0.0% -> 78.7%, AR 0.215 -> 0.867 (the network alone 69.1%, 0.792; session 22's
    # 74.0%, 0.833, alone 67.3%; session 18's refiner 68.5%, 0.819, alone 51.4%; session 13's 58.5%, 0.757,
    # alone 46.2%; baseline 12.1%, 0.282): the polish's +9.6 points (session 22: +6.7), the bar +3.
    p = json.loads((tmp_path / "d" / "paper_noise" / "summary.json").read_text())
    assert p["protocol"] == "paper" and p["figures"] == 0
    assert p["refined"]["add_0.1d"] >= p["initial"]["add_0.1d"] + 0.55 and p["refined"]["ar"] > p["baseline"]["ar"]
    assert p["refined"]["add_0.1d"] >= p["network"]["add_0.1d"] + 0.03

"""The learning-free DIS-flow + RANSAC-PnP baseline (scflow/baseline.py) and its benchmark script
benchmarks/baselines/dis_pnp.py."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from scflow.baseline import Params, flow_correspondences, refine_estimates

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "baselines" / "dis_pnp.py"
spec = importlib.util.spec_from_file_location("dis_pnp", SCRIPT)
dp = importlib.util.module_from_spec(spec)
sys.modules["dis_pnp"] = dp  # dataclasses look the module up by name
spec.loader.exec_module(dp)


def test_crop_real_samples_what_crop_images_samples():
    """The polish crops the image with OpenCV's affine warp; scflow.crop.crop_images is the reference (the
    network's crops): the same bilinear samples, grey 0.5 outside the image, blended at its border."""
    from scflow.baseline import crop_real
    from scflow.crop import crop_images

    rng = np.random.default_rng(0)
    img = rng.random((120, 160, 3)).astype(np.float32)
    # 3x upsampling with a crop half off the top-left corner; a plain shift with a fractional offset
    Ms = np.array([[[3.1, 0, 40.3], [0, 3.1, 30.7], [0, 0, 1]], [[1.05, 0, -20.2], [0, 1.05, -10.4], [0, 0, 1]]])
    ref = crop_images(torch.from_numpy(img).permute(2, 0, 1)[None].double(), torch.from_numpy(Ms), 96, pad=0.5)
    out = crop_real(img, Ms, 96)
    assert out.shape == (2, 96, 96, 3) and out.dtype == np.float32
    np.testing.assert_allclose(out, ref.permute(0, 2, 3, 1).numpy(), atol=1e-5)
    assert np.isclose(out[0, 0, 0], 0.5).all()  # off the image: grey


def test_correspondences_map_crop_pixels_back_to_the_image():
    """Zero flow: crop pixel (v, u) -> unmap((u, v)); a flow of (du, dv) crop px moves it by M^-1's scale."""
    from scflow.crop import crop_transform, unmap_points

    pts = torch.tensor([[[-50.0, -30, 0], [50, 30, 10]]], dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64)[None]
    T[0, :3, 3] = torch.tensor([10.0, -5, 600])
    K = torch.tensor([[[600.0, 0, 320], [0, 600, 240], [0, 0, 1]]], dtype=torch.float64)
    ct = crop_transform(pts, T, K, 32, scale=1.2)
    mask = np.zeros((32, 32), bool)
    mask[3, 7] = mask[20, 11] = True
    X = np.zeros((32, 32, 3))
    X[3, 7], X[20, 11] = (1, 2, 3), (4, 5, 6)
    flow = np.zeros((32, 32, 2), np.float32)
    p3, p2 = flow_correspondences(flow, X, mask, ct.M[0].numpy())
    want = unmap_points(torch.tensor([[[7.0, 3.0], [11.0, 20.0]]], dtype=torch.float64), ct.M)[0].numpy()
    assert np.allclose(p3, [[1, 2, 3], [4, 5, 6]]) and np.allclose(p2, want, atol=1e-9)
    flow[3, 7] = (2.0, -1.0)
    _, p2b = flow_correspondences(flow, X, mask, ct.M[0].numpy())
    s = 1.0 / float(ct.M[0, 0, 0])  # image px per crop px
    assert np.allclose(p2b[0] - p2[0], [2.0 * s, -1.0 * s]) and np.allclose(p2b[1], p2[1])


def test_baseline_lowers_the_median_add_on_the_demo_split():
    """Detector-protocol initial poses (seed 0) of the first 6 images of the shipped demo split (27
    instances): after 3 render-flow-PnP rounds the median ADD(-S)/diameter is lower and the share under
    0.1 diameter is not (measured 0.100 -> 0.072 and 0.52 -> 0.52; over the whole split 0.125 -> 0.070 and
    0.35 -> 0.55). At this size the median is not guaranteed to drop for every draw: seed 1 on the first
    10 images gives 0.140 -> 0.150 (share 0.33 -> 0.43); DIS flow is only a few px accurate on these small,
    weakly textured objects (see the script's docstring)."""
    from scflow.assets import demo_dataset_dir
    from scflow.bop.dataset import BopDataset
    from scflow.eval.metrics import add_s
    from scflow.protocols import perturbed_initial_poses

    ds = BopDataset(demo_dataset_dir())
    split = ds.split("test")
    info = ds.models_info
    init = perturbed_initial_poses(split, "detector", 0, info)
    gts = [g for s in split.scene_ids for im in split.image_ids(s) for g in split.gt(s, im)]
    images = sorted({(e.scene_id, e.im_id) for e in init})[:6]
    rows = [i for i, e in enumerate(init) if (e.scene_id, e.im_id) in images]
    sub = [init[i] for i in rows]
    refined, summary = refine_estimates(split, ds.models_dir, sub, Params(iters=3), log=lambda m: None)
    assert summary["instances"] == len(sub) >= 20 and summary["passed_through"] == 0
    assert summary["pnp_updates"] > 0 and summary["ms_per_object"] > 0
    assert all(
        r.time > 0 and (r.scene_id, r.im_id, r.obj_id) == (e.scene_id, e.im_id, e.obj_id) for r, e in zip(refined, sub)
    )
    from scflow.eval.api import load_object_models

    models = load_object_models(Path(ds.models_dir), info, {e.obj_id for e in sub})

    def err(e, g):
        m = models[e.obj_id]
        return add_s(e.R, e.t, g.R, np.asarray(g.t).reshape(3, 1), m.pts, m.symmetric) / info[e.obj_id].diameter

    e0 = np.array([err(init[i], gts[i]) for i in rows])
    e1 = np.array([err(r, gts[i]) for r, i in zip(refined, rows)])
    assert np.median(e1) < np.median(e0), (np.median(e0), np.median(e1))
    assert np.mean(e1 < 0.1) >= np.mean(e0 < 0.1), (np.mean(e0 < 0.1), np.mean(e1 < 0.1))


def test_refine_command_rejects_a_directory_as_output(tmp_path, capsys):
    (tmp_path / "d").mkdir()
    assert dp.main(["refine", str(tmp_path), "--init", "x.csv", "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(tmp_path / "d") in err[0]


@pytest.mark.parametrize("variant", sorted(dp.VARIANTS))
def test_variants_are_params_fields(variant):
    dp.Params(**dp.VARIANTS[variant])


def test_occlusion_masks_mark_where_another_instance_is_in_front():
    """Two square silhouettes: j at 500 mm in crop j (identity map), k at 400 mm in a crop shifted 10 px:
    k's square lands 10 px left in crop j. j is occluded exactly on the overlap grown by 2 px (within j),
    k nowhere; with 150 mm of margin nothing is."""
    from scflow.baseline import occlusion_masks

    S = 64
    depth = np.zeros((2, S, S))
    depth[0, 10:40, 10:40] = 500.0
    depth[1, 20:50, 30:60] = 400.0  # crop k pixel = image pixel + (10, 0)
    Ms = np.stack([np.eye(3), np.eye(3)])
    Ms[1, 0, 2] = 10.0
    occ = occlusion_masks(depth, Ms, margin_mm=10.0, grow_px=2)
    want = np.zeros((S, S), bool)
    want[18:52, 18:52] = True  # k's square in crop j (rows 20:50, cols 20:50), grown 2 px
    want &= depth[0] > 0
    assert np.array_equal(occ[0], want)
    assert not occ[1].any()
    assert not occlusion_masks(depth, Ms, margin_mm=150.0).any()


def test_a_second_hypothesis_of_the_same_object_is_not_an_occluder():
    """Two estimates of one object 20 mm apart in depth, silhouettes overlapping (IoU ~0.8): with their obj_ids
    neither hides the other; two different objects in the same place do."""
    from scflow.baseline import occlusion_masks

    S = 64
    depth = np.zeros((2, S, S))
    depth[0, 10:40, 10:40] = 500.0
    depth[1, 10:40, 12:42] = 480.0
    Ms = np.stack([np.eye(3), np.eye(3)])
    assert not occlusion_masks(depth, Ms, 10.0, obj_ids=[3, 3]).any()
    assert occlusion_masks(depth, Ms, 10.0, obj_ids=[3, 4])[0].sum() > 800

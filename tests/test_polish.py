"""The polish stage (scflow/polish.py): learning-free DIS + RANSAC-PnP rounds after the network, under the light
fitted to the image (scflow/shading.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from scflow.errors import InputError
from scflow.polish import MODES, Polisher, check_mode, default_mode


@pytest.fixture(scope="module")
def offset_scene():
    """The first 6 images of the shipped demo split (our renderer, procedural backgrounds): every GT pose
    pushed 12 mm along its viewing ray and turned 1.5 deg about a random axis (a refined pose's typical
    error) -> dict of renderer, points (obj_id -> (P,3)), images, K (I,3,3), index (N,), ids, gt T and
    start T0 (N,4,4), meshes."""
    from scflow.assets import demo_dataset_dir
    from scflow.bop.dataset import BopDataset
    from scflow.bop.models import load_models
    from scflow.geometry import axis_angle_to_matrix
    from scflow.render import create_renderer

    ds = BopDataset(demo_dataset_dir())
    split = ds.split("test")
    keys = [(s, im) for s in split.scene_ids for im in split.image_ids(s)][:6]
    gts = [(k, g) for k in keys for g in split.gt(*k)]
    ids = [g.obj_id for _, g in gts]
    meshes = load_models(ds.models_dir, sorted(set(ids)))
    renderer = create_renderer("auto", device="cpu")
    for o, m in meshes.items():
        renderer.add_mesh(o, m)
    pts = {o: torch.from_numpy(m.sample_points(1000, seed=0)) for o, m in meshes.items()}
    T = torch.eye(4, dtype=torch.float64).repeat(len(gts), 1, 1)
    for i, (_, g) in enumerate(gts):
        T[i, :3, :3] = torch.as_tensor(np.asarray(g.R, np.float64).reshape(3, 3))
        T[i, :3, 3] = torch.as_tensor(np.asarray(g.t, np.float64).reshape(3))
    g = torch.Generator().manual_seed(0)
    axis = torch.nn.functional.normalize(torch.randn(len(gts), 3, generator=g, dtype=torch.float64), dim=1)
    T0 = T.clone()
    T0[:, :3, :3] = axis_angle_to_matrix(axis * np.radians(1.5)) @ T[:, :3, :3]
    T0[:, :3, 3] += 12.0 * torch.nn.functional.normalize(T[:, :3, 3], dim=1)
    images = [torch.from_numpy(split.rgb(*k)).permute(2, 0, 1).float() / 255.0 for k in keys]
    K = torch.stack([torch.as_tensor(np.asarray(split.camera(*k)[0], np.float64)) for k in keys])
    index = torch.tensor([keys.index(k) for k, _ in gts])
    return dict(renderer=renderer, pts=pts, images=images, K=K, index=index, ids=ids, T=T, T0=T0, meshes=meshes)


@pytest.fixture(scope="module")
def offset_gt(offset_scene):
    """The shipped polish (POLISH_PARAMS) from offset_scene's start poses -> (gt, start, polished, model points
    (N,P,3), diameters)."""
    sc = offset_scene
    ids, T, T0 = sc["ids"], sc["T"], sc["T0"]
    out = Polisher(sc["renderer"], sc["pts"].__getitem__)(
        sc["images"], sc["K"], ids, T0, sc["index"], list(range(len(ids)))
    )
    diam = torch.tensor([sc["meshes"][o].diameter for o in ids], dtype=torch.float64)
    return T, T0, out, torch.stack([sc["pts"][o].double() for o in ids]), diam


def test_instances_below_the_box_size_keep_their_pose(offset_scene):
    """min_box_px: an instance whose projected box is smaller keeps its start pose bit for bit; the others
    are still refined. The threshold is the scene's median box side, so both kinds are present."""
    import dataclasses

    from scflow.crop import crop_transform
    from scflow.polish import POLISH_PARAMS

    sc = offset_scene
    ids, T0 = sc["ids"], sc["T0"]
    P = torch.stack([sc["pts"][o].double() for o in ids])
    box = crop_transform(P, T0, sc["K"][sc["index"]], 256, scale=1.0).box
    side = box[:, 2] - box[:, 0]
    thr = float(side.median())
    params = dataclasses.replace(POLISH_PARAMS, min_box_px=thr)
    out = Polisher(sc["renderer"], sc["pts"].__getitem__, params)(
        sc["images"], sc["K"], ids, T0, sc["index"], list(range(len(ids)))
    )
    small = side < thr
    assert 5 <= int(small.sum()) <= len(ids) - 5
    assert torch.equal(out[small], T0[small])
    moved = (out[~small] - T0[~small]).abs().amax(dim=(1, 2)) > 1e-6
    assert bool(moved.all()), moved

    # small_keep="depth": the small ones are polished too, then put back at their start depth (z), the polished
    # rotation and the ray through the polished position kept
    params = dataclasses.replace(params, small_keep="depth")
    out_d = Polisher(sc["renderer"], sc["pts"].__getitem__, params)(
        sc["images"], sc["K"], ids, T0, sc["index"], list(range(len(ids)))
    )
    torch.testing.assert_close(out_d[small, 2, 3], T0[small, 2, 3], rtol=0, atol=1e-9)
    assert float((out_d[small, :3, :3] - T0[small, :3, :3]).abs().max()) > 1e-4


def test_depth_blend_averages_the_start_and_the_polished_depth(offset_scene, offset_gt):
    """depth_blend w: each polished instance ends at z = w z_start + (1 - w) z_polished on the ray through its
    polished position, with the polished rotation (the rounds themselves are unchanged); gated instances keep
    their start pose bit for bit; w outside [0, 1] is refused."""
    import dataclasses

    from scflow.baseline import Params
    from scflow.polish import POLISH_PARAMS

    sc = offset_scene
    _, T0, polished, _, _ = offset_gt
    w = 0.25
    params = dataclasses.replace(POLISH_PARAMS, depth_blend=w)
    out = Polisher(sc["renderer"], sc["pts"].__getitem__, params)(
        sc["images"], sc["K"], sc["ids"], T0, sc["index"], list(range(len(sc["ids"])))
    )
    kept = (polished - T0).abs().amax(dim=(1, 2)) == 0  # the box gate's (and failed PnP's) instances
    assert int((~kept).sum()) >= 20
    assert torch.equal(out[kept], T0[kept])
    m = ~kept
    torch.testing.assert_close(out[m, :3, :3], polished[m, :3, :3], rtol=0, atol=1e-12)
    z_want = w * T0[m, 2, 3] + (1 - w) * polished[m, 2, 3]
    torch.testing.assert_close(out[m, 2, 3], z_want, rtol=0, atol=1e-9)
    ray = torch.nn.functional.normalize(polished[m, :3, 3], dim=1)
    torch.testing.assert_close(torch.nn.functional.normalize(out[m, :3, 3], dim=1), ray, rtol=0, atol=1e-12)
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="depth_blend"):
            Params(depth_blend=bad)


def test_the_polish_takes_most_of_a_depth_error_back(offset_gt):
    """Median error along the ray 12 mm -> measured 4.2 mm (27 instances, the two with a box under 60 px kept
    at their start; without that gate 4.7; one round under the fixed light: 5.8, with the baseline's 2 px
    forward-backward check 6.1); the bar is 6 mm, and no polish leaves 12. The
    flow is OpenCV's DIS between the render at the start pose and the image, the PnP OpenCV's: this is the
    shipped stage, not a stand-in."""
    T, T0, out, _, _ = offset_gt
    ray = torch.nn.functional.normalize(T[:, :3, 3], dim=1)
    before = ((T0[:, :3, 3] - T[:, :3, 3]) * ray).sum(1).abs()
    after = ((out[:, :3, 3] - T[:, :3, 3]) * ray).sum(1).abs()
    assert len(T) >= 20 and float(before.median()) == pytest.approx(12.0, abs=1e-6)
    assert float(after.median()) < 6.0, float(after.median())


def test_the_polish_lowers_the_pose_error_under_a_tenth_of_the_diameter(offset_gt):
    """ADD/d on 1000 surface points: the share under 0.1 d rises, measured 16/27 -> 20/27 (21/27 when the two
    under 60 px are polished too; one round under the fixed light: 19/27; these small, weakly textured demo
    objects are where DIS is least precise;
    benchmarks/polish/ has the larger splits); the bar is +3/27. The polished poses are rotations (the PnP
    solution, through Rodrigues)."""
    from scflow.geometry import transform_points

    T, T0, out, P, diam = offset_gt

    def add(X):
        return (transform_points(X, P) - transform_points(T, P)).norm(dim=-1).mean(-1) / diam

    share0, share1 = float((add(T0) < 0.1).double().mean()), float((add(out) < 0.1).double().mean())
    assert share1 >= share0 + 0.11, (share0, share1)
    R = out[:, :3, :3]
    eye = torch.eye(3, dtype=torch.float64).expand_as(R)
    assert torch.allclose(R @ R.transpose(1, 2), eye, atol=1e-9) and bool((torch.det(R) > 0).all())


def test_modes_and_the_checkpoint_recommendation():
    """'none' and 'dis' only; the default comes from meta.extra["inference"]["polish"], else 'none'."""

    class Meta:
        def __init__(self, extra):
            self.extra = extra

    assert MODES == ("none", "dis") and check_mode("dis") == "dis"
    with pytest.raises(InputError, match="unknown polish 'pnp'"):
        check_mode("pnp")
    assert default_mode(Meta({"inference": {"cycles": 2, "polish": "dis"}})) == "dis"
    assert default_mode(Meta({"inference": {"cycles": 2}})) == "none"
    assert default_mode(Meta({"inference": {"polish": "bogus"}})) == "none"
    assert default_mode(None) == "none"

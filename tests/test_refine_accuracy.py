"""The trained demo refiner must improve poses through the public inference path.

Every other Refiner / CLI test runs a random network on noise images, so a refiner that crops, scales or
calibrates its input wrongly keeps them green. These tests refine the shipped held-out demo split
(`scflow.assets.demo_dataset_dir()`, split "test", 20 images, 80 instances; the checkpoint was trained on
other synthetic images of the same objects) with the shipped class-agnostic checkpoint (the `cpu` preset at 192 px),
`Refiner.from_checkpoint("demo")`, through the public API (`refine_estimates`, as `scflow demo` does, and
`Refiner.refine`).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

PROTOCOL = "paper"  # initial poses: GT + Euler N(0, 15 deg) each, x/y N(0, 15 mm), z N(0, 50 mm)
SEEDS = (0, 1)  # two fixed draws of the noise: 160 instances
CYCLES = 2  # x 8 iterations (the shipped checkpoint's recommended cycles and its iterations)
MAX_MEDIAN_RATIO = 0.7  # refined / initial median ADD(-S)/d: measured 0.393 (session 11), broken >= 1.04


@pytest.fixture(scope="module")
def demo():
    """(refiner, split, models_info) of the shipped demo checkpoint and demo test split, on the CPU."""
    from scflow.assets import demo_dataset_dir, demo_models_dir
    from scflow.bop.dataset import BopDataset
    from scflow.refine import Refiner

    ds = BopDataset(demo_dataset_dir())
    # polish="none": these tests are about the network and its inputs; the polish (scflow.polish) could hide a
    # broken crop or K by fixing the pose after it (tests/test_polish.py tests the polish).
    ref = Refiner.from_checkpoint("demo", meshes=demo_models_dir(), device="cpu", cycles=CYCLES, polish="none")
    assert ref.class_agnostic and ref.cfg.name == "cpu"
    return ref, ds.split("test"), ds.models_info


def add_over_diameter(rows, gt, meshes, info) -> np.ndarray:
    """Per-instance ADD(-S) (ADD-S for objects with symmetries in models_info) / diameter."""
    from scflow.bop.models import is_symmetric
    from scflow.eval.metrics import add_s

    return np.array(
        [
            add_s(e.R, e.t, g.R, g.t, meshes[e.obj_id].vertices.astype(np.float64), is_symmetric(info[e.obj_id]))
            / info[e.obj_id].diameter
            for e, g in zip(rows, gt)
        ]
    )


@pytest.fixture(scope="module")
def demo_errors(demo):
    """(initial, refined) ADD(-S)/d of the demo split's instances, once per seed of SEEDS, concatenated."""
    from scflow.assets import demo_models_dir
    from scflow.bop.models import load_models
    from scflow.protocols import perturbed_initial_poses
    from scflow.refine import refine_estimates

    ref, split, info = demo
    gt = [g for s in split.scene_ids for im in split.image_ids(s) for g in split.gt(s, im)]
    meshes = load_models(demo_models_dir(), sorted({g.obj_id for g in gt}))
    before, after = [], []
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the numbers below were measured at one thread
    try:
        for seed in SEEDS:
            init = perturbed_initial_poses(split, PROTOCOL, seed, info)  # scene / image / GT order, as gt
            assert [(e.obj_id) for e in init] == [g.obj_id for g in gt]
            refined, summary = refine_estimates(ref, split, init, progress=False, warn=lambda msg: None)
            assert summary["refined"] == len(gt) == 80
            before.append(add_over_diameter(init, gt, meshes, info))
            after.append(add_over_diameter(refined, gt, meshes, info))
    finally:
        torch.set_num_threads(threads)
    return np.concatenate(before), np.concatenate(after)


def test_demo_refiner_reduces_the_median_pose_error_on_the_demo_split(demo_errors):
    """Median ADD(-S)/d of the 160 instances (demo split x SEEDS, paper noise, 2 cycles), initial -> refined.

    Measured (CPU, one thread, refined / initial median): the refiner shipped in session 11 (2x wider
    encoder) 0.338 -> 0.133, ratio 0.393; the one of session 8 0.338 -> 0.160, ratio 0.475; the wide-head
    192 px refiner shipped in session 7 0.338 -> 0.155, ratio 0.460 (the session's first wide-head checkpoint
    0.488); the one of session 5 0.338 -> 0.226, ratio 0.671. The
    numbers below were measured with the 64 px refiner before it (0.338 -> 0.253, ratio 0.749; 0.748 with
    the torch rasteriser instead of GL; per seed, seeds 0-3: 0.726, 0.724, 0.640, 0.730). Each of these
    bugs, put into the code on purpose, failed it:
      (a) the full-image K instead of the crop K given to the network in `Refiner._refine_chunk`: 1.042;
      (b) `crop.square_box` offsetting by the side instead of half the side (every crop twice as large,
          still centred): 1.051; also width and height swapped in `crop.crop_images`: 1.506, and the
          render made with another crop's K (scale 1.0): 1.079;
      (c) images divided by 255 twice in `refine._as_image` (crops in [0, 1/255]): 1.784.
    Below the bar, i.e. invisible to this test because the network hardly notices them: images left in
    0-255 (0.770: the instance-normalised encoder is blind to the scale), a crop scale of 1.0 instead of 1.1
    (0.820; both fail `test_refiner_feeds_the_network_unit_range_crops_and_crop_K`), half- and one-pixel
    shifts of the crop sampling (0.754 / 0.759; tests/test_crop.py fails them), black instead of grey crop
    padding (0.749).
    The detector protocol (5 deg / 5 / 5 / 20 mm) is not used: there the under-trained demo refiner makes
    the median worse (ratio 1.10-1.24 over seeds 0-3 with 2 cycles, 0.81-1.20 over seeds 0-2 with 1; its
    accuracy floor is about 0.15 d). With 1 cycle the paper-noise ratio spreads too much (0.65-0.97 over seeds 0-3).
    """
    before, after = demo_errors
    ratio = float(np.median(after) / np.median(before))
    msg = (
        f"median ADD(-S)/d {np.median(before):.3f} -> {np.median(after):.3f} (ratio {ratio:.3f}, bar "
        f"{MAX_MEDIAN_RATIO}); improved {np.mean(after < before):.0%} of {len(before)} instances"
    )
    print(msg)
    assert ratio <= MAX_MEDIAN_RATIO, msg


def test_refiner_feeds_the_network_unit_range_crops_and_crop_K(demo):
    """What `SCFlow.forward` is documented to take: real and rendered crops in [0, 1], and the intrinsics of
    the crop, so the model points at the input pose project onto the crop's centre with a larger extent of
    S / crop_scale (the tight box grown by crop_scale fills the S x S crop). Two demo images, one
    `Refiner.refine` call (one chunk: 6-10 instances < batch_size), uint8 images as `BopSplit.rgb` gives."""
    from scflow.geometry import make_pose, project, transform_points

    ref, split, _ = demo
    scene = split.scene_ids[0]
    ims = split.image_ids(scene)[:2]
    images = [split.rgb(scene, im) for im in ims]
    assert all(im.dtype == np.uint8 for im in images)
    Ks = np.stack([split.camera(scene, im)[0] for im in ims])
    gts = [(j, g) for j, im in enumerate(ims) for g in split.gt(scene, im)]
    T_gt = make_pose(torch.tensor(np.stack([g.R for _, g in gts])), torch.tensor(np.stack([g.t for _, g in gts])))
    T0 = T_gt.clone()
    T0[:, :3, 3] += torch.tensor([8.0, -6.0, 30.0], dtype=T0.dtype)  # off the GT, still well inside the image
    seen = []
    network = ref._network

    def spy(real, rgb, depth, K, T, oidx, iters):
        seen.append((real.clone(), rgb.clone(), K.clone(), T.clone()))
        return network(real, rgb, depth, K, T, oidx, iters)

    ref._network = spy
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        res = ref.refine(images, Ks, [g.obj_id for _, g in gts], T0, [j for j, _ in gts])
    finally:
        torch.set_num_threads(threads)
        del ref._network
    n = len(gts)
    assert 6 <= n < ref.batch_size and bool(res.usable.all())
    assert len(seen) == CYCLES and all(len(s[0]) == n for s in seen)
    torch.testing.assert_close(seen[0][3].double(), T0, atol=1e-4, rtol=0)  # cycle 1 starts at the input pose
    S = ref.crop_size
    pts = torch.stack([ref.points(g.obj_id) for _, g in gts]).float()
    for real, rgb, K, T in seen:
        for name, x in (("real", real), ("render", rgb)):
            assert float(x.min()) >= 0.0 and float(x.max()) <= 1.0, f"{name} crop outside [0, 1]"
        assert float(real.amax(dim=(1, 2, 3)).min()) > 0.3, "real crops far darker than the images: mis-scaled"
        uv = project(transform_points(T, pts), K)
        lo, hi = uv.amin(1), uv.amax(1)
        torch.testing.assert_close((lo + hi) / 2, torch.full_like(lo, (S - 1) / 2), atol=1e-2, rtol=0)
        torch.testing.assert_close((hi - lo).amax(-1), torch.full_like(lo[:, 0], S / ref.crop_scale), atol=1e-2, rtol=0)

"""Refiner API, `scflow refine` CLI: shapes, cycles, batching, pass-through, CSV round trip, errors."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from scflow.errors import CheckpointError, InputError

K_IMG = np.array([[500.0, 0, 159.5], [0, 500.0, 119.5], [0, 0, 1]])
H, W = 240, 320


def box_mesh(size, color):
    import trimesh

    from scflow.mesh import Mesh, vertex_normals

    tm = trimesh.creation.box(extents=size)
    v = np.asarray(tm.vertices, np.float32)
    f = np.asarray(tm.faces, np.int64)
    c = np.tile(np.asarray(color, np.float32), (len(v), 1))
    c[v[:, 2] > 0] *= 0.5  # two-tone so the render has structure
    return Mesh(v, f, vertex_normals(v, f), c, name=f"box{size}")


MESHES = {1: box_mesh((60, 40, 30), (0.9, 0.3, 0.2)), 2: box_mesh((30, 30, 80), (0.2, 0.5, 0.9))}


def save_tiny(stem, object_ids=(1, 2), class_agnostic=False, novel=False, seed=0, pose="regressor", diameters=None):
    """A random tiny checkpoint "trained on" object_ids; the recorded diameters default to MESHES' (100 mm for
    ids not in MESHES), so refining MESHES raises no diameter-mismatch warning."""
    from scflow.checkpoint import save_checkpoint
    from scflow.config import get_preset
    from scflow.model.scflow import SCFlow

    torch.manual_seed(seed)
    cfg, _ = get_preset("tiny", class_agnostic=class_agnostic, object_ids=tuple(object_ids), pose=pose)
    model = SCFlow(cfg)
    with torch.no_grad():  # the output layers start as the identity update: make the network move poses
        for prm in model.pose_head.parameters() if model.pose_head is not None else ():
            prm.add_(0.02 * torch.randn_like(prm))
    if diameters is None:
        diameters = [MESHES[o].diameter if o in MESHES else 100.0 for o in object_ids]
    meta = {
        "object_ids": list(object_ids),
        "diameters": [float(d) for d in diameters],
        "symmetric": [False] * len(object_ids),
        "novel_objects": novel,
    }
    return save_checkpoint(stem, model, cfg, meta)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return save_tiny(tmp_path_factory.mktemp("ckpt") / "tiny")


def make_refiner(ckpt, **kw):
    from scflow.refine import Refiner
    from scflow.render import create_renderer

    kw.setdefault("renderer", create_renderer("torch", "cpu"))
    return Refiner.from_checkpoint(ckpt, meshes=MESHES, device="cpu", **kw)


def pose(rx=0.0, t=(0.0, 0.0, 600.0)):
    T = np.eye(4)
    c, s = math.cos(rx), math.sin(rx)
    T[:3, :3] = [[1, 0, 0], [0, c, -s], [0, s, c]]
    T[:3, 3] = t
    return T


def images(n=2, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for _ in range(n)]


GOOD = np.stack([pose(0.3, (10, -5, 600)), pose(-0.4, (-30, 20, 700)), pose(1.0, (0, 0, 500))])


def test_shapes_and_iteration_count(ckpt):
    ref = make_refiner(ckpt, iters=2, cycles=3)
    res = ref.refine(images(), K_IMG, [1, 2, 1], GOOD, image_index=[0, 0, 1])
    assert len(res.iter_poses) == 2 * 3
    assert all(p.shape == (3, 4, 4) and p.dtype == torch.float64 for p in res.iter_poses)
    assert res.poses.shape == (3, 4, 4) and torch.allclose(res.poses, res.iter_poses[-1], atol=1e-5)
    assert res.usable.tolist() == [True] * 3 and res.reasons == [None] * 3
    assert res.confidence.shape == (3,) and bool(((res.confidence >= 0) & (res.confidence <= 1)).all())
    R = res.poses[:, :3, :3]
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3, dtype=R.dtype).expand(3, 3, 3), atol=1e-12)
    assert set(res.timings) >= {"setup", "check", "crop", "render", "network", "total"}
    assert all(v >= 0 for v in res.timings.values())
    # Instance shares: one chunk here, so its time (and the checks') split evenly; disjoint parts of the total.
    t = res.instance_time
    assert bool((t > 0).all()) and torch.allclose(t, t[:1].expand(3))
    assert float(t.sum()) <= res.timings["total"] - res.timings["setup"] + 1e-6


def test_gauss_newton_checkpoint_refines_through_the_same_api(tmp_path):
    ref = make_refiner(save_tiny(tmp_path / "gn", pose="gn"), cycles=2)
    assert ref.cfg.pose == "gn" and ref.model.pose_head is None
    res = ref.refine(images(), K_IMG, [1, 2, 1], GOOD, image_index=[0, 0, 1])
    assert len(res.iter_poses) == 2 * ref.iters and torch.isfinite(res.poses).all()
    R = res.poses[:, :3, :3]
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3, dtype=R.dtype).expand(3, 3, 3), atol=1e-6)
    assert float((res.poses - torch.as_tensor(GOOD)).abs().max()) > 1e-3  # the random flow moves the poses


def test_cycles_restart_from_refined_pose(ckpt):
    """Cycle 2 of a 2-cycle run equals a fresh 1-cycle run started at cycle 1's result (re-crop, re-render)."""
    ref = make_refiner(ckpt, iters=2)
    imgs = images()
    two = ref.refine(imgs, K_IMG, [1, 2, 1], GOOD, [0, 0, 1], cycles=2)
    one = ref.refine(imgs, K_IMG, [1, 2, 1], GOOD, [0, 0, 1], cycles=1)
    again = ref.refine(imgs, K_IMG, [1, 2, 1], one.poses, [0, 0, 1], cycles=1)
    for k in range(2):
        assert torch.allclose(two.iter_poses[k], one.iter_poses[k], atol=1e-4)
        assert torch.allclose(two.iter_poses[2 + k], again.iter_poses[k], atol=1e-3)
    # A random network moves the pose, so the comparison above is not between identical inputs.
    assert float((one.poses - torch.as_tensor(GOOD)).abs().max()) > 1e-4


def test_chunking_does_not_change_results(ckpt):
    imgs = images()
    a = make_refiner(ckpt, batch_size=1).refine(imgs, K_IMG, [1, 2, 1], GOOD, [0, 1, 1])
    b = make_refiner(ckpt, batch_size=8).refine(imgs, K_IMG, [1, 2, 1], GOOD, [0, 1, 1])
    assert torch.allclose(a.poses, b.poses, atol=1e-4)
    assert torch.allclose(a.confidence, b.confidence, atol=1e-4)


def test_compiled_update_block_gives_the_eager_poses(ckpt):
    """Refiner(compile=True): the same poses and confidences as eager, the model's weights untouched."""
    imgs = images()
    eager = make_refiner(ckpt, iters=2).refine(imgs, K_IMG, [1, 2, 1], GOOD, [0, 0, 1])
    ref = make_refiner(ckpt, iters=2, compile=True)
    keys = sorted(ref.model.state_dict())
    comp = ref.refine(imgs, K_IMG, [1, 2, 1], GOOD, [0, 0, 1])
    assert ref._compiled, "torch.compile fell back to eager on this machine"
    assert sorted(ref.model.state_dict()) == keys
    assert torch.allclose(eager.poses, comp.poses, atol=1e-4)
    assert torch.allclose(eager.confidence, comp.confidence, atol=1e-4)


def test_compile_failure_falls_back_to_eager_with_a_warning(ckpt, monkeypatch):
    imgs = images()
    eager = make_refiner(ckpt, iters=2).refine(imgs, K_IMG, [1, 2, 1], GOOD, [0, 0, 1])
    monkeypatch.setattr(
        torch, "compile", lambda fn, **kw: lambda *a, **k: (_ for _ in ()).throw(RuntimeError("no C++ compiler found"))
    )
    ref = make_refiner(ckpt, iters=2, compile=True)
    with pytest.warns(RuntimeWarning, match="torch.compile is not usable here.*no C\\+\\+ compiler"):
        res = ref.refine(imgs, K_IMG, [1, 2, 1], GOOD, [0, 0, 1])
    assert not ref._compiled and "forward" not in vars(ref.model.update)
    assert torch.allclose(eager.poses, res.poses, atol=1e-6)


def rendered_boxes(poses, obj_ids, seed=0):
    """One image of the MESHES boxes at `poses` over noise (the torch rasteriser), uint8 (H,W,3)."""
    from scflow.render import create_renderer

    r = create_renderer("torch", "cpu")
    for o, m in MESHES.items():
        r.add_mesh(o, m)
    img = images(1, seed)[0].astype(np.float32) / 255.0
    K = torch.as_tensor(K_IMG).float().expand(len(poses), 3, 3)
    out = r.render(obj_ids, torch.as_tensor(poses).float(), K, (H, W))
    for k in range(len(poses)):  # painter's order is fine: the test poses do not overlap much
        m = out.mask[k].numpy()
        img[m] = out.rgb[k].numpy()[m]
    return (img * 255).round().astype(np.uint8)


def test_polish_runs_after_the_network_on_the_usable_instances(ckpt, monkeypatch):
    """polish="dis": the network's iterations are those of the unpolished Refiner, the final poses then move
    (the DIS + PnP polish on an image of the boxes), a passed-through instance stays as given, and the polish
    has its own timing inside the instances' times. These boxes project to under 60 px in the 320x240 image,
    so the shipped polish leaves them at the network's pose (POLISH_PARAMS.min_box_px); without that gate they
    are polished."""
    import dataclasses

    import scflow.polish

    gt = GOOD[:2]
    img = rendered_boxes(gt, [1, 2])
    start = np.concatenate([gt, pose(0.0, (0, 0, -500))[None]])
    start[:2, 2, 3] += 15.0
    plain = make_refiner(ckpt, iters=2).refine([img], K_IMG, [1, 2, 1], start)
    ref = make_refiner(ckpt, iters=2, polish="dis")
    assert ref.polish == "dis" and make_refiner(ckpt).polish == "none"  # a checkpoint without the record: off
    assert scflow.polish.POLISH_PARAMS.min_box_px == 60.0
    gated = ref.refine([img], K_IMG, [1, 2, 1], start)
    assert torch.equal(gated.poses, plain.poses)
    monkeypatch.setattr(
        scflow.polish, "POLISH_PARAMS", dataclasses.replace(scflow.polish.POLISH_PARAMS, min_box_px=0.0)
    )
    res = make_refiner(ckpt, iters=2, polish="dis").refine([img], K_IMG, [1, 2, 1], start)
    for a, b in zip(plain.iter_poses, res.iter_poses):
        assert torch.allclose(a, b, atol=1e-5)
    assert torch.allclose(res.confidence, plain.confidence, atol=1e-5)
    assert float((res.poses[:2] - plain.poses[:2]).abs().max()) > 1e-3
    assert torch.equal(res.poses[2], torch.as_tensor(start[2])) and res.reasons[2] is not None
    R = res.poses[:2, :3, :3]
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3, dtype=R.dtype).expand(2, 3, 3), atol=1e-9)
    assert res.timings["polish"] > 0 and plain.timings["polish"] == 0.0
    assert float(res.instance_time.sum()) <= res.timings["total"] - res.timings["setup"] + 1e-6
    with pytest.raises(InputError, match="unknown polish"):
        make_refiner(ckpt, polish="icp")


def test_unusable_inputs_pass_through(ckpt):
    bad = np.stack(
        [
            pose(0.0, (0, 0, -500)),  # behind the camera
            pose(0.0, (1e5, 0, 1000)),  # far outside the image
            pose(0.0, (0, 0, 1e6)),  # a fraction of a pixel
            pose(0.0, (0, 0, 600)),
            GOOD[0],
        ]
    )
    bad[3, 0, 0] = np.nan
    ref = make_refiner(ckpt)
    res = ref.refine(images(1), K_IMG, [1, 1, 1, 1, 1], bad)
    assert res.usable.tolist() == [False, False, False, False, True]
    assert "behind the camera" in res.reasons[0]
    assert "outside" in res.reasons[1]
    assert "covers only" in res.reasons[2]
    assert "NaN" in res.reasons[3]
    inp = torch.as_tensor(bad)
    for i in range(4):
        assert torch.equal(torch.nan_to_num(res.poses[i], 7.0), torch.nan_to_num(inp[i], 7.0))
        assert all(torch.equal(torch.nan_to_num(p[i], 7.0), torch.nan_to_num(inp[i], 7.0)) for p in res.iter_poses)
        assert float(res.confidence[i]) == 0.0
    assert float((res.poses[4] - inp[4]).abs().max()) > 1e-4


def test_instance_problems_closed_form():
    """A flat square of half-side a at depth z projects to 2 a f / z pixels per side."""
    from scflow.refine import instance_problems

    def square(a):
        return torch.tensor([[[-a, -a, 0.0], [a, -a, 0.0], [a, a, 0.0], [-a, a, 0.0]]])

    T = torch.as_tensor(pose(0.0, (0, 0, 1000)))[None]
    K = torch.as_tensor(K_IMG)[None]
    hw = torch.tensor([[H, W]])
    assert instance_problems(square(10.0), T, K, hw) == [None]  # 10 x 10 px = 100: enough
    r = instance_problems(square(9.0), T, K, hw)[0]  # 9 x 9 = 81 px
    assert r is not None and "covers only 81 px" in r
    # Half of a 40 x 40 px square beyond the right border: 20.5 x 40 px visible (the border is at W - 0.5).
    Tr = torch.as_tensor(pose(0.0, (1000 * (W - 1 - 159.5) / 500, 0, 1000)))[None]
    assert instance_problems(square(40.0), Tr, K, hw) == [None]
    assert "covers only 820 px" in instance_problems(square(40.0), Tr, K, hw, min_area=1000)[0]


def test_chunk_size_from_memory_budget():
    from scflow.refine import chunk_size

    per = 4 * (64 / 8) ** 4 * 4 / 3 + 2048 * 64**2  # bytes per instance at a 64 px crop
    assert chunk_size(16, 64) == 16
    assert chunk_size(16, 64, 40) == int(40 * 2**20 // per) == 4
    assert chunk_size(16, 256, 1) == 1
    with pytest.raises(InputError):
        chunk_size(0, 64)


def test_unknown_objects_are_a_checkpoint_error(ckpt, tmp_path):
    """Per-class checkpoints refuse ids they were not trained on; class-agnostic ones refine any id (the
    `novel_objects` mark of `scflow train --novel-objects` is no longer needed for that)."""
    ref = make_refiner(ckpt)
    with pytest.raises(CheckpointError, match=r"not trained on object\(s\) \[7\].*per-class.*class-agnostic"):
        ref.refine(images(1), K_IMG, [1, 7], GOOD[:2])
    for novel in (False, True):
        agn = make_refiner(save_tiny(tmp_path / f"agn{novel}", object_ids=(1,), class_agnostic=True, novel=novel))
        assert agn.object_ids == [1] and agn.novel_objects
        assert agn.check_objects([1, 2, 2]) == [2]
        res = agn.refine(images(1), K_IMG, [1, 2], GOOD[:2])  # obj 2 is new to it: allowed
        assert res.usable.all()


def test_trained_id_with_another_diameter_warns_once(tmp_path):
    d1 = MESHES[1].diameter
    ref = make_refiner(save_tiny(tmp_path / "d", class_agnostic=True, diameters=(1.04 * d1, 150.0)))
    with pytest.warns(UserWarning) as rec:
        ref.refine(images(1), K_IMG, [1, 2], GOOD[:2])
        ref.refine(images(1), K_IMG, [1, 2], GOOD[:2])  # checked once per object and Refiner
    msgs = [str(w.message) for w in rec]
    assert len(msgs) == 1, msgs  # obj 1 is within 5%, obj 2 (90.6 vs 150 mm) is not
    assert msgs[0].startswith("warning: obj 2:") and "90.6 mm" in msgs[0] and "150.0 mm" in msgs[0]
    assert "same id" in msgs[0] and "novel object" in msgs[0]


@pytest.fixture(scope="module")
def demo_synthetic_errors():
    """Accuracy on held-out synthetic data: 16 demo objects rendered alone at random poses on noise
    backgrounds (a seed not used by the demo split), perturbed with the paper noise (`perturb_pose`'s
    defaults, 15 deg / 15 / 15 / 50 mm), refined with the shipped demo checkpoint (1 cycle)
    -> (initial, refined) ADD/d per instance."""
    from scflow.assets import demo_models_dir
    from scflow.bop.models import load_models
    from scflow.geometry import perturb_pose, random_rotation, transform_points
    from scflow.refine import Refiner

    # The network's own accuracy: no polish (scflow.polish), which could hide a network that got worse.
    ref = Refiner.from_checkpoint("demo", meshes=demo_models_dir(), device="cpu", polish="none")
    ids = ref.object_ids[:4]
    meshes = load_models(demo_models_dir(), ids)
    g = torch.Generator().manual_seed(12345)
    n = 16
    obj = [ids[i % len(ids)] for i in range(n)]
    R = random_rotation(n, generator=g, dtype=torch.float64)
    t = torch.stack(
        [
            torch.empty(n).uniform_(-40, 40, generator=g),
            torch.empty(n).uniform_(-30, 30, generator=g),
            torch.empty(n).uniform_(500, 800, generator=g),
        ],
        1,
    ).double()
    T_gt = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    T_gt[:, :3, :3], T_gt[:, :3, 3] = R, t
    Kt = torch.as_tensor(K_IMG * [[2, 1, 2], [1, 2, 2], [1, 1, 1]])  # 640x480 camera
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        ref.prepare(obj)
        r = ref.renderer.render(obj, T_gt.float(), Kt.float().expand(n, 3, 3), (480, 640))
        bg = torch.rand(n, 480, 640, 3, generator=g) * 0.6 + 0.2
        img = torch.where(r.mask[..., None].cpu(), r.rgb.cpu(), bg)
        T0 = perturb_pose(T_gt, generator=g)
        res = ref.refine([im.permute(2, 0, 1) for im in img], Kt.expand(n, 3, 3), obj, T0, list(range(n)))
    finally:
        torch.set_num_threads(threads)
    pts = torch.stack([torch.from_numpy(meshes[o].sample_points(500)).double() for o in obj])
    diam = torch.tensor([meshes[o].diameter for o in obj], dtype=torch.float64)

    def add(T):
        return (transform_points(T, pts) - transform_points(T_gt, pts)).norm(dim=-1).mean(-1) / diam

    return add(T0), add(res.poses)


def test_demo_checkpoint_cuts_the_median_pose_error_under_the_paper_noise(demo_synthetic_errors):
    """16 instances at the paper's noise, the checkpoint's recommended 2 cycles. Measured (CPU, 1 thread):
    median ADD/d 0.378 -> 0.075 (x0.20) with the refiner shipped in session 11 (2x wider encoder); 0.052 (x0.14)
    with session 8's; 0.091 (x0.24) with session 7's
    (1 cycle 0.118, 3 cycles 0.054; the session's first wide-head checkpoint gave 0.053); the session-5 one
    gave 0.196 at 1 cycle, the 64 px one before it 0.292. A random or identity network does not move it
    (tests/test_refine_accuracy.py has the demo split and the bugs this kind of test catches)."""
    before, after = demo_synthetic_errors
    assert float(after.median()) < 0.35 * float(before.median()), (float(before.median()), float(after.median()))


def test_demo_checkpoint_lifts_the_share_under_a_tenth_of_the_diameter(demo_synthetic_errors):
    """Share of the 16 instances under 0.1 d: measured 0 -> 10/16 (2 cycles) with the session-11 checkpoint and
    with the session-8 one,
    0 -> 8/16 (1 cycle 6/16, 3 cycles 12/16) with session 7's. The bar, +0.4 (7/16), was a strict xfail
    until then: the session-5 checkpoint lifted it only to 3/16."""
    before, after = demo_synthetic_errors
    gain = float((after < 0.1).double().mean()) - float((before < 0.1).double().mean())
    assert gain >= 0.4, gain


# ------------------------------------------------------------------------------------------ CLI
def write_dataset(root: Path, n_images=2):
    from scflow.bop.images import write_rgb
    from scflow.bop.scene import save_scene_camera
    from scflow.mesh import save_ply

    for o, m in MESHES.items():
        save_ply(m, root / "models" / f"obj_{o:06d}.ply")
    scene = root / "test" / "000001"
    save_scene_camera(scene / "scene_camera.json", {i: {"cam_K": K_IMG, "depth_scale": 1.0} for i in range(n_images)})
    for i, im in enumerate(images(n_images)):
        write_rgb(scene / "rgb" / f"{i:06d}.png", im)


def init_rows(poses_by_image):
    from scflow.bop.results import PoseEstimate

    rows = []
    for im, items in poses_by_image.items():
        for obj, score, T in items:
            rows.append(PoseEstimate(1, im, obj, score, T[:3, :3].copy(), T[:3, 3].copy(), 0.5))
    return rows


@pytest.fixture()
def bop(tmp_path):
    write_dataset(tmp_path / "ds")
    return tmp_path / "ds"


def run_cli(*argv):
    from scflow.cli import main

    return main(["refine", *map(str, argv)])


def test_cli_csv_in_csv_out(bop, ckpt, tmp_path, capsys):
    from scflow.bop.results import read_results_csv, write_results_csv

    behind = pose(0.0, (0, 0, -400))
    init = init_rows({0: [(1, 0.9, GOOD[0]), (2, 0.8, GOOD[1]), (1, 0.3, behind)], 1: [(2, 0.7, GOOD[2])]})
    write_results_csv(tmp_path / "init.csv", init)
    out = tmp_path / "out" / "refined.csv"
    rc = run_cli(
        bop,
        "--init",
        tmp_path / "init.csv",
        "--out",
        out,
        "--checkpoint",
        ckpt,
        "--device",
        "cpu",
        "--iters",
        "2",
        "--batch-size",
        "2",
        "--no-progress",
    )
    err = capsys.readouterr().err
    assert rc == 0, err
    got = read_results_csv(out)
    assert [(e.scene_id, e.im_id, e.obj_id, e.score) for e in got] == [
        (e.scene_id, e.im_id, e.obj_id, e.score) for e in init
    ]
    t0 = {e.time for e in got if e.im_id == 0}
    t1 = {e.time for e in got if e.im_id == 1}
    assert len(t0) == 1 and len(t1) == 1 and min(t0 | t1) > 0 and t0 != {0.5}
    # The unusable row is unchanged and reported on one warning line, plus the summary count.
    assert np.allclose(got[2].t, behind[:3, 3]) and np.allclose(got[2].R, behind[:3, :3])
    assert not np.allclose(got[0].t, GOOD[0][:3, 3], atol=1e-3)
    warn = [ln for ln in err.splitlines() if ln.startswith("warning:")]
    assert len(warn) == 2 and "row 3" in warn[0] and "behind the camera" in warn[0]
    assert "1 instance(s)" in warn[1]


@pytest.mark.parametrize("case", ["missing_init", "bad_csv", "unknown_object", "unknown_image", "missing_dataset"])
def test_cli_bad_input_exit_2(case, bop, ckpt, tmp_path, capsys):
    from scflow.bop.results import write_results_csv

    init = tmp_path / "init.csv"
    dataset = bop
    if case == "bad_csv":
        init.write_text("scene_id,im_id,obj_id,score,R,t,time\n1,0,1,0.5,1 0 0 0 1 0 0 0 1\n")
    elif case == "unknown_object":
        write_results_csv(init, init_rows({0: [(7, 0.5, GOOD[0])]}))
    elif case == "unknown_image":
        write_results_csv(init, init_rows({5: [(1, 0.5, GOOD[0])]}))
    elif case == "missing_dataset":
        write_results_csv(init, init_rows({0: [(1, 0.5, GOOD[0])]}))
        dataset = tmp_path / "nope"
    out = tmp_path / "out.csv"
    rc = run_cli(dataset, "--init", init, "--out", out, "--checkpoint", ckpt, "--device", "cpu", "--no-progress")
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("scflow refine: error:")
    assert not out.exists()
    expect = {
        "missing_init": "not found",
        "bad_csv": "init.csv:2",
        "unknown_object": "[7]",
        "unknown_image": "image 5",
        "missing_dataset": "not found",
    }[case]
    assert expect in err[0]


def test_cli_demo_refiner_takes_new_ids_and_flags_reused_ones(bop, tmp_path, capsys):
    """The user's story: own objects imported as ids 1 and 2 (the demo's soccer ball, 110 mm, and mug, 120 mm)
    and 8 (new) refined with the class-agnostic demo refiner: all refined, one warning per reused id naming
    both diameters, one note for the new id."""
    from scflow.bop.results import read_results_csv, write_results_csv
    from scflow.mesh import save_ply

    save_ply(MESHES[2], bop / "models" / "obj_000008.ply")
    write_results_csv(tmp_path / "init.csv", init_rows({0: [(1, 0.9, GOOD[0]), (2, 0.8, GOOD[1]), (8, 0.7, GOOD[2])]}))
    out = tmp_path / "out.csv"
    rc = run_cli(
        bop,
        "--init",
        tmp_path / "init.csv",
        "--out",
        out,
        "--checkpoint",
        "demo",
        "--device",
        "cpu",
        "--iters",
        "1",
        "--no-progress",
    )
    err = capsys.readouterr().err.splitlines()
    assert rc == 0, err
    assert [e.obj_id for e in read_results_csv(out)] == [1, 2, 8]
    warn = [ln for ln in err if ln.startswith("warning:")]
    assert len(warn) == 2, err
    assert warn[0].startswith("warning: obj 1:") and "78.1 mm" in warn[0] and "110.0 mm" in warn[0]
    assert warn[1].startswith("warning: obj 2:") and "90.6 mm" in warn[1] and "120.0 mm" in warn[1]
    note = [ln for ln in err if ln.startswith("note:")]
    assert len(note) == 1 and "[8]" in note[0] and "class-agnostic" in note[0]


def test_cli_per_class_checkpoint_refuses_new_ids_and_flags_reused_ones(bop, tmp_path, capsys):
    from scflow.bop.results import write_results_csv

    ck = save_tiny(tmp_path / "pc", diameters=(1.04 * MESHES[1].diameter, 150.0))  # obj 1 within 5%, obj 2 not
    write_results_csv(tmp_path / "ok.csv", init_rows({0: [(1, 0.9, GOOD[0]), (2, 0.8, GOOD[1])]}))
    rc = run_cli(
        bop,
        "--init",
        tmp_path / "ok.csv",
        "--out",
        tmp_path / "o.csv",
        "--checkpoint",
        ck,
        "--device",
        "cpu",
        "--iters",
        "1",
        "--no-progress",
    )
    err = capsys.readouterr().err.splitlines()
    assert rc == 0, err
    warn = [ln for ln in err if ln.startswith("warning:")]
    assert len(warn) == 1 and warn[0].startswith("warning: obj 2:") and "150.0 mm" in warn[0], err
    assert "per-class pose head" in warn[0] and not [ln for ln in err if ln.startswith("note:")]
    from scflow.mesh import save_ply

    save_ply(MESHES[1], bop / "models" / "obj_000008.ply")
    write_results_csv(tmp_path / "new.csv", init_rows({0: [(1, 0.9, GOOD[0]), (8, 0.8, GOOD[1])]}))
    rc = run_cli(
        bop,
        "--init",
        tmp_path / "new.csv",
        "--out",
        tmp_path / "n.csv",
        "--checkpoint",
        ck,
        "--device",
        "cpu",
        "--no-progress",
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert "not trained on object(s) [8]" in err[0] and "per-class" in err[0] and "class-agnostic" in err[0]
    assert not (tmp_path / "n.csv").exists()


def test_cli_interrupt_leaves_no_output(bop, ckpt, tmp_path, monkeypatch, capsys):
    from scflow import refine as refine_mod
    from scflow.bop.results import write_results_csv

    write_results_csv(tmp_path / "init.csv", init_rows({0: [(1, 0.9, GOOD[0])], 1: [(2, 0.7, GOOD[2])]}))
    calls = {"n": 0}
    orig = refine_mod.Refiner.refine

    def interrupted(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return orig(self, *a, **k)

    monkeypatch.setattr(refine_mod.Refiner, "refine", interrupted)
    out = tmp_path / "out.csv"
    rc = run_cli(
        bop,
        "--init",
        tmp_path / "init.csv",
        "--out",
        out,
        "--checkpoint",
        ckpt,
        "--device",
        "cpu",
        "--batch-size",
        "1",
        "--no-progress",
    )
    assert rc == 130 and calls["n"] == 2
    assert not out.exists() and not list(tmp_path.glob(".out.csv*"))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu(ckpt):
    from scflow.refine import Refiner

    a = make_refiner(ckpt).refine(images(), K_IMG, [1, 2, 1], GOOD, [0, 0, 1])
    b = Refiner.from_checkpoint(ckpt, meshes=MESHES, device="cuda").refine(images(), K_IMG, [1, 2, 1], GOOD, [0, 0, 1])
    assert b.poses.device.type == "cpu"
    assert torch.allclose(a.poses, b.poses, atol=1e-2)


def test_diverged_network_output_keeps_start_pose(ckpt, monkeypatch):
    ref = make_refiner(ckpt, iters=2)
    orig = ref.model.forward

    def nan_for_first(*a, **k):
        o = orig(*a, **k)
        o["poses"] = [p.clone() for p in o["poses"]]
        o["poses"][-1][0] = float("nan")
        return o

    monkeypatch.setattr(ref.model, "forward", nan_for_first)
    res = ref.refine(images(1), K_IMG, [1, 2], GOOD[:2])
    assert torch.allclose(res.poses[0], torch.as_tensor(GOOD[0]), atol=1e-4) and float(res.confidence[0]) == 0
    assert torch.isfinite(res.poses).all() and float((res.poses[1] - torch.as_tensor(GOOD[1])).abs().max()) > 1e-4

"""Synthetic BOP data (scflow.synth), procedural backgrounds, and the shipped demo object set."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from scflow import synth, synth_scene
from scflow.errors import InputError

W, H = 160, 120  # small images keep the tests fast; the code paths are the same as at 640x480


def _plate(sx: float, sy: float):
    """A flat square plate facing +z (two triangles): its silhouette is exactly the projected rectangle."""
    from scflow.mesh import Mesh

    v = np.array([[-sx, -sy, 0], [sx, -sy, 0], [sx, sy, 0], [-sx, sy, 0]], np.float32) / 2
    f = np.array([[0, 1, 2], [0, 2, 3]], np.int64)
    n = np.tile(np.float32([0, 0, -1]), (4, 1))
    return Mesh(v, f, n, np.full((4, 3), 0.5, np.float32), None, None, "plate")


def _write_models(root: Path) -> Path:
    import trimesh

    from scflow.bop.models import compute_model_info, save_models_info
    from scflow.mesh import Mesh, save_ply

    root.mkdir(parents=True, exist_ok=True)
    infos = {}
    shapes = [
        trimesh.creation.box((60, 40, 30)),
        trimesh.creation.icosphere(2, 35.0),
        trimesh.creation.cylinder(25, 90, sections=24),
    ]
    for i, tm in enumerate(shapes, 1):
        v = np.asarray(tm.vertices, np.float32)
        c = (v - v.min(0)) / np.ptp(v, 0)
        m = Mesh(v, np.asarray(tm.faces, np.int64), np.asarray(tm.vertex_normals, np.float32), c.astype(np.float32))
        save_ply(m, root / f"obj_{i:06d}.ply")
        infos[i] = compute_model_info(m)
    save_models_info(root / "models_info.json", infos)
    return root


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> Path:
    return _write_models(tmp_path_factory.mktemp("models") / "models")


@pytest.fixture(scope="module")
def dataset(models, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ds") / "ds"
    s = synth.synthesize(
        models, out, "test", n_images=6, seed=3, objects_per_image=(3, 4), width=W, height=H, progress=False
    )
    assert (s.n_written, s.n_skipped) == (6, 0)
    return out


@pytest.fixture(scope="module")
def renderer(models):
    from scflow.bop.models import load_models
    from scflow.render.base import create_renderer

    r = create_renderer("gl")
    for o, m in load_models(models).items():
        r.add_mesh(o, m)
    return r


def _tree_bytes(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


# --------------------------------------------------------------------------- dataset round trip


def test_round_trip_through_bop_reader(dataset):
    from scflow.bop.dataset import BopDataset

    ds = BopDataset(dataset)
    split = ds.split("test")
    assert split.scene_ids == [0]
    assert split.image_ids(0) == list(range(6))
    assert sorted(ds.models_info) == [1, 2, 3]
    cam = json.loads((dataset / "camera.json").read_text())
    assert (cam["width"], cam["height"], cam["depth_scale"]) == (W, H, synth.DEPTH_SCALE)
    n_targets = 0
    for im_id in split.image_ids(0):
        K, scale = split.camera(0, im_id)
        np.testing.assert_allclose(K, synth_scene.default_K(W, H))
        assert scale == synth.DEPTH_SCALE
        gts, infos = split.gt(0, im_id), split.gt_info(0, im_id)
        assert 3 <= len(gts) == len(infos) <= 4
        assert split.rgb(0, im_id).shape == (H, W, 3)
        for g in gts:
            np.testing.assert_allclose(g.R @ g.R.T, np.eye(3), atol=1e-9)
            assert synth_scene.Z_RANGE_MM[0] <= g.t[2] <= synth_scene.Z_RANGE_MM[1]
        n_targets += sum(1 for i in infos if i["visib_fract"] >= 0.1)
    targets = split.targets()
    assert sum(t.inst_count for t in targets) == n_targets > 0


def test_masks_agree_with_depth_and_independent_renders(dataset, renderer):
    """Re-render every GT instance alone at its GT pose: the silhouette is mask/, the stored depth equals
    the instance's depth on mask_visib/, and visib_fract / px counts follow from the masks."""
    from scflow.bop.dataset import BopDataset

    split = BopDataset(dataset).split("test")
    for im_id in split.image_ids(0):
        K, _ = split.camera(0, im_id)
        depth = split.depth(0, im_id)
        union = np.zeros((H, W), bool)
        for g, info in zip(split.gt(0, im_id), split.gt_info(0, im_id)):
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = g.R, g.t
            out = renderer.render(
                [g.obj_id],
                torch.tensor(T[None], dtype=torch.float32),
                torch.tensor(K[None], dtype=torch.float32),
                (H, W),
            )
            m_ref, d_ref = out.mask[0].numpy(), out.depth[0].numpy()
            mask, vis = split.mask(0, im_id, g.gt_id), split.mask_visib(0, im_id, g.gt_id)
            assert (mask == m_ref).mean() > 0.999  # same renderer; float32 vs float64 pose rounding only
            assert not (vis & ~mask).any()
            # Visible pixels: the scene depth is this instance's depth (up to 16-bit quantisation).
            assert np.abs(depth[vis] - d_ref[vis]).max() <= synth.DEPTH_SCALE
            # Hidden pixels of the silhouette: something else is in front by more than delta.
            hidden = mask & ~vis & m_ref
            assert (depth[hidden] < d_ref[hidden] - synth_scene.VISIB_DELTA_MM / 1.5).all()
            assert info["px_count_visib"] == vis.sum()
            assert info["px_count_valid"] == mask.sum()
            assert info["px_count_all"] >= mask.sum()
            assert math.isclose(info["visib_fract"], vis.sum() / info["px_count_all"])
            if vis.any():
                ys, xs = np.nonzero(vis)
                assert list(info["bbox_visib"]) == [xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min()]
            union |= vis
        assert ((depth > 0) == union).all()


def _plate_count(lo: float, hi: float) -> int:
    """Pixel centres (integers) strictly inside (lo, hi)."""
    return max(0, math.ceil(hi) - math.floor(lo) - 1)


def test_visib_fract_on_constructed_occlusion_and_truncation():
    """Front plate A (40 x 40 mm at 400 mm) hides part of plate B (200 x 60 mm at 600 mm); B also sticks
    out of the image on the left. Counts follow from the projected rectangles at integer pixel centres."""
    from scflow.render.base import create_renderer

    r = create_renderer("gl")
    r.add_mesh(1, _plate(40, 40))
    r.add_mesh(2, _plate(200, 60))
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    TA, TB = np.eye(4), np.eye(4)
    TA[:3, 3] = [-41.3, 3.1, 400.0]
    TB[:3, 3] = [-150.3, 1.7, 600.0]
    objs = [synth_scene.SceneObject(1, TA), synth_scene.SceneObject(2, TB)]
    radii = {1: math.hypot(20, 20), 2: math.hypot(100, 30)}
    sc = synth_scene.render_scene(r, objs, radii, K, W, H)

    def rect(T, sx, sy):
        x, y, z = T[:3, 3]
        return (
            79.5 + 200 * (x - sx / 2) / z,
            79.5 + 200 * (x + sx / 2) / z,
            59.5 + 200 * (y - sy / 2) / z,
            59.5 + 200 * (y + sy / 2) / z,
        )

    a, b = rect(TA, 40, 40), rect(TB, 200, 60)
    n_a = _plate_count(a[0], a[1]) * _plate_count(a[2], a[3])
    n_b_all = _plate_count(b[0], b[1]) * _plate_count(b[2], b[3])
    n_b_img = _plate_count(max(b[0], -0.5), b[1]) * _plate_count(b[2], b[3])
    ov = _plate_count(max(a[0], b[0], -0.5), min(a[1], b[1])) * _plate_count(max(a[2], b[2]), min(a[3], b[3]))
    assert b[0] < 0 < ov < n_a  # truncated on the left, partly occluded
    ia, ib = sc.gt_info
    assert (ia["px_count_all"], ia["px_count_visib"], ia["visib_fract"]) == (n_a, n_a, 1.0)
    assert ib["px_count_all"] == n_b_all  # counts the truncated part (BOP's enlarged canvas)
    assert ib["px_count_valid"] == n_b_img
    assert ib["px_count_visib"] == n_b_img - ov
    assert math.isclose(ib["visib_fract"], (n_b_img - ov) / n_b_all)
    assert ib["bbox_obj"][0] == math.floor(b[0]) + 1 < 0  # first covered column, left of the image
    assert sc.scene_depth[sc.visib[0]].min() == pytest.approx(400.0, abs=1e-3)


def test_composite_closed_form():
    depths = np.zeros((2, 4, 5), np.float32)
    masks = np.zeros((2, 4, 5), bool)
    masks[0, :, :2], depths[0, :, :2] = True, 500.0
    masks[1, :, :4], depths[1, :, :4] = True, 503.0  # within delta behind object 0: still visible (BOP)
    depths[1, :2, :4] = 520.0
    front, scene, visib = synth_scene.composite(depths, masks, np.ones((4, 5), np.float32), delta=5.0)
    assert (front[:, :2] == 0).all() and (front[:, 2:4] == 1).all()
    assert (scene[:, :2] == 500).all() and (scene[:, 4] == 0).all()
    assert visib[1].sum() == 8 + 4  # the 4x2 columns it owns + 2x2 pixels only 3 mm behind object 0
    assert visib[0].sum() == 8


# --------------------------------------------------------------------------- determinism, resume


def test_same_seed_byte_identical_and_resume(models, dataset, tmp_path, monkeypatch):
    ref = _tree_bytes(dataset)
    again = tmp_path / "again"
    synth.synthesize(
        models, again, "test", n_images=6, seed=3, objects_per_image=(3, 4), width=W, height=H, progress=False
    )
    assert _tree_bytes(again) == ref

    # Interrupt after 4 images, then resume: same bytes, finished images not rewritten.
    part = tmp_path / "part"
    real = synth.render_image
    calls = {"n": 0}

    def flaky(*a, **k):
        calls["n"] += 1
        if calls["n"] == 5:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(synth, "render_image", flaky)
    with pytest.raises(KeyboardInterrupt):
        synth.synthesize(
            models, part, "test", n_images=6, seed=3, objects_per_image=(3, 4), width=W, height=H, progress=False
        )
    monkeypatch.setattr(synth, "render_image", real)
    done = json.loads((part / "test" / "000000" / "scene_gt.json").read_text())
    assert sorted(int(k) for k in done) == [0, 1, 2, 3]
    rgb0 = part / "test" / "000000" / "rgb" / "000000.png"
    stamp = rgb0.stat().st_mtime_ns, rgb0.stat().st_ino
    s = synth.synthesize(
        models, part, "test", n_images=6, seed=3, objects_per_image=(3, 4), width=W, height=H, progress=False
    )
    assert (s.n_written, s.n_skipped) == (2, 4)
    assert (rgb0.stat().st_mtime_ns, rgb0.stat().st_ino) == stamp
    assert _tree_bytes(part) == ref

    other = tmp_path / "other"
    synth.synthesize(
        models, other, "test", n_images=1, seed=4, objects_per_image=(3, 4), width=W, height=H, progress=False
    )
    assert _tree_bytes(other)["test/000000/rgb/000000.png"] != ref["test/000000/rgb/000000.png"]
    with pytest.raises(InputError, match="other settings"):  # resuming with another seed is refused
        synth.synthesize(
            models, other, "test", n_images=2, seed=5, objects_per_image=(3, 4), width=W, height=H, progress=False
        )


def test_scenes_split_at_images_per_scene_and_train_has_no_targets(models, tmp_path, monkeypatch):
    monkeypatch.setattr(synth, "IMAGES_PER_SCENE", 2)
    s = synth.synthesize(
        models,
        tmp_path / "t",
        "train",
        n_images=3,
        seed=0,
        objects_per_image=(1, 2),
        width=64,
        height=48,
        progress=False,
    )
    assert s.n_scenes == 2
    assert sorted(p.name for p in (tmp_path / "t" / "train").iterdir() if p.is_dir()) == ["000000", "000001"]
    assert not (tmp_path / "t" / "test_targets_bop19.json").exists()


def test_arrangement_statistics():
    """Depths in 300-1000 mm, projected centres inside the image, rotations uniform (mean R ~ 0)."""
    K = synth_scene.default_K(640, 480)
    rng = np.random.default_rng(0)
    Rs, zs = [], []
    for _ in range(300):
        for ob in synth_scene.sample_arrangement(rng, {1: 60.0, 2: 100.0}, K, 640, 480, (3, 5)):
            u, v, z = K @ ob.T[:3, 3]
            assert 0 <= u / z < 640 and 0 <= v / z < 480
            Rs.append(ob.T[:3, :3])
            zs.append(ob.T[2, 3])
    zs = np.array(zs)
    assert zs.min() >= 300 and zs.max() <= 1000 and zs.std() > 100
    assert np.abs(np.mean(Rs, axis=0)).max() < 0.06  # E[R] = 0 for the Haar measure; ~1200 samples


def test_bad_arguments(models, tmp_path):
    with pytest.raises(InputError, match="objects-per-image"):
        synth.synthesize(models, tmp_path / "x", "train", 1, objects_per_image=(3, 2), progress=False)
    with pytest.raises(InputError, match="split"):
        synth.synthesize(models, tmp_path / "x", "../up", 1, progress=False)
    with pytest.raises(InputError, match="models_info"):
        synth.synthesize(tmp_path, tmp_path / "x", "train", 1, progress=False)


def test_cli_and_user_backgrounds(models, tmp_path):
    import cv2

    from scflow.cli import main

    bgdir = tmp_path / "bg"
    bgdir.mkdir()
    cv2.imwrite(str(bgdir / "a.png"), np.full((50, 70, 3), (0, 0, 255), np.uint8))  # pure red (BGR)
    rc = main(
        [
            "synth",
            "--models",
            str(models),
            "--out",
            str(tmp_path / "c"),
            "--split",
            "train",
            "--images",
            "2",
            "--objects-per-image",
            "1-1",
            "--width",
            "64",
            "--height",
            "48",
            "--backgrounds",
            str(bgdir),
            "--no-progress",
        ]
    )
    assert rc == 0
    from scflow.bop.images import read_depth, read_rgb

    rgb = read_rgb(tmp_path / "c/train/000000/rgb/000000.png").astype(float)
    bg = read_depth(tmp_path / "c/train/000000/depth/000000.png") == 0
    assert (rgb[bg][:, 0] > rgb[bg][:, 1] + 100).mean() > 0.95  # background comes from the red image
    with pytest.raises(SystemExit) as err:  # argparse rejects a bad range before anything runs
        main(["synth", "--models", str(models), "--out", str(tmp_path / "d"), "--objects-per-image", "4-2"])
    assert err.value.code == 2 and not (tmp_path / "d").exists()
    assert main(["synth", "--models", str(tmp_path / "nope"), "--out", str(tmp_path / "d")]) == 2  # one-line error


def test_procedural_backgrounds_seeded():
    from scflow.backgrounds import KINDS, procedural_background

    for k in KINDS:
        a = procedural_background(np.random.default_rng(1), 48, 64, k)
        b = procedural_background(np.random.default_rng(1), 48, 64, k)
        assert a.shape == (48, 64, 3) and a.dtype == np.uint8 and (a == b).all()
        assert a.std() > 1.0  # never a flat colour
    c = procedural_background(np.random.default_rng(2), 48, 64, "noise")
    assert not (c == procedural_background(np.random.default_rng(1), 48, 64, "noise")).all()


# --------------------------------------------------------------------------- demo assets


def test_demo_object_set():
    from scflow.assets import demo_models_dir
    from scflow.bop.models import is_symmetric, load_models, load_models_info

    d = demo_models_dir()
    infos = load_models_info(d / "models_info.json")
    meshes = load_models(d)
    assert len(infos) >= 5 and sorted(meshes) == sorted(infos)
    diam = [i.diameter for i in infos.values()]
    assert min(diam) <= 75 and max(diam) >= 230 and all(55 <= x <= 255 for x in diam)
    assert sum(m.has_texture for m in meshes.values()) >= 2
    assert any(is_symmetric(i) for i in infos.values())
    assert sum(p.stat().st_size for p in d.iterdir()) < 3e6
    prov = (d / "PROVENANCE.md").read_text()
    assert "zlib" in prov and "scflow models import" in prov and "duck" in prov  # duck: named as excluded
    assert not any("duck" in str(p) for p in d.iterdir())


def test_demo_symmetry_holds_for_the_texture():
    """Rendering a symmetric demo object rotated by any angle of its continuous symmetry gives the same
    image (colour included), so the annotation is valid for appearance, not only for shape."""
    from scflow.assets import demo_models_dir
    from scflow.bop.models import load_models, load_models_info
    from scflow.render.base import create_renderer

    d = demo_models_dir()
    infos = load_models_info(d / "models_info.json")
    sym = [o for o, i in infos.items() if i.symmetries_continuous]
    assert sym
    meshes = load_models(d, sym)
    r = create_renderer("gl")
    K = torch.tensor([[300.0, 0, 63.5], [0, 300.0, 63.5], [0, 0, 1]])
    for o in sym:
        r.add_mesh(o, meshes[o])
        axis = np.asarray(infos[o].symmetries_continuous[0]["axis"], float)
        T0 = np.eye(4)
        T0[:3, :3] = synth_scene.random_rotation(np.random.default_rng(o))
        T0[:3, 3] = [0, 0, 2.5 * infos[o].diameter]
        poses = []
        for ang in (0.0, 0.7, 2.1, 4.0):
            S = np.eye(4)
            S[:3, :3] = _axis_angle(axis, ang)
            poses.append(T0 @ S)
        out = r.render([o] * 4, torch.tensor(np.stack(poses), dtype=torch.float32), K.expand(4, 3, 3), (128, 128))
        rgb, m = out.rgb.numpy(), out.mask.numpy()
        for k in range(1, 4):
            assert (m[k] != m[0]).mean() < 0.01
            both = m[k] & m[0]
            assert np.median(np.abs(rgb[k][both] - rgb[0][both])) < 0.02


def _axis_angle(axis: np.ndarray, ang: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(ang) * Kx + (1 - math.cos(ang)) * Kx @ Kx


def test_demo_dataset_built_once(tmp_path, monkeypatch):
    from scflow import assets
    from scflow.bop.dataset import BopDataset

    monkeypatch.setenv("SCFLOW_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(assets, "DEMO_IMAGES", 3)  # the real one has 20; the build path is the same
    assert not assets.demo_dataset_dir(create=False).exists()
    root = assets.demo_dataset_dir()
    assert root == tmp_path / "cache" / assets.DEMO_VERSION
    split = BopDataset(root).split("test")
    assert split.image_ids(0) == [0, 1, 2] and split.targets()
    stamp = (root / "test" / "000000" / "rgb" / "000000.png").stat().st_mtime_ns
    assert assets.demo_dataset_dir() == root
    assert (root / "test" / "000000" / "rgb" / "000000.png").stat().st_mtime_ns == stamp
    assert not [p for p in root.parent.iterdir() if p.name.startswith(".")]  # no temp folders left


def test_cli_warns_objects_that_cannot_fit_the_camera_distances(tmp_path, capsys):
    """`scflow synth` warns, one stderr line per object, when an object is wider than the frame at the
    nearest camera distance or under ~10 px at the farthest: the user's duck imported with one bare
    --scale 1000 (1.9 m), a 12 mm domino, and a plausible 90 mm box that gets no warning."""
    import trimesh

    from scflow.bop.models import load_models_info
    from scflow.cli import main

    m = tmp_path / "meshes"
    m.mkdir()
    trimesh.creation.box((1.0, 1.0, 1.3)).export(m / "duck.obj")
    trimesh.creation.box((0.0254, 0.00635, 0.0508)).export(m / "domino.obj")
    trimesh.creation.box((0.06, 0.05, 0.04)).export(m / "box.obj")
    models = tmp_path / "models"
    assert (
        main(
            [
                "models",
                "import",
                str(m / "duck.obj"),
                str(m / "domino.obj"),
                str(m / "box.obj"),
                "--out",
                str(models),
                "--scale",
                "1000",
                "--diameter",
                "domino.obj=12",
            ]
        )
        == 0
    )
    capsys.readouterr()
    assert (
        main(["synth", "--models", str(models), "--out", str(tmp_path / "data"), "--images", "0", "--no-progress"]) == 0
    )
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 2, err
    assert err[0].startswith(
        "warning: obj 1 (diameter 1921 mm) is 3688 px across at the nearest camera distance "
        "(300 mm; 1106 px at 1000 mm), more than the 640x480 frame"
    )
    assert err[1].startswith(
        "warning: obj 2 (diameter 12 mm) is only 6.9 px across at the farthest camera distance (1000 mm), under 10 px"
    )
    assert all("scflow models import --scale" in ln for ln in err)
    # the shipped demo objects fit the default camera: `make demo` stays quiet
    from scflow.assets import demo_models_dir

    infos = load_models_info(demo_models_dir() / "models_info.json")
    assert (
        synth_scene.fit_warnings({o: i.diameter for o, i in infos.items()}, synth_scene.default_K(640, 480), 640, 480)
        == []
    )

"""Training data pipeline and loop: pure-function sampling, crops, resume exactness, NaN stop, CLI, learning."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from scflow.errors import InputError


def _make_models(d):
    """One box-shaped object (90x60x36 mm) with a smooth vertex-colour pattern that breaks its symmetry."""
    import trimesh

    from scflow.bop.models import compute_model_info, save_models_info
    from scflow.mesh import Mesh, save_ply

    d.mkdir(parents=True, exist_ok=True)
    tm = trimesh.creation.box(extents=(90.0, 60.0, 36.0)).subdivide().subdivide().subdivide()
    v = np.asarray(tm.vertices, np.float32)
    c = np.stack(
        [
            0.5 + 0.5 * np.sin(v[:, 0] / 9.0),
            0.5 + 0.5 * np.cos(v[:, 1] / 7.0 + v[:, 2] / 11.0),
            np.clip((v[:, 2] + 18) / 36, 0, 1),
        ],
        1,
    ).astype(np.float32)
    mesh = Mesh(
        vertices=v,
        faces=np.asarray(tm.faces, np.int64),
        normals=np.asarray(tm.vertex_normals, np.float32),
        colors=c,
        name="block",
    )
    save_ply(mesh, d / "obj_000001.ply")
    save_models_info(d / "models_info.json", {1: compute_model_info(mesh)})
    return d


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory):
    from scflow.synth import synthesize

    root = tmp_path_factory.mktemp("train_data")
    models = _make_models(root / "src_models")
    kw = dict(objects_per_image=(1, 2), width=320, height=240, progress=False)
    synthesize(models, root / "ds", "train", n_images=32, seed=0, **kw)
    synthesize(models, root / "ds", "test", n_images=12, seed=123, **kw)
    return root / "ds"


def _pipeline(root, split="train", seed=0, augment=True, cache_mb=0.0):
    from scflow.config import get_preset
    from scflow.data import CropDataset, build_index, build_objects, open_sources

    mcfg, tc = get_preset("tiny")
    dss, srcs = open_sources([root], split)
    objs, meshes = build_objects(dss, None, tc.n_points)
    idx = build_index(srcs, objs.obj_ids)
    return (
        CropDataset(srcs, idx, objs, mcfg.crop_size, tc, seed, augment=augment, cache_mb=cache_mb),
        objs,
        meshes,
        mcfg,
        tc,
    )


# ------------------------------------------------------------------------------------------ data
def test_warp_crop_matches_crop_images():
    from scflow.crop import crop_images
    from scflow.data import warp_crop

    rng = np.random.default_rng(0)
    img = (rng.random((60, 80, 3)) * 255).astype(np.uint8)
    img = np.ascontiguousarray(np.repeat(np.repeat(img, 2, 0), 2, 1))  # smooth-ish at 120x160
    M = np.array([[0.6, 0.0, -20.0], [0.0, 0.6, -10.0], [0, 0, 1]])
    ours = warp_crop(img, M, 48).astype(np.float32) / 255
    ref = crop_images(torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255, torch.tensor(M[None]).float(), 48)
    ref = ref[0].permute(1, 2, 0).numpy()
    assert np.abs(ours - ref).max() < 2.5 / 255  # OpenCV's fixed-point bilinear weights: <= ~1/32 px
    mask = rng.random((120, 160)) > 0.5
    m_ours = warp_crop(mask, M, 48, nearest=True)
    m_ref = crop_images(torch.from_numpy(mask)[None], torch.tensor(M[None]).float(), 48, mode="nearest")[0].numpy()
    assert (m_ours == m_ref).mean() > 0.99


def test_samples_are_a_pure_function_of_seed_and_index(dataset_root):
    from scflow.data import make_loader

    ds, objs, *_ = _pipeline(dataset_root)
    a, b, c = ds[7], ds[7], ds[8]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not torch.equal(a["real"], c["real"])
    ds2, *_ = _pipeline(dataset_root, seed=1)
    assert not torch.equal(ds2[7]["T0"], a["T0"])
    # The same batches whatever the worker count (seeded per sample index, not per worker).
    b0 = next(iter(make_loader(ds, 4, start_step=3, end_step=4, workers=0)))
    b2 = next(iter(make_loader(ds, 4, start_step=3, end_step=4, workers=2)))
    assert b0["k"].tolist() == [12, 13, 14, 15]
    assert all(torch.equal(b0[k], b2[k]) for k in b0)
    # Ranks see distinct indices.
    r1 = next(iter(make_loader(ds, 4, start_step=3, end_step=4, rank=1, world_size=2)))
    assert r1["k"].tolist() == [28, 29, 30, 31]


def test_the_image_cache_changes_no_sample_and_keeps_to_its_budget(dataset_root):
    import dataclasses

    plain, *_ = _pipeline(dataset_root)
    cached, *_ = _pipeline(dataset_root, cache_mb=64)
    # Every sample swaps its background (the path that reads all masks of an image) or not, cold and warm.
    for ds in (plain, cached):
        ds.aug = dataclasses.replace(ds.aug, p_background=0.5)
    ks = list(range(40)) * 2  # the second pass is served from memory
    for k in ks:
        a, b = plain[k], cached[k]
        assert all(torch.equal(a[n], b[n]) for n in a), k
    c = cached.images
    n_img = len(
        {(int(s), int(sc), int(im)) for s, sc, im in zip(plain.index.source, plain.index.scene, plain.index.image)}
    )
    assert 0 < len(c._rgb) <= n_img and len(c._mask) > 0 and len(c._union) > 0
    assert c.used == sum(v.nbytes for v in c._rgb.values()) + sum(
        v[1].nbytes for t in (c._mask, c._union) for v in t.values()
    )
    # A mask costs 1 bit per pixel in memory.
    shape, bits = next(iter(c._mask.values()))
    assert bits.nbytes == -(-shape[0] * shape[1] // 8)
    # A budget smaller than one image keeps nothing and still returns the same samples.
    tiny, *_ = _pipeline(dataset_root, cache_mb=0.1)
    tiny.aug = plain.aug
    assert torch.equal(tiny[3]["real"], plain[3]["real"]) and len(tiny.images._rgb) == 0


def test_sample_geometry_is_consistent(dataset_root):
    """The crop intrinsics, GT pose and visible mask agree: rendering at T_gt with K_crop covers the crop's
    visible mask; the pseudo initial poses obey docs/method.md's bounds."""
    from torch.utils.data import default_collate

    from scflow.data import points_error, renderer_for
    from scflow.geometry import geodesic_angle

    ds, objs, meshes, mcfg, tc = _pipeline(dataset_root)
    b = default_collate([ds[k] for k in range(16)])
    r = renderer_for(objs, meshes, "torch")
    gt = r.render(b["obj_id"].tolist(), b["T_gt"], b["K"], (mcfg.crop_size,) * 2)
    vis = b["visib"]
    inside = (gt.mask & vis).sum() / vis.sum()
    assert float(inside) > 0.95
    ang = torch.rad2deg(geodesic_angle(b["T0"][:, :3, :3].double(), b["T_gt"][:, :3, :3].double()))
    dt = (b["T0"][:, :3, 3] - b["T_gt"][:, :3, 3]).norm(dim=-1)
    assert float(ang.max()) <= 45.0 + 1e-3 and float(dt.max()) <= 200.0 + 1e-3
    assert bool((points_error(b["T0"], b["T_gt"], b["points"]) <= b["diameter"] + 1e-3).all())
    assert float(ang.mean()) > 5.0 and float(dt.mean()) > 10.0  # the noise is really there
    # The rendered object at T0 lies inside the crop (the box is built from the pseudo initial pose).
    ren = r.render(b["obj_id"].tolist(), b["T0"], b["K"], (mcfg.crop_size,) * 2)
    assert bool((ren.mask.flatten(1).sum(1) > 0.1 * mcfg.crop_size**2).all())
    assert b["real"].shape == (16, 3, 64, 64) and 0.0 <= float(b["real"].min()) and float(b["real"].max()) <= 1.0
    # crop_px, the crop's side in image pixels: the object's projected extent in the original image (with the
    # image's own K) equals its extent in the crop scaled by crop_px / S.
    from scflow.data import sample_rngs
    from scflow.geometry import project, transform_points

    for j in range(4):
        i = int(sample_rngs(ds.seed, j)[0].integers(len(ds.index)))
        src = ds.sources[int(ds.index.source[i])]
        K = torch.as_tensor(np.asarray(src.split.camera(int(ds.index.scene[i]), int(ds.index.image[i]))[0]))
        P = transform_points(b["T0"][j : j + 1].double(), b["points"][j : j + 1].double())
        ext = lambda uv: float((uv.amax(-2) - uv.amin(-2)).amax())  # noqa: E731
        in_image = ext(project(P, K[None].double()))
        in_crop = ext(project(P, b["K"][j : j + 1].double()))
        assert in_crop * float(b["crop_px"][j]) / mcfg.crop_size == pytest.approx(in_image, rel=1e-3)
        assert 1.0 - 1e-3 <= float(b["crop_px"][j]) / in_image <= tc.crop_scale[1] + 1e-3


def test_shading_augmentation_closed_form_and_replay():
    """shade_lighting: zero log gains and gamma 1 are the identity, a constant gain scales (then clips), gamma
    is a power; and switching p_shading on does not change a sample's other augmentations (its draws come
    after theirs), so a sample that is not shaded is bit-identical to the run without shading."""
    from scflow.augment import AugmentParams, augment_crop, shade_lighting

    rng = np.random.default_rng(3)
    img = rng.random((32, 32, 3), dtype=np.float32) * 0.5
    assert np.allclose(shade_lighting(img, np.zeros(9), 1.0), img, atol=1e-6)
    assert np.allclose(shade_lighting(img, np.full(9, np.log(1.5)), 1.0), img * 1.5, atol=1e-5)
    assert np.allclose(shade_lighting(img, np.zeros(9), 2.0), img**2, atol=1e-6)
    left_lit = shade_lighting(np.full((32, 32, 3), 0.5, np.float32), np.log([2, 1, 0.5] * 3), 1.0)
    assert left_lit[:, 0].mean() > 0.9 and left_lit[:, -1].mean() < 0.3  # a light from the left
    off, never, always = AugmentParams(), AugmentParams(p_shading=1e-12), AugmentParams(p_shading=1.0)
    for seed in range(5):
        a = augment_crop(img, np.random.default_rng(seed), off)
        assert np.array_equal(a, augment_crop(img, np.random.default_rng(seed), never))
        assert not np.array_equal(a, augment_crop(img, np.random.default_rng(seed), always))


def test_augmentation_is_seeded_and_bounded():
    from scflow.augment import AugmentParams, augment_crop, hsv_jitter

    img = np.random.default_rng(0).random((32, 32, 3)).astype(np.float32)
    assert np.abs(hsv_jitter(img, 0.0, 0.0, 0.0) - img).max() < 1e-5  # identity jitter is the identity
    p = AugmentParams(p_background=1.0)
    fg = np.zeros((32, 32), bool)
    fg[8:24, 8:24] = True
    a = augment_crop(img, np.random.default_rng(5), p, foreground=fg)
    b = augment_crop(img, np.random.default_rng(5), p, foreground=lambda: fg)
    assert np.array_equal(a, b) and a.dtype == np.float32 and a.min() >= 0 and a.max() <= 1
    # Object pixels keep their content up to jitter/noise; background pixels were replaced.
    none = AugmentParams(p_background=1.0, hsv_jitter=(0, 0, 0), noise_std=0.0, p_blur=0.0)
    c = augment_crop(img, np.random.default_rng(5), none, foreground=fg)
    assert np.abs(c[fg] - img[fg]).max() < 1e-5 and np.abs(c[~fg] - img[~fg]).mean() > 0.05


# ------------------------------------------------------------------------------------------ loop
def _opts(root, out, **kw):
    from scflow.train import TrainOptions

    base = dict(
        data=[str(root)],
        out=str(out),
        config="tiny",
        steps=6,
        batch_size=2,
        log_every=1,
        progress=False,
        renderer="torch",
        checkpoint_every=100,
    )
    base.update(kw)
    return TrainOptions(**base)


def test_resume_gives_the_uninterrupted_weights(dataset_root, tmp_path, one_thread, weights_file):
    from safetensors.torch import load_file

    from scflow.train import train

    train(_opts(dataset_root, tmp_path / "a"))
    r1 = train(_opts(dataset_root, tmp_path / "b", stop_after=3))
    assert r1.step == 3 and json.loads((tmp_path / "b" / "last.json").read_text())["step"] == 3
    with pytest.raises(InputError, match="already holds a checkpoint"):
        train(_opts(dataset_root, tmp_path / "b"))
    with pytest.raises(InputError, match="steps=6"):
        train(_opts(dataset_root, tmp_path / "b", resume=True, steps=9))
    r2 = train(_opts(dataset_root, tmp_path / "b", resume=True))
    assert r2.step == 6
    wa, wb = load_file(weights_file(tmp_path / "a" / "last")), load_file(weights_file(tmp_path / "b" / "last"))
    assert wa.keys() == wb.keys()
    diff = max(float((wa[k].double() - wb[k].double()).abs().max()) for k in wa)
    assert diff <= 1e-6
    # A fresh run differs, so the comparison above has teeth (training really changes the weights).
    w0 = train(_opts(dataset_root, tmp_path / "c", stop_after=1))
    wc = load_file(weights_file(tmp_path / "c" / "last"))
    assert max(float((wa[k].double() - wc[k].double()).abs().max()) for k in wa) > 1e-4 and w0.step == 1
    # metrics.csv of the resumed run reads as one run: steps 1..6, once each.
    rows = list(csv.DictReader(open(tmp_path / "b" / "metrics.csv")))
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4, 5, 6]
    ra = list(csv.DictReader(open(tmp_path / "a" / "metrics.csv")))
    assert [float(r["loss"]) for r in rows] == pytest.approx([float(r["loss"]) for r in ra], rel=1e-5)
    for col in ("lr", "add_mm", "add0_mm", "steps_per_s", "pose", "flow", "mask"):
        assert col in rows[0] and math.isfinite(float(rows[0][col]))
    # lr follows OneCycle: warm-up to the peak 4e-4, then down.
    lrs = [float(r["lr"]) for r in ra]
    assert max(lrs) == pytest.approx(4e-4, rel=1e-3) and lrs[-1] < max(lrs) and lrs[0] < max(lrs)


def test_nan_loss_stops_and_keeps_last_good_checkpoint(dataset_root, tmp_path, monkeypatch, one_thread):
    import scflow.train as T

    real = T.compute_loss
    calls = {"n": 0}

    def poisoned(out, b, depth0, tc, **kw):
        loss, parts = real(out, b, depth0, tc, **kw)
        calls["n"] += 1
        return (loss * float("nan"), parts) if calls["n"] == 3 else (loss, parts)

    monkeypatch.setattr(T, "compute_loss", poisoned)
    with pytest.raises(T.TrainingError, match=r"step 2: loss is nan.*step 2\)") as e:
        T.train(_opts(dataset_root, tmp_path / "n", checkpoint_every=2))
    assert "\n" not in str(e.value)
    doc = json.loads((tmp_path / "n" / "last.json").read_text())
    assert doc["step"] == 2
    from scflow.checkpoint import load_checkpoint

    model, _, meta = load_checkpoint(tmp_path / "n" / "last", "cpu")
    assert all(torch.isfinite(p).all() for p in model.parameters()) and meta.step == 2


def test_cli_train_writes_checkpoint_for_refine(dataset_root, tmp_path, one_thread, capsys):
    from scflow.checkpoint import load_model_for_inference
    from scflow.cli import main

    rc = main(
        [
            "train",
            "--data",
            str(dataset_root),
            "--config",
            "tiny",
            "--out",
            str(tmp_path / "run"),
            "--steps",
            "2",
            "--batch-size",
            "2",
            "--renderer",
            "torch",
            "--no-progress",
            "--seed",
            "3",
        ]
    )
    assert rc == 0 and "trained to step 2" in capsys.readouterr().out
    model, cfg, meta = load_model_for_inference(tmp_path / "run", "cpu")
    assert meta.object_ids == [1] and meta.step == 2 and not meta.symmetric[0]
    assert meta.diameters[0] == pytest.approx(float(np.linalg.norm([90, 60, 36])), rel=1e-3)
    assert meta.train_config["seed"] == 3 and cfg.object_ids == (1,)
    rc = main(["train", "--data", str(tmp_path / "missing"), "--config", "tiny", "--out", str(tmp_path / "r2")])
    assert rc == 2 and "missing" in capsys.readouterr().err


def test_overrides_reach_the_checkpoint_and_resume_refuses_other_ones(dataset_root, tmp_path, one_thread, capsys):
    from scflow.checkpoint import load_checkpoint
    from scflow.cli import main
    from scflow.train import train

    rc = main(
        [
            "train",
            "--data",
            str(dataset_root),
            "--config",
            "tiny",
            "--out",
            str(tmp_path / "cli"),
            "--steps",
            "2",
            "--batch-size",
            "2",
            "--renderer",
            "torch",
            "--no-progress",
            "--lr",
            "1e-3",
            "--lookup",
            "free",
            "--pose",
            "pnp",
            "--novel-objects",
        ]
    )
    assert rc == 0, capsys.readouterr().err
    _, cfg, meta = load_checkpoint(tmp_path / "cli" / "last", "cpu")
    assert (cfg.lookup, cfg.pose, meta.train_config["lr"], meta.novel_objects) == ("free", "pnp", 1e-3, True)
    # PnP variants train on flow (+ mask) only; shape + PnP runs PnP in the loop, so its ADD is logged.
    rows = list(csv.DictReader(open(tmp_path / "cli" / "metrics.csv")))
    assert float(rows[-1]["pose"]) == 0.0 and math.isnan(float(rows[-1]["add_mm"]))
    kw = dict(steps=4, stop_after=2, overrides={"lr": 1e-3}, model_overrides={"lookup": "shape", "pose": "pnp"})
    train(_opts(dataset_root, tmp_path / "r", **kw))
    rows = list(csv.DictReader(open(tmp_path / "r" / "metrics.csv")))
    assert float(rows[-1]["pose"]) == 0.0 and math.isfinite(float(rows[-1]["add_mm"]))
    for bad, needle in (
        ({"model_overrides": {"lookup": "free"}}, r"--lookup: .*lookup='shape', got 'free'"),
        ({"model_overrides": {"pose": "regressor"}}, r"--pose: .*pose='pnp'"),
        ({"overrides": {"lr": 2e-3}}, r"--lr: .*lr=0.001, got 0.002"),
        ({"config": "cpu"}, r"--config: .*'tiny' preset"),
    ):
        with pytest.raises(InputError, match=needle):
            train(_opts(dataset_root, tmp_path / "r", **{**kw, "resume": True, "stop_after": None, **bad}))
    assert json.loads((tmp_path / "r" / "last.json").read_text())["step"] == 2  # refused runs changed nothing
    # Resuming without repeating the overrides continues with the checkpoint's configuration.
    res = train(_opts(dataset_root, tmp_path / "r", steps=4, resume=True))
    _, cfg, meta = load_checkpoint(tmp_path / "r" / "last", "cpu")
    assert res.step == 4 and (cfg.lookup, cfg.pose, meta.train_config["lr"]) == ("shape", "pnp", 1e-3)


@pytest.mark.slow
def test_training_reduces_pose_error_on_heldout_crops(dataset_root, tmp_path, one_thread):
    """Tiny preset, a few hundred steps on one object: on held-out crops (another split, other seeds, no
    augmentation) the final-iteration flow error drops clearly and the pose error drops below the initial.

    Measured (2 shared cores, 500 steps, ~60-100 s): flow EPE ~-35%, ADD only ~-5%: the pose regressor
    starts to follow the flow after several hundred steps (see the report); the flow is what a few hundred
    steps can show. Flow-heavy weights (w_flow 1, no mask term) and lr 2e-3 make the short run informative.
    """
    from scflow.checkpoint import load_checkpoint
    from scflow.data import heldout_batches, renderer_for
    from scflow.model.scflow import SCFlow
    from scflow.train import evaluate, train

    ds, objs, meshes, mcfg, tc = _pipeline(dataset_root, "test", seed=999, augment=False)
    batches = heldout_batches(ds, 32, 8)
    rend = renderer_for(objs, meshes, "torch")
    res = train(
        _opts(
            dataset_root,
            tmp_path / "L",
            steps=500,
            batch_size=4,
            log_every=50,
            overrides={"lr": 2e-3, "w_flow": 1.0, "w_mask": 0.0},
        )
    )
    model, cfg, _ = load_checkpoint(tmp_path / "L" / "last", "cpu")
    after = evaluate(model, batches, rend, objs, cfg, "cpu")
    torch.manual_seed(0)
    before = evaluate(SCFlow(cfg), batches, rend, objs, cfg, "cpu")
    print(
        f"held-out: ADD init {after['add0_mm']:.1f} mm, untrained {before['add_mm']:.1f}, trained "
        f"{after['add_mm']:.1f}; EPE zero-flow {after['epe0_px']:.2f} px, untrained {before['epe_px']:.2f}, "
        f"trained {after['epe_px']:.2f} ({res.seconds:.0f} s)"
    )
    assert after["add0_mm"] == pytest.approx(before["add0_mm"])
    assert after["epe_px"] < 0.8 * min(after["epe0_px"], before["epe_px"])
    assert after["add_mm"] < after["add0_mm"]


TINY_PRETRAINED = Path(__file__).resolve().parent / "assets" / "tiny_pretrained"
FINETUNE_STEPS = 300
FINETUNE_SET = {"lr": 1e-3, "w_flow": 1.0, "w_mask": 0.0}  # flow-heavy, as for the from-scratch test above


@pytest.mark.slow
def test_finetuning_a_pretrained_tiny_refiner_reduces_pose_error(dataset_root, tmp_path, one_thread):
    """The paper's regressor needs ~10^4-10^5 crops before it corrects poses (README), more than a test can
    train. The authors start from RAFT weights; we start from our own: tests/assets/tiny_pretrained, the
    tiny preset trained by `scflow train` on synthetic data of the *demo* objects (tests/assets/README.md).
    A few hundred fine-tuning steps on the one-object block split (an object it never saw) must bring
    the held-out pose error clearly below the initial one, and below the pretrained network's own."""
    from scflow.checkpoint import load_checkpoint
    from scflow.data import heldout_batches, renderer_for
    from scflow.train import evaluate, train

    ds, objs, meshes, mcfg, tc = _pipeline(dataset_root, "test", seed=999, augment=False)
    batches = heldout_batches(ds, 32, 8)
    rend = renderer_for(objs, meshes, "torch")
    pre, pcfg, _ = load_checkpoint(TINY_PRETRAINED, "cpu")
    before = evaluate(pre, batches, rend, objs, pcfg, "cpu")
    res = train(
        _opts(
            dataset_root,
            tmp_path / "F",
            steps=FINETUNE_STEPS,
            batch_size=4,
            log_every=50,
            init_from=str(TINY_PRETRAINED),
            overrides=dict(FINETUNE_SET),
        )
    )
    model, cfg, _ = load_checkpoint(tmp_path / "F" / "last", "cpu")
    after = evaluate(model, batches, rend, objs, cfg, "cpu")
    print(
        f"held-out: ADD init {after['add0_mm']:.1f} mm, pretrained {before['add_mm']:.1f}, fine-tuned "
        f"{after['add_mm']:.1f}; EPE {before['epe_px']:.2f} -> {after['epe_px']:.2f} px ({res.seconds:.0f} s)"
    )
    assert after["add_mm"] < 0.9 * after["add0_mm"]
    assert after["add_mm"] < before["add_mm"]


def test_init_from_another_variant_copies_the_shared_weights(dataset_root, tmp_path, one_thread):
    """--init-from across ablation variants (the paper-claims runs start every variant from one flow
    checkpoint): the trunk is copied, a pose head missing on one side is skipped, another architecture is
    refused with a one-line CheckpointError."""
    from scflow.checkpoint import load_checkpoint
    from scflow.config import get_preset
    from scflow.errors import CheckpointError
    from scflow.model.scflow import SCFlow
    from scflow.train import init_weights_from, train

    train(_opts(dataset_root, tmp_path / "src", steps=2))
    src, cfg, _ = load_checkpoint(tmp_path / "src" / "last", "cpu")
    pnp_cfg = dataclasses.replace(cfg, pose="pnp", lookup="free", iters=5)
    pnp = SCFlow(pnp_cfg)
    init_weights_from(pnp, str(tmp_path / "src" / "last"), pnp_cfg)
    for k, v in pnp.state_dict().items():
        assert torch.equal(v, src.state_dict()[k]), k
    # a regressor starting from a PnP checkpoint keeps its identity-initialised pose head
    train(_opts(dataset_root, tmp_path / "pnp", steps=2, model_overrides={"pose": "pnp"}))
    torch.manual_seed(5)
    reg = SCFlow(cfg)
    head0 = {k: v.clone() for k, v in reg.pose_head.state_dict().items()}
    init_weights_from(reg, str(tmp_path / "pnp" / "last"), cfg)
    p_src, _, _ = load_checkpoint(tmp_path / "pnp" / "last", "cpu")
    assert torch.equal(reg.fnet.state_dict()["stem.0.weight"], p_src.fnet.state_dict()["stem.0.weight"])
    assert all(torch.equal(v, head0[k]) for k, v in reg.pose_head.state_dict().items())
    wide = dataclasses.replace(get_preset("tiny")[0], feat_dim=40, object_ids=cfg.object_ids)
    with pytest.raises(CheckpointError, match="feat_dim"):
        init_weights_from(SCFlow(wide), str(tmp_path / "src" / "last"), wide)


def test_init_from_another_crop_size_keeps_what_the_pose_head_computes(one_thread):
    """--init-from a 64 px checkpoint into a 128 px model: every convolution is copied as is; the pose head's
    first FC layer (over the trunk's flattened 1x1 map, now 2x2) is spread over the new cells, so on a map
    that repeats each old cell it computes the old output exactly (a closed form, not a tolerance)."""
    from scflow.checkpoint import load_checkpoint
    from scflow.model.scflow import SCFlow
    from scflow.init_from import _resize_flat_fc, init_weights_from

    src, cfg, _ = load_checkpoint(TINY_PRETRAINED, "cpu")
    big_cfg = dataclasses.replace(cfg, crop_size=128)
    big = SCFlow(big_cfg)
    init_weights_from(big, str(TINY_PRETRAINED), big_cfg)
    for k, v in big.state_dict().items():
        if not k.endswith("fc.0.weight"):
            assert torch.equal(v, src.state_dict()[k]), k
    old = src.pose_head.trunk.fc[0]
    new = big.pose_head.trunk.fc[0]
    C = cfg.pose_conv_dim
    assert new.weight.shape == (old.weight.shape[0], C * 4)
    x_old = torch.randn(3, C, 1, 1)
    y_old = old(x_old.flatten(1))
    y_new = new(x_old.expand(3, C, 2, 2).flatten(1))
    assert torch.allclose(y_new, y_old, atol=1e-5)
    # 2x2 -> 3x3 (a 96 px crop's 12x12 map gives 2x2, 20x20 gives 3x3): cells inherit unevenly, sums still hold.
    w = torch.randn(5, 2 * 4)
    w3 = _resize_flat_fc(w, torch.Size((5, 2 * 9)), 2)
    x = torch.randn(4, 2, 2, 2)
    x3 = torch.nn.functional.interpolate(x, size=(3, 3), mode="nearest")
    assert torch.allclose(x3.flatten(1) @ w3.T, x.flatten(1) @ w.T, atol=1e-5)
    # and back down (a user fine-tuning a 192 px checkpoint at 64 or 128 px): 3x3 -> 2x2 and 2x2 -> 1x1 give the
    # old output on the old-size map that repeats each new cell
    for s_old, s_new in ((3, 2), (2, 1), (3, 1)):
        w = torch.randn(5, 2 * s_old * s_old)
        w_small = _resize_flat_fc(w, torch.Size((5, 2 * s_new * s_new)), 2)
        x_small = torch.randn(4, 2, s_new, s_new)
        x_big = torch.nn.functional.interpolate(x_small, size=(s_old, s_old), mode="nearest")
        assert torch.allclose(x_small.flatten(1) @ w_small.T, x_big.flatten(1) @ w.T, atol=1e-5), (s_old, s_new)
    # and the model runs at its own crop size
    B, S = 2, 128
    out = big(
        torch.rand(B, 3, S, S),
        torch.rand(B, 3, S, S),
        torch.full((B, S, S), 500.0),
        torch.tensor([[200.0, 0, 64], [0, 200.0, 64], [0, 0, 1]]).expand(B, 3, 3),
        torch.eye(4)
        .expand(B, 4, 4)
        .clone()
        .index_put_((torch.arange(B), torch.tensor([2, 2]), torch.tensor([3, 3])), torch.tensor([500.0, 500.0])),
        torch.zeros(B, dtype=torch.long),
    )
    assert out["poses"][-1].shape == (B, 4, 4) and torch.isfinite(out["poses"][-1]).all()


def test_init_from_a_wider_pose_head_starts_at_the_old_update_and_refuses_to_narrow(one_thread):
    """--init-from into a model whose pose head has more conv channels and FC units: the old weights fill the
    leading channels/units and new units start cut off from the old ones, so the wider head outputs exactly
    the old pose update (equal, not close), while its new units have weights to learn; narrowing is refused."""
    from scflow.checkpoint import load_checkpoint
    from scflow.errors import CheckpointError
    from scflow.init_from import init_weights_from
    from scflow.model.scflow import SCFlow

    src, cfg, _ = load_checkpoint(TINY_PRETRAINED, "cpu")
    wide_cfg = dataclasses.replace(cfg, pose_conv_dim=4 * cfg.pose_conv_dim, pose_fc_dims=(64, 48))
    wide = SCFlow(wide_cfg)
    init_weights_from(wide, str(TINY_PRETRAINED), wide_cfg)
    for k, v in wide.state_dict().items():  # everything but the head is copied as is
        if not k.startswith("pose_head."):
            assert torch.equal(v, src.state_dict()[k]), k
    n = cfg.crop_size // 8
    g = torch.Generator().manual_seed(0)
    h = torch.randn(4, cfg.hidden_dim, n, n, generator=g)
    flow = torch.randn(4, 2, n, n, generator=g)
    mask = torch.rand(4, 1, n, n, generator=g)
    idx = torch.zeros(4, dtype=torch.long)
    with torch.no_grad():
        r0, t0 = src.pose_head(h, flow, mask, idx)
        r1, t1 = wide.pose_head(h, flow, mask, idx)
    assert torch.equal(r1, r0) and torch.equal(t1, t0)
    assert (
        wide.pose_head.rot_out.weight.shape[1] == 48
        and wide.pose_head.trunk.convs[0].out_channels == 4 * cfg.pose_conv_dim
    )
    # the new units are alive: their first-layer weights are not zero
    assert wide.pose_head.trunk.convs[0].weight[cfg.pose_conv_dim :].abs().sum() > 0
    narrow_cfg = dataclasses.replace(cfg, pose_fc_dims=(8, 8))
    # the error says what to pass instead (the checkpoint's own value, as --model-set takes it)
    want = ",".join(str(x) for x in cfg.pose_fc_dims)
    with pytest.raises(CheckpointError, match=f"pose_fc_dims .*--model-set pose_fc_dims={want}\\)"):
        init_weights_from(SCFlow(narrow_cfg), str(TINY_PRETRAINED), narrow_cfg)


def test_init_from_a_wider_feature_encoder_keeps_its_features_and_the_context_encoder(one_thread):
    """--init-from into a model with wider feature-encoder stages (enc_widths) and the context encoder kept at
    the old widths (context_widths): the features are exactly the old ones (InstanceNorm is per channel and new
    channels feed old ones with zero weights), the new channels have weights to learn, and a context encoder
    that would change width (its GroupNorm groups would change) or a narrower encoder is refused."""
    from scflow.checkpoint import load_checkpoint
    from scflow.errors import CheckpointError
    from scflow.init_from import init_weights_from
    from scflow.model.scflow import SCFlow

    src, cfg, _ = load_checkpoint(TINY_PRETRAINED, "cpu")
    wide_w = tuple(2 * w for w in cfg.enc_widths)
    wide_cfg = dataclasses.replace(cfg, enc_widths=wide_w, context_widths=cfg.enc_widths)
    wide = SCFlow(wide_cfg)
    init_weights_from(wide, str(TINY_PRETRAINED), wide_cfg)
    img = torch.rand(3, 3, cfg.crop_size, cfg.crop_size, generator=torch.Generator().manual_seed(0))
    src.eval(), wide.eval()
    with torch.no_grad():
        assert torch.equal(wide.fnet(img), src.fnet(img)) and torch.equal(wide.cnet(img), src.cnet(img))
    assert wide.fnet.stem[0].out_channels == wide_w[0] and wide.cnet.stem[0].out_channels == cfg.enc_widths[0]
    assert wide.fnet.stem[0].weight[cfg.enc_widths[0] :].abs().sum() > 0  # the new channels are alive
    both_cfg = dataclasses.replace(cfg, enc_widths=wide_w)  # the context encoder would widen too
    with pytest.raises(CheckpointError, match="context_widths"):
        init_weights_from(SCFlow(both_cfg), str(TINY_PRETRAINED), both_cfg)
    narrow_cfg = dataclasses.replace(cfg, enc_widths=(4, 4, 4), context_widths=cfg.enc_widths)
    with pytest.raises(CheckpointError, match="enc_widths"):
        init_weights_from(SCFlow(narrow_cfg), str(TINY_PRETRAINED), narrow_cfg)


# ------------------------------------------------------------------------------------------ validation
def test_validation_in_the_loop_logs_both_protocols_keeps_best_and_survives_resume(dataset_root, tmp_path, one_thread):
    from scflow import checkpoint as ckpt
    from scflow.train import train
    from scflow.validate import HeldOut

    kw = dict(steps=8, val_data=str(dataset_root), val_split="test", val_every=3, val_n=6)
    train(_opts(dataset_root, tmp_path / "v", stop_after=4, **kw))
    train(_opts(dataset_root, tmp_path / "v", resume=True, **kw))
    rows = list(csv.DictReader(open(tmp_path / "v" / "val.csv")))
    assert [int(r["step"]) for r in rows] == [3, 6, 8]  # every 3 steps and at the end, once each
    for proto in ("detector", "paper"):
        for col in ("add01", "add01_0", "add_mm", "add_mm_0", "epe_px", "epe_px_0"):
            v = float(rows[0][f"{proto}_{col}"])
            assert math.isfinite(v) and v >= 0
        # the held-out set is fixed: the initial-pose metrics are the same at every validation
        assert len({r[f"{proto}_add_mm_0"] for r in rows}) == 1
    # the paper's noise is larger than the detector's on the same crops
    assert float(rows[0]["paper_add_mm_0"]) > float(rows[0]["detector_add_mm_0"])
    # training CPU time accumulates across the resume (validation excluded) and the crops seen are counted
    cpu = [float(r["cpu_s"]) for r in rows]
    assert cpu == sorted(cpu) and cpu[0] > 0 and float(rows[-1]["val_cpu_s"]) > 0
    assert [int(r["crops"]) for r in rows] == [6, 12, 16]
    # best = the best row by detector ADD(-S)-0.1d, ties broken by the lower mean ADD(-S) (first such row)
    best_row = max(rows, key=lambda r: (float(r["detector_add01"]), -float(r["detector_add_mm"])))
    _, doc = ckpt.read_checkpoint_json(tmp_path / "v" / "best")
    assert doc["step"] == int(best_row["step"])
    # and its weights reproduce the logged validation numbers
    net, mcfg, _ = ckpt.load_checkpoint(tmp_path / "v" / "best", "cpu")
    from scflow.data import build_objects, open_sources, renderer_for

    dss, _ = open_sources([dataset_root], "train")
    objects, meshes = build_objects(dss, None, n_points=200)
    from scflow.config import TrainConfig

    held = HeldOut(str(dataset_root), "test", objects, mcfg.crop_size, TrainConfig(n_points=200), n=6)
    res = held.evaluate(net, renderer_for(objects, meshes, "torch"), objects, mcfg, torch.device("cpu"))
    assert res["detector_add_mm"] == pytest.approx(float(best_row["detector_add_mm"]), rel=1e-4)
    last = json.loads((tmp_path / "v" / "last.json").read_text())
    assert last["extra"]["cpu_s"] >= cpu[-1] - 1e-6 and last["extra"]["elapsed_s"] > 0


def test_init_from_resolves_the_shipped_demo_name_like_refine(tmp_path, monkeypatch):
    # `--init-from demo` means what `--checkpoint demo` means for refine, from any working directory.
    from scflow.checkpoint import load_model_for_inference
    from scflow.config import get_preset
    from scflow.model.scflow import SCFlow
    from scflow.train import init_weights_from

    monkeypatch.chdir(tmp_path)
    demo, demo_cfg, _ = load_model_for_inference("demo")
    # the shipped one is the `cpu` preset at 192 px crops (the README's fine-tune command sets the same)
    assert (demo_cfg.name, demo_cfg.crop_size) == ("cpu", 192)
    mcfg, _ = get_preset("cpu", object_ids=(1,), crop_size=192)
    torch.manual_seed(0)
    model = SCFlow(mcfg)
    init_weights_from(model, "demo", mcfg)
    want = demo.state_dict()
    assert all(torch.equal(v, want[k]) for k, v in model.state_dict().items())


def _sigterm_swallowed_by_c():
    """What CPython raises when SIGTERM's handler fires inside Python code called back from C code that then
    ignores the error (seen once in test_interrupts): SystemError caused by the interrupt."""
    from scflow.runtime import Terminated

    try:
        raise Terminated
    except Terminated as term:
        raise SystemError("<built-in function str> returned a result with an exception set") from term


@pytest.mark.parametrize("how", ["ctrl-c", "sigterm-inside-c"])
def test_an_interrupted_cli_run_says_where_it_checkpointed_and_how_to_go_on(
    dataset_root, tmp_path, monkeypatch, capsys, one_thread, how
):
    import scflow.train as T
    from scflow.cli import main

    real, calls = T.compute_loss, []

    def loss_then_ctrl_c(*a, **k):
        calls.append(1)
        if len(calls) == 3:
            if how == "ctrl-c":
                raise KeyboardInterrupt
            _sigterm_swallowed_by_c()
        return real(*a, **k)

    monkeypatch.setattr(T, "compute_loss", loss_then_ctrl_c)
    out = tmp_path / "run"
    rc = main(
        [
            "train",
            "--data",
            str(dataset_root),
            "--config",
            "tiny",
            "--out",
            str(out),
            "--steps",
            "6",
            "--batch-size",
            "2",
            "--renderer",
            "torch",
            "--no-progress",
        ]
    )
    err = capsys.readouterr().err
    word = "interrupted" if how == "ctrl-c" else "terminated"
    assert rc == (130 if how == "ctrl-c" else 143), err
    assert f"{word}; checkpointed at step 2 ({out / 'last'}.json): rerun the same command with --resume" in err
    assert json.loads((out / "last.json").read_text())["step"] == 2

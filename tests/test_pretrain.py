"""Flow pretraining (scflow/flow_pairs.py, scflow/pretrain.py): exact synthetic flow, pure-function pairs, learning,
exact resume,
`scflow train --init-from` of the result, the CLI."""

from __future__ import annotations

import csv
import math

import cv2
import numpy as np
import pytest
import torch

from scflow.flow_pairs import PairDataset, PairParams, homography_flow, random_homography, sample_bilinear
from scflow.pretrain import PretrainOptions, pretrain


def _opts(out, **kw):
    base = dict(out=str(out), config="tiny", steps=4, batch_size=2, log_every=1, val_n=0, progress=False)
    base.update(kw)
    return PretrainOptions(**base)


# ------------------------------------------------------------------------------------------ pairs
def test_homography_flow_matches_the_closed_form():
    S = 32
    v, u = np.mgrid[0:S, 0:S].astype(np.float64)
    T = np.array([[1.0, 0.0, 3.25], [0.0, 1.0, -2.5], [0.0, 0.0, 1.0]])
    flow, ok = homography_flow(T, S)
    assert np.allclose(flow[0], 3.25) and np.allclose(flow[1], -2.5)
    assert np.array_equal(ok, (u + 3.25 <= S - 1) & (v - 2.5 >= 0))  # targets outside image 2 are not ok
    s, c = 1.1, (S - 1) / 2  # scale about the image centre: flow = (s - 1)(p - c)
    Hs = np.array([[s, 0.0, c * (1 - s)], [0.0, s, c * (1 - s)], [0.0, 0.0, 1.0]])
    flow, _ = homography_flow(Hs, S)
    assert np.allclose(flow[0], (s - 1) * (u - c), atol=1e-5) and np.allclose(flow[1], (s - 1) * (v - c), atol=1e-5)
    # random_homography keeps its centre's image at centre + shift, with no shift and no rotation: identity
    rng = np.random.default_rng(0)
    H0 = random_homography(rng, (10.0, 20.0), 0.0, (1.0, 1.0), 0.0, 0.0, S)
    assert np.allclose(H0, np.eye(3))


@pytest.mark.parametrize("objects", [False, True], ids=["procedural", "demo-objects"])
def test_pair_flow_is_exact_by_construction(objects):
    """Image 2 sampled (bilinear) at p + flow(p) reproduces image 1 on valid pixels, before the photometric
    jitter. Measured at S=64 over 12 pairs: mean |error| 0.7/255 (procedural layers) and 1.4/255 (rendered
    objects; their texture is sharper), 0.3/255 away from texture edges; a 1 px error in the flow gives
    4-6/255."""
    from scflow.assets import demo_models_dir

    ds = PairDataset(
        64, 0, PairParams(sprite_views=8), objects_dir=str(demo_models_dir()) if objects else None, renderer="torch"
    )
    err_all, err_far, err_shift, n_layers = [], [], [], []
    for k in range(12):
        p, _ = ds.pair(k)
        img1, v = p["img1"], p["valid"]
        assert 0.3 < v.mean() < 1.0  # moving layers hide and reveal pixels; targets leave the image
        edges = (np.abs(cv2.Sobel(img1, cv2.CV_32F, 1, 0)) + np.abs(cv2.Sobel(img1, cv2.CV_32F, 0, 1))).max(-1)
        err = np.abs(sample_bilinear(p["img2"], p["flow"]) - img1).mean(-1)
        err_all.append(err[v].mean())
        err_far.append(err[v & (edges < 0.25)].mean())
        shifted = p["flow"] + np.array([1.0, 0.0], np.float32)[:, None, None]
        err_shift.append(np.abs(sample_bilinear(p["img2"], shifted) - img1).mean(-1)[v].mean())
        n_layers.append(len(p["H"]) - 1)
        # the flow of each front layer is its homography's
        for layer, H in enumerate(p["H"]):
            sel = v & (p["labels"] == layer)
            assert np.allclose(p["flow"][:, sel], homography_flow(H, 64)[0][:, sel])
    assert max(n_layers) >= 2
    assert np.mean(err_all) < 2 / 255 and np.mean(err_far) < 1 / 255 and max(err_far) < 3 / 255
    assert np.mean(err_shift) > 2.5 * np.mean(err_all)


def test_pairs_are_a_pure_function_of_seed_and_index():
    a, b = PairDataset(64, 3), PairDataset(64, 3)
    x, y = a[5], b[5]
    for key in ("real", "render", "flow", "valid"):
        assert torch.equal(x[key], y[key]), key
    assert x["real"].shape == (3, 64, 64) and x["flow"].shape == (2, 64, 64) and x["valid"].dtype == torch.bool
    assert float(x["real"].min()) >= 0.0 and float(x["real"].max()) <= 1.0
    assert not torch.equal(a[6]["flow"], x["flow"])
    assert not torch.equal(PairDataset(64, 3, heldout=True)[5]["flow"], x["flow"])  # held-out: another stream
    assert not torch.equal(PairDataset(64, 4)[5]["flow"], x["flow"])


# ------------------------------------------------------------------------------------------ the loop
def test_a_100_step_tiny_run_beats_zero_flow_on_heldout_pairs(tmp_path, one_thread):
    """Losses finite; after 100 steps (batch 8, the tiny preset's pretraining lr 4e-3) the held-out EPE is
    below zero flow's. Measured (seeds 0, 1): 0.97x and 0.96x zero flow's EPE (~20-30 s on 2 shared cores)."""
    res = pretrain(_opts(tmp_path / "P", steps=100, batch_size=8, log_every=25, val_every=100, val_n=32))
    rows = list(csv.DictReader(open(tmp_path / "P" / "metrics.csv")))
    assert [int(r["step"]) for r in rows] == [25, 50, 75, 100]
    assert all(math.isfinite(float(r["loss"])) and float(r["cpu_s"]) > 0 and float(r["steps_per_s"]) > 0 for r in rows)
    assert rows[-1]["val_epe"] and not rows[0]["val_epe"]
    print(f"held-out EPE {res.val['epe_px']:.3f} px vs zero flow {res.val['epe0_px']:.3f} ({res.seconds:.0f} s)")
    assert res.val["epe_px"] < 0.99 * res.val["epe0_px"]


def test_resume_gives_the_uninterrupted_weights(tmp_path, one_thread, weights_file):
    from safetensors.torch import load_file

    pretrain(_opts(tmp_path / "A", steps=20))
    pretrain(_opts(tmp_path / "B", steps=20, stop_after=10))
    rows = list(csv.DictReader(open(tmp_path / "B" / "metrics.csv")))
    assert int(rows[-1]["step"]) == 10
    with pytest.raises(Exception, match="already holds a checkpoint"):
        pretrain(_opts(tmp_path / "B", steps=20))
    with pytest.raises(Exception, match="--lr: .*lr=0.004, got 0.001"):
        pretrain(_opts(tmp_path / "B", steps=20, lr=1e-3, resume=True))
    res = pretrain(_opts(tmp_path / "B", steps=None, batch_size=None, resume=True))  # the checkpoint's values
    assert res.step == 20
    wa, wb = load_file(weights_file(tmp_path / "A" / "last")), load_file(weights_file(tmp_path / "B" / "last"))
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    ra = list(csv.DictReader(open(tmp_path / "A" / "metrics.csv")))
    rb = list(csv.DictReader(open(tmp_path / "B" / "metrics.csv")))
    assert [r["step"] for r in rb] == [str(i) for i in range(1, 21)]
    assert [r["loss"] for r in ra] == [r["loss"] for r in rb]


def test_scflow_train_starts_from_the_pretrained_flow(tmp_path, one_thread):
    """`scflow train --init-from RUN/last` with the shape lookup and the pose regressor on the demo split:
    every trunk weight comes from the pretraining, the pose head keeps its identity initialisation, and
    training runs."""
    from scflow.assets import demo_dataset_dir
    from scflow.checkpoint import load_checkpoint
    from scflow.config import get_preset
    from scflow.model.scflow import SCFlow
    from scflow.train import TrainOptions, init_weights_from, train

    pretrain(_opts(tmp_path / "P", steps=2))
    src, pcfg, meta = load_checkpoint(tmp_path / "P" / "last", "cpu")
    assert (pcfg.lookup, pcfg.pose, meta.object_ids) == ("free", "pnp", []) and src.pose_head is None
    cfg = get_preset("tiny")[0]
    assert (cfg.lookup, cfg.pose) == ("shape", "regressor")
    torch.manual_seed(0)
    model = SCFlow(cfg)
    head0 = {k: v.clone() for k, v in model.pose_head.state_dict().items()}
    init_weights_from(model, str(tmp_path / "P" / "last"), cfg)
    for k, v in src.state_dict().items():
        assert torch.equal(model.state_dict()[k], v), k
    assert all(torch.equal(v, head0[k]) for k, v in model.pose_head.state_dict().items())
    res = train(
        TrainOptions(
            data=[str(demo_dataset_dir())],
            split="test",
            out=str(tmp_path / "T"),
            config="tiny",
            steps=2,
            batch_size=2,
            log_every=1,
            progress=False,
            renderer="torch",
            init_from=str(tmp_path / "P" / "last"),
        )
    )
    assert res.step == 2 and math.isfinite(res.last_loss)
    _, tcfg, _ = load_checkpoint(tmp_path / "T" / "last", "cpu")
    assert (tcfg.lookup, tcfg.pose) == ("shape", "regressor")


# ------------------------------------------------------------------------------------------ CLI
def test_cli_pretrain_flow_and_bad_input(tmp_path, capsys, one_thread):
    from scflow.cli import main

    run = str(tmp_path / "R")
    assert (
        main(
            [
                "pretrain-flow",
                "--config",
                "tiny",
                "--out",
                run,
                "--steps",
                "2",
                "--batch-size",
                "2",
                "--val-n",
                "4",
                "--no-progress",
            ]
        )
        == 0
    )
    assert "pretrained to step 2" in capsys.readouterr().out
    for argv, needle in (
        (["--steps", "0"], "--steps: must be >= 1"),
        (["--batch-size", "-1"], "--batch-size: must be >= 1"),
        (["--lr", "nan"], "--lr: must be a positive number"),
        (["--backgrounds", str(tmp_path / "none")], "folder does not exist"),
        (["--objects-from", str(tmp_path)], "no obj_XXXXXX.ply models"),
        (["--config", "huge"], "unknown preset 'huge'"),
        (["--device", "tpu"], "device: unknown device 'tpu'"),
    ):
        out = str(tmp_path / f"bad{len(needle)}")
        assert main(["pretrain-flow", "--out", out, "--steps", "2", "--no-progress", *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and needle in err, err
    assert main(["pretrain-flow", "--out", run, "--steps", "2", "--no-progress"]) == 2  # no --resume
    assert "already holds a checkpoint" in capsys.readouterr().err
    assert main(["pretrain-flow", "--out", run, "--config", "cpu", "--resume", "--no-progress"]) == 2
    assert "'tiny' preset" in capsys.readouterr().err

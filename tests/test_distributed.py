"""Multi-process runs: `torchrun -m scflow train` with gloo on CPU (rank 0 writes, distinct data per rank,
resume under DDP) and `scflow refine` sharding (--shard I/N, --merge, automatic shards under torchrun)."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from scflow.errors import InputError
from scflow.shard import ShardSpec, image_keys, merge_estimates, parse_shard, shard_path, shard_rows

H, W = 240, 320
K_IMG = np.array([[500.0, 0, 159.5], [0, 500.0, 119.5], [0, 0, 1]])


def _env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_PORT")}
    return {**env, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", **extra}


def torchrun(*args, env=None, timeout=300):
    """python -m torch.distributed.run --standalone --nproc_per_node 2 ARGS -> CompletedProcess."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", *map(str, args)]
    p = subprocess.run(cmd, capture_output=True, text=True, env=env or _env(), timeout=timeout)
    assert p.returncode == 0, f"torchrun failed ({p.returncode}):\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}"
    return p


def _temp_files(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if p.name.endswith(".tmp")]


# ------------------------------------------------------------------------------------------ DDP training
@pytest.fixture(scope="module")
def train_data(tmp_path_factory, block_models):
    from scflow.synth import synthesize

    out = tmp_path_factory.mktemp("ddp_data") / "ds"
    synthesize(
        block_models, out, "train", n_images=12, seed=0, objects_per_image=(1, 2), width=320, height=240, progress=False
    )
    return out


STOP_AFTER = """
import sys
from scflow.train import TrainOptions, train
data, out = sys.argv[1], sys.argv[2]
train(TrainOptions(data=[data], out=out, config="tiny", steps=4, batch_size=2, seed=1, renderer="torch",
                   progress=False, log_every=1, checkpoint_every=1, stop_after=2))
"""


def _train_args(data, out):
    return [
        "-m",
        "scflow",
        "train",
        "--data",
        data,
        "--config",
        "tiny",
        "--out",
        out,
        "--steps",
        4,
        "--batch-size",
        2,
        "--workers",
        0,
        "--seed",
        1,
        "--renderer",
        "torch",
        "--no-progress",
        "--log-every",
        1,
        "--checkpoint-every",
        1,
    ]


def test_torchrun_gloo_train_rank0_writes_ranks_see_distinct_data_resume(train_data, tmp_path, weights_file):
    from safetensors.torch import load_file

    logs = tmp_path / "samples"
    p = torchrun(*_train_args(train_data, tmp_path / "a"), env=_env(SCFLOW_LOG_SAMPLES=str(logs)))
    assert p.stdout.count("trained to step 4") == 1  # only rank 0 reports
    run = tmp_path / "a"
    doc = json.loads((run / "last.json").read_text())
    assert doc["step"] == 4 and doc["extra"]["world_size"] == 2
    # One metrics row per step: a second writer (rank 1) would duplicate or interleave rows.
    assert [int(r["step"]) for r in csv.DictReader(open(run / "metrics.csv"))] == [1, 2, 3, 4]
    assert _temp_files(run) == [] and not list(run.glob("step_*"))
    # Each rank drew its own sample indices: rank r at step s gets (s*world + r)*B + j.
    seen = {}
    for r in (0, 1):
        lines = [list(map(int, ln.split())) for ln in (logs / f"samples_rank{r}.txt").read_text().splitlines()]
        assert [ln[0] for ln in lines] == [0, 1, 2, 3]
        assert all(ln[1:] == [(ln[0] * 2 + r) * 2 + j for j in range(2)] for ln in lines)
        seen[r] = {k for ln in lines for k in ln[1:]}
    assert not seen[0] & seen[1] and len(seen[0] | seen[1]) == 16

    # Resume under DDP: 2 of 4 steps (checkpoint at step 2), then `--resume` -> the uninterrupted weights.
    script = tmp_path / "stop_after.py"
    script.write_text(STOP_AFTER)
    torchrun(script, train_data, tmp_path / "b")
    assert json.loads((tmp_path / "b" / "last.json").read_text())["step"] == 2
    p = torchrun(*_train_args(train_data, tmp_path / "b"), "--resume")
    assert p.stdout.count("trained to step 4") == 1
    wa, wb = load_file(weights_file(run / "last")), load_file(weights_file(tmp_path / "b" / "last"))
    diff = max(float((wa[k].double() - wb[k].double()).abs().max()) for k in wa)
    assert diff <= 1e-6
    assert [int(r["step"]) for r in csv.DictReader(open(tmp_path / "b" / "metrics.csv"))] == [1, 2, 3, 4]
    # ... and the two ranks really trained one model on both ranks' data: a 1-process run differs.
    from scflow.train import TrainOptions, train

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        train(
            TrainOptions(
                data=[str(train_data)],
                out=str(tmp_path / "c"),
                config="tiny",
                steps=4,
                batch_size=2,
                seed=1,
                renderer="torch",
                progress=False,
            )
        )
    finally:
        torch.set_num_threads(n)
    wc = load_file(weights_file(tmp_path / "c" / "last"))
    assert max(float((wa[k].double() - wc[k].double()).abs().max()) for k in wa) > 1e-5


# ------------------------------------------------------------------------------------------ refine shards
def _rows(keys_objs):
    from scflow.bop.results import PoseEstimate

    return [
        PoseEstimate(s, im, o, 0.5, np.eye(3), np.array([0.0, 0.0, 600.0 + i]), 0.1)
        for i, (s, im, o) in enumerate(keys_objs)
    ]


def test_parse_shard_and_partition():
    assert parse_shard("1/4") == ShardSpec(1, 4) and parse_shard(" 0 / 1 ") == ShardSpec(0, 1)
    for bad in ("4/4", "1/0", "-1/2", "a/b", "3"):
        with pytest.raises(InputError, match="--shard"):
            parse_shard(bad)
    assert parse_shard("auto", env={}) is None and parse_shard(None, env={"WORLD_SIZE": "1"}) is None
    assert parse_shard(None, env={"RANK": "2", "WORLD_SIZE": "3"}) == ShardSpec(2, 3, launched=True)
    assert shard_path("x/out.csv", ShardSpec(1, 3)) == Path("x/out.shard-1-of-3.csv")
    # Rows of 7 images (unsorted, an image's rows not adjacent) cut 3 ways: every row in exactly one shard,
    # every image whole, image number k (sorted keys) in shard k % 3.
    rng = np.random.default_rng(0)
    keys = [(s, im) for s in (1, 2) for im in (0, 3, 5, 9)][:7]
    est = _rows([(*keys[i], 1 + int(rng.integers(3))) for i in rng.permutation(np.repeat(np.arange(7), 3))])
    assert image_keys(est) == sorted(keys)
    parts = [shard_rows(est, ShardSpec(i, 3)) for i in range(3)]
    assert sorted(r for p in parts for r in p) == list(range(len(est)))
    for i, p in enumerate(parts):
        assert {(est[r].scene_id, est[r].im_id) for r in p} == set(sorted(keys)[i::3])
        assert p == sorted(p)
    # Merging restores the input order exactly; overlap and gaps are errors.
    shards = [(f"s{i}", [est[r] for r in p]) for i, p in enumerate(parts)]
    assert merge_estimates(shards[::-1], est) == est
    no_init = merge_estimates(shards)
    assert [(e.scene_id, e.im_id) for e in no_init] == sorted((e.scene_id, e.im_id) for e in est)
    with pytest.raises(InputError, match=r"s0.*also in s0b.*overlap|s0b.*also in s0"):
        merge_estimates([shards[0], ("s0b", shards[0][1][:1]), shards[1], shards[2]], est)
    with pytest.raises(InputError, match="in no shard"):
        merge_estimates(shards[:2], est)
    with pytest.raises(InputError, match="rows"):
        merge_estimates([(n, r[1:]) if n == "s1" else (n, r) for n, r in shards], est)


@pytest.fixture(scope="module")
def refine_setup(tmp_path_factory, block_models):
    import shutil

    from scflow.bop.images import write_rgb
    from scflow.bop.results import PoseEstimate, write_results_csv
    from scflow.bop.scene import save_scene_camera
    from scflow.checkpoint import save_checkpoint
    from scflow.config import get_preset
    from scflow.model.scflow import SCFlow

    root = tmp_path_factory.mktemp("shards")
    ds = root / "ds"
    shutil.copytree(block_models, ds / "models")
    rng = np.random.default_rng(1)
    rows = []
    for s in (1, 2):
        sdir = ds / "test" / f"{s:06d}"
        save_scene_camera(sdir / "scene_camera.json", {i: {"cam_K": K_IMG, "depth_scale": 1.0} for i in range(3)})
        for i in range(3):
            write_rgb(sdir / "rgb" / f"{i:06d}.png", rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
            for j in range(1 + (i + s) % 2):
                rows.append(
                    PoseEstimate(s, i, 1, 0.3 + 0.1 * j, np.eye(3), np.array([-40.0 + 50 * j, 5.0 * i, 650.0]), 1.0)
                )
    rows = rows[::-1]  # not sorted by image: merge must restore this order
    behind = PoseEstimate(2, 2, 1, 0.2, np.eye(3), np.array([0.0, 0.0, -400.0]), 1.0)
    rows.append(behind)  # row 10: passed through, in shard 1 (image number 5), as that shard's row 4
    write_results_csv(root / "init.csv", rows)
    torch.manual_seed(0)
    cfg, _ = get_preset("tiny", object_ids=(1,))
    model = SCFlow(cfg)
    with torch.no_grad():  # move poses, so that a mix-up of rows would show
        for prm in model.pose_head.parameters():
            prm.add_(0.02 * torch.randn_like(prm))
    ck = save_checkpoint(root / "tiny", model, cfg, {"object_ids": [1], "diameters": [110.0], "symmetric": [False]})
    return ds, root / "init.csv", ck


def _refine(*argv):
    from scflow.cli import main

    return main(["refine", *map(str, argv)])


def _same_rows(a, b, atol=1e-4):
    assert [(e.scene_id, e.im_id, e.obj_id, e.score) for e in a] == [
        (e.scene_id, e.im_id, e.obj_id, e.score) for e in b
    ]
    for x, y in zip(a, b):
        assert np.allclose(x.R, y.R, atol=atol) and np.allclose(x.t, y.t, atol=atol * 1000)


def test_refine_shards_merge_to_the_unsharded_result(refine_setup, tmp_path, capsys):
    from scflow.bop.results import read_results_csv

    ds, init, ck = refine_setup
    common = ["--init", init, "--checkpoint", ck, "--device", "cpu", "--iters", 2, "--no-progress"]
    assert _refine(ds, *common, "--out", tmp_path / "full.csv") == 0
    capsys.readouterr()
    for i in range(2):
        assert _refine(ds, *common, "--shard", f"{i}/2", "--out", tmp_path / f"s{i}.csv") == 0
        warn = [ln for ln in capsys.readouterr().err.splitlines() if "passed through unchanged:" in ln]
        assert len(warn) == i and all(f"{init}: row 10 (scene 2, image 2" in ln for ln in warn)  # input's row
    full, init_rows = read_results_csv(tmp_path / "full.csv"), read_results_csv(init)
    s0, s1 = read_results_csv(tmp_path / "s0.csv"), read_results_csv(tmp_path / "s1.csv")
    assert len(s0) + len(s1) == len(full) and s0 and s1
    assert not {(e.scene_id, e.im_id) for e in s0} & {(e.scene_id, e.im_id) for e in s1}
    assert not np.allclose(full[0].t, init_rows[0].t)  # the network moved the poses
    capsys.readouterr()
    assert (
        _refine("--merge", tmp_path / "s1.csv", tmp_path / "s0.csv", "--init", init, "--out", tmp_path / "m.csv") == 0
    )
    assert "merged 10 rows" in capsys.readouterr().err
    _same_rows(read_results_csv(tmp_path / "m.csv"), full)
    # The same shard twice: exit 2, one line naming both files.
    assert _refine("--merge", tmp_path / "s0.csv", tmp_path / "s0.csv", "--out", tmp_path / "bad.csv") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "overlap" in err[0] and err[0].count("s0.csv") == 2
    assert not (tmp_path / "bad.csv").exists()
    assert _refine("--merge", tmp_path / "s0.csv", "--init", init, "--out", tmp_path / "bad.csv") == 2
    assert "in no shard" in capsys.readouterr().err and not (tmp_path / "bad.csv").exists()


def test_torchrun_refine_shards_automatically(refine_setup, tmp_path):
    from scflow.bop.results import read_results_csv

    ds, init, ck = refine_setup
    common = ["--init", init, "--checkpoint", ck, "--device", "cpu", "--iters", 2, "--no-progress"]
    out = tmp_path / "out" / "refined.csv"
    p = torchrun("-m", "scflow", "refine", ds, *common, "--out", out)
    assert "(shard 0/2)" in p.stderr and "(shard 1/2)" in p.stderr and p.stderr.count("merged 10 rows") == 1
    assert sorted(x.name for x in out.parent.iterdir()) == ["refined.csv"]  # shard files removed after merging
    assert _refine(ds, *common, "--out", tmp_path / "full.csv") == 0
    _same_rows(read_results_csv(out), read_results_csv(tmp_path / "full.csv"))

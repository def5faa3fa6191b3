"""Interrupted CLI runs (real subprocesses, real signals) leave nothing half-written and resume exactly.

- refine + SIGINT/SIGTERM mid-way: the previous OUT.csv is intact and no temp file is left;
- synth + SIGINT/SIGTERM mid-way: finished images are intact, nothing temporary is left, and re-running
  resumes to the same bytes as one uninterrupted run;
- train + SIGKILL at a random step (checkpoint every step), then --resume: the same final weights (CPU,
  fixed seed, within 1e-6) as an uninterrupted run.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

H, W = 240, 320
K_IMG = np.array([[500.0, 0, 159.5], [0, 500.0, 119.5], [0, 0, 1]])


# ------------------------------------------------------------------------------------------ helpers
def _env() -> dict:
    # One thread per process: the same arithmetic as the in-process runs and no oversubscription on 2 cores.
    return {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}


class Proc:
    """`python -m scflow ARGS` with stderr collected by a thread (tqdm writes progress there)."""

    def __init__(self, *args, new_session: bool = False):
        self.p = subprocess.Popen(
            [sys.executable, "-m", "scflow", *map(str, args)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            env=_env(),
            start_new_session=new_session,
            # A test run started in the background of a non-interactive shell (`make test &`) inherits SIGINT
            # ignored; the process under test must see Ctrl-C as a user's terminal delivers it.
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
        )
        self.err = b""
        self._t = threading.Thread(target=self._pump, daemon=True)
        self._t.start()

    def _pump(self) -> None:
        while chunk := self.p.stderr.read1(4096):
            self.err += chunk

    def wait_for(self, cond, timeout=120.0, what="condition"):
        t0 = time.monotonic()
        while not cond():
            if self.p.poll() is not None:
                pytest.fail(f"process ended (rc {self.p.returncode}) before {what}: {self.stderr()[-2000:]}")
            if time.monotonic() - t0 > timeout:
                self.p.kill()
                pytest.fail(f"timeout waiting for {what}: {self.stderr()[-2000:]}")
            time.sleep(0.005)

    def finish(self, timeout=120.0) -> int:
        rc = self.p.wait(timeout)
        self._t.join(10)
        return rc

    def stderr(self) -> str:
        return self.err.decode(errors="replace")


def _temp_files(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if p.name.endswith(".tmp") or p.name.startswith(".") and p.is_file()]


def _tree(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


# ------------------------------------------------------------------------------------------ refine
def _tiny_checkpoint(stem: Path) -> Path:
    from scflow.checkpoint import save_checkpoint
    from scflow.config import get_preset
    from scflow.model.scflow import SCFlow

    torch.manual_seed(0)
    cfg, _ = get_preset("tiny", object_ids=(1,))
    return save_checkpoint(stem, SCFlow(cfg), cfg, {"object_ids": [1], "diameters": [110.0], "symmetric": [False]})


def _refine_dataset(root: Path, models: Path, n_images: int, per_image: int):
    """BOP test split of random images + an init CSV of per_image rows per image -> init CSV path."""
    import shutil

    from scflow.bop.images import write_rgb
    from scflow.bop.results import PoseEstimate, write_results_csv
    from scflow.bop.scene import save_scene_camera

    shutil.copytree(models, root / "models")
    sdir = root / "test" / "000001"
    save_scene_camera(sdir / "scene_camera.json", {i: {"cam_K": K_IMG, "depth_scale": 1.0} for i in range(n_images)})
    rng = np.random.default_rng(0)
    rows = []
    for i in range(n_images):
        write_rgb(sdir / "rgb" / f"{i:06d}.png", rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
        for j in range(per_image):
            t = np.array([-60.0 + 40 * j, 10.0 * (i % 3), 600.0 + 20 * j])
            rows.append(PoseEstimate(1, i, 1, 0.5 + 0.01 * j, np.eye(3), t, 0.1))
    write_results_csv(root / "init.csv", rows)
    return root / "init.csv"


@pytest.fixture(scope="module")
def refine_setup(tmp_path_factory, block_models):
    root = tmp_path_factory.mktemp("refine")
    init = _refine_dataset(root / "ds", block_models, n_images=12, per_image=4)
    return root / "ds", init, _tiny_checkpoint(root / "ckpt" / "tiny")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_refine_interrupted_keeps_previous_output(refine_setup, tmp_path, sig):
    ds, init, ckpt = refine_setup
    out = tmp_path / "refined.csv"
    previous = "scene_id,im_id,obj_id,score,R,t,time\n1,0,1,0.9,1 0 0 0 1 0 0 0 1,0 0 600,0.1\n"
    out.write_text(previous)
    p = Proc(
        "refine",
        ds,
        "--init",
        init,
        "--out",
        out,
        "--checkpoint",
        ckpt,
        "--device",
        "cpu",
        "--batch-size",
        "1",
        "--iters",
        "2",
    )
    n_rows = 48

    def progress() -> int:
        done = re.findall(rf"(\d+)/{n_rows}", p.stderr())
        return int(done[-1]) if done else 0

    p.wait_for(lambda: progress() >= 2, what="refine progress")
    p.p.send_signal(sig)
    rc = p.finish()
    assert progress() < n_rows, "refine finished before the signal: the test did not interrupt it"
    want_rc, word = (130, "interrupted") if sig == signal.SIGINT else (143, "terminated")
    assert rc == want_rc, p.stderr()[-2000:]  # SIGTERM is 143 like an untrapped one, Ctrl-C 130
    assert f"scflow refine: {word}" in p.stderr()
    assert out.read_text() == previous  # the previous file, untouched
    assert _temp_files(tmp_path) == []
    # Without a previous file an interruption leaves nothing at all.
    out2 = tmp_path / "new" / "refined.csv"
    p = Proc(
        "refine",
        ds,
        "--init",
        init,
        "--out",
        out2,
        "--checkpoint",
        ckpt,
        "--device",
        "cpu",
        "--batch-size",
        "1",
        "--iters",
        "2",
    )
    p.wait_for(lambda: progress() >= 1, what="refine progress")
    p.p.send_signal(sig)
    assert p.finish() == want_rc
    assert not out2.exists() and (not out2.parent.exists() or list(out2.parent.iterdir()) == [])


# ------------------------------------------------------------------------------------------ synth
SYNTH = dict(split="train", n_images=40, seed=5, objects_per_image=(1, 2), width=160, height=120)


@pytest.fixture(scope="module")
def synth_reference(tmp_path_factory, block_models):
    from scflow.synth import synthesize

    out = tmp_path_factory.mktemp("synth_ref") / "ds"
    s = synthesize(block_models, out, progress=False, backend="gl", **SYNTH)
    assert s.n_written == SYNTH["n_images"]
    return out


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_synth_interrupted_then_resumed_gives_the_same_bytes(block_models, synth_reference, tmp_path, sig):
    from scflow.bop.scene import load_scene_gt
    from scflow.synth import synthesize

    out = tmp_path / "ds"
    rgb = out / "train" / "000000" / "rgb"
    p = Proc(
        "synth",
        "--models",
        block_models,
        "--out",
        out,
        "--split",
        "train",
        "--images",
        SYNTH["n_images"],
        "--seed",
        SYNTH["seed"],
        "--objects-per-image",
        "1-2",
        "--width",
        SYNTH["width"],
        "--height",
        SYNTH["height"],
        "--backend",
        "gl",
        "--no-progress",
    )
    p.wait_for(lambda: rgb.is_dir() and len(list(rgb.glob("*.png"))) >= 4, what="4 synth images")
    p.p.send_signal(sig)
    rc = p.finish()
    assert rc == (130 if sig == signal.SIGINT else 143), p.stderr()[-2000:]
    assert _temp_files(out) == [], "an interrupted synth left temp files"
    gt = load_scene_gt(out / "train" / "000000" / "scene_gt.json")
    done = sorted(gt)
    assert 4 <= len(done) < SYNTH["n_images"], f"{len(done)} images recorded"
    ref = _tree(synth_reference)
    got = _tree(out)
    for im in done:  # every recorded image is complete and byte-identical to the uninterrupted run
        for name, h in ref.items():
            if re.search(rf"/{im:06d}(_\d+)?\.png$", name):
                assert got.get(name) == h, name
    s = synthesize(block_models, out, progress=False, backend="gl", **SYNTH)
    assert s.n_skipped == len(done) and s.n_written == SYNTH["n_images"] - len(done)
    assert _tree(out) == ref


# ------------------------------------------------------------------------------------------ train
@pytest.fixture(scope="module")
def train_data(tmp_path_factory, block_models):
    from scflow.synth import synthesize

    out = tmp_path_factory.mktemp("train_data") / "ds"
    synthesize(
        block_models, out, "train", n_images=16, seed=0, objects_per_image=(1, 2), width=320, height=240, progress=False
    )
    return out


STEPS = 10


def test_train_sigkilled_at_random_step_resumes_to_the_same_weights(train_data, tmp_path, one_thread, weights_file):
    from safetensors.torch import load_file

    from scflow.cli import main
    from scflow.train import TrainOptions, train

    args = [
        "train",
        "--data",
        train_data,
        "--config",
        "tiny",
        "--steps",
        STEPS,
        "--batch-size",
        2,
        "--seed",
        4,
        "--renderer",
        "torch",
        "--no-progress",
        "--checkpoint-every",
        1,
        "--log-every",
        1,
    ]
    kill_at = random.Random().randint(1, STEPS // 2)  # after >= 1 checkpoint, well before the end
    run = tmp_path / "killed"
    p = Proc(*args, "--out", run)

    def step() -> int:
        try:
            return int(json.loads((run / "last.json").read_text())["step"])
        except (OSError, ValueError, KeyError):
            return 0

    p.wait_for(lambda: step() >= kill_at, what=f"checkpoint at step {kill_at}")
    p.p.send_signal(signal.SIGKILL)
    assert p.finish() == -signal.SIGKILL
    killed_at = step()
    assert kill_at <= killed_at < STEPS, f"killed at step {killed_at} (target {kill_at})"

    assert main([*map(str, args), "--out", str(run), "--resume"]) == 0
    train(
        TrainOptions(
            data=[str(train_data)],
            out=str(tmp_path / "ref"),
            config="tiny",
            steps=STEPS,
            batch_size=2,
            seed=4,
            renderer="torch",
            progress=False,
            checkpoint_every=1,
            log_every=1,
        )
    )
    wa, wb = load_file(weights_file(tmp_path / "ref" / "last")), load_file(weights_file(run / "last"))
    assert wa.keys() == wb.keys()
    diff = max(float((wa[k].double() - wb[k].double()).abs().max()) for k in wa)
    assert diff <= 1e-6, f"killed at step {killed_at}: max weight difference {diff}"
    assert json.loads((run / "last.json").read_text())["step"] == STEPS
    # The resumed metrics read as one run: each step once.
    import csv

    steps = [int(r["step"]) for r in csv.DictReader(open(run / "metrics.csv"))]
    assert steps == list(range(1, STEPS + 1)), f"killed at {killed_at}: {steps}"


class _SelfSignalling(torch.utils.data.Dataset):
    """Each item sends SIGTERM and SIGINT to the process that loads it (a worker), as a group signal would."""

    def __len__(self):
        return 4

    def __getitem__(self, k):
        os.kill(os.getpid(), signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGINT)
        return torch.tensor(k)


def test_training_workers_leave_sigterm_and_sigint_to_the_main_process():
    """A SIGTERM to the process group (job schedulers, `kill -- -PGID`) reaches the DataLoader workers too;
    they must ignore it so that the main process alone turns it into a clean, resumable interrupt
    (without this a killed worker surfaced as a DataLoader RuntimeError traceback mid-run)."""
    from scflow.data import make_loader

    got = [int(x) for b in make_loader(_SelfSignalling(), 2, 0, 2, workers=1) for x in b]
    assert got == [0, 1, 2, 3]


def test_checkpoint_killed_between_weights_and_json_stays_loadable(tmp_path, monkeypatch):
    """A save interrupted after the weights file is renamed but before the JSON is: the checkpoint on disk
    must still load as either the old or the new one."""
    import scflow.checkpoint as ck
    from scflow.config import get_preset
    from scflow.model.scflow import SCFlow

    cfg, _ = get_preset("tiny", object_ids=(1,))
    meta = {"object_ids": [1], "diameters": [100.0], "symmetric": [False]}
    torch.manual_seed(0)
    old = SCFlow(cfg)
    # training checkpoints (with optimiser state) are the ones rewritten in place
    ck.save_checkpoint(tmp_path / "last", old, cfg, meta, torch.optim.AdamW(old.parameters()))
    torch.manual_seed(1)
    new = SCFlow(cfg)

    def killed(*a, **k):
        raise KeyboardInterrupt  # stands in for SIGKILL at this point: nothing after it runs

    monkeypatch.setattr(ck, "write_json_atomic", killed)
    with pytest.raises(KeyboardInterrupt):
        ck.save_checkpoint(tmp_path / "last", new, cfg, {**meta, "step": 1}, torch.optim.AdamW(new.parameters()))
    monkeypatch.undo()
    model, _, _ = ck.load_checkpoint(tmp_path / "last", "cpu")
    ck.load_training_state(tmp_path / "last", torch.optim.AdamW(model.parameters()))
    got = model.state_dict()
    assert any(all(torch.equal(got[k], ref.state_dict()[k]) for k in got) for ref in (old, new))

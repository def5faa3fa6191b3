"""benchmarks/long_run/soup.py: the averaged checkpoint holds the weighted mean of its ingredients' weights."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
from pathlib import Path

import pytest
import torch

from scflow.checkpoint import load_checkpoint, save_checkpoint
from scflow.config import get_preset
from scflow.errors import CheckpointError
from scflow.model.scflow import SCFlow

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "long_run" / "soup.py"
spec = importlib.util.spec_from_file_location("soup", SCRIPT)
soup = importlib.util.module_from_spec(spec)
spec.loader.exec_module(soup)
META = {"object_ids": [1, 2], "diameters": [54.0, 80.0], "symmetric": [False, True]}


def _ckpt(path, seed, step, **kw):
    torch.manual_seed(seed)
    cfg, _ = get_preset("tiny", object_ids=(1, 2), **kw)
    return save_checkpoint(path, SCFlow(cfg), cfg, {**META, "step": step}), cfg


def test_soup_is_the_weighted_mean_and_refuses_other_configs(tmp_path):
    a, cfg = _ckpt(tmp_path / "a", 0, 10)
    b, _ = _ckpt(tmp_path / "b", 1, 20)
    assert soup.main([str(a), str(b), "--out", str(tmp_path / "s"), "--weights", "3,1"]) == 0
    got, gcfg, meta = load_checkpoint(tmp_path / "s.json")
    wa, wb = (load_checkpoint(p)[0].state_dict() for p in (a, b))
    n_float = 0
    for k, v in got.state_dict().items():
        if v.is_floating_point():
            torch.testing.assert_close(v, 0.75 * wa[k] + 0.25 * wb[k], rtol=0, atol=1e-6)
            n_float += 1
        else:  # counters come from the first
            assert torch.equal(v, wa[k])
    assert n_float > 20 and gcfg == cfg and meta.step == 10
    doc = json.loads((tmp_path / "s.json").read_text())
    assert [i["weight"] for i in doc["extra"]["soup"]] == [0.75, 0.25]
    assert [i["step"] for i in doc["extra"]["soup"]] == [10, 20]

    other, ocfg = _ckpt(tmp_path / "c", 2, 30, crop_size=192)
    assert dataclasses.asdict(ocfg) != dataclasses.asdict(cfg)
    with pytest.raises(CheckpointError, match="cannot average"):
        soup.main([str(a), str(other), "--out", str(tmp_path / "bad")])
    assert not (tmp_path / "bad.json").exists()

"""Checkpoints: safetensors + JSON round trip, SHA-256 check, truncation, architecture mismatch, no pickle."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from scflow.checkpoint import (
    CheckpointMeta,
    load_checkpoint,
    load_model_for_inference,
    load_training_state,
    save_checkpoint,
    sha256_file,
)
from scflow.config import get_preset
from scflow.errors import CheckpointError
from scflow.model.scflow import SCFlow

META = {"object_ids": [3, 7], "diameters": [101.5, 64.25], "symmetric": [False, True], "step": 12}


def _tiny(**kw):
    mcfg, tc = get_preset("tiny", object_ids=(3, 7), **kw)
    torch.manual_seed(0)
    return SCFlow(mcfg), mcfg, tc


def _trained_optimizer(model):
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(
        opt, max_lr=1e-3, total_steps=10, pct_start=0.05, anneal_strategy="linear", cycle_momentum=False
    )
    for _ in range(2):
        loss = sum((p.float() ** 2).sum() for p in model.parameters())
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    return opt, sched


def test_round_trip_weights_meta_and_optimizer(tmp_path, weights_file):
    model, mcfg, tc = _tiny()
    opt, sched = _trained_optimizer(model)
    jpath = save_checkpoint(
        tmp_path / "last", model, mcfg, {**META, "train_config": tc}, opt, sched, extra={"note": "x"}
    )
    doc = json.loads(jpath.read_text())
    assert doc["sha256"] == sha256_file(weights_file(tmp_path / "last"))
    assert doc["weights_file"] == "last-0000012.safetensors"  # training checkpoints name step files
    assert doc["train_config"]["batch_size"] == tc.batch_size

    model2, cfg2, meta = load_checkpoint(tmp_path / "last.json", "cpu")
    assert cfg2 == mcfg
    assert isinstance(meta, CheckpointMeta)
    assert (meta.object_ids, meta.diameters, meta.symmetric, meta.step) == ([3, 7], [101.5, 64.25], [False, True], 12)
    assert meta["sha256"] == doc["sha256"] and meta.extra == {"note": "x"}
    sd1, sd2 = model.state_dict(), model2.state_dict()
    assert sd1.keys() == sd2.keys()
    assert all(torch.equal(sd1[k], sd2[k]) for k in sd1)

    # Optimiser + scheduler: a fresh pair restored from the checkpoint takes the same next step.
    model3, _, _ = load_checkpoint(tmp_path / "last", "cpu")
    opt3 = torch.optim.AdamW(model3.parameters(), lr=1e-3, weight_decay=1e-4)
    sched3 = torch.optim.lr_scheduler.OneCycleLR(
        opt3, max_lr=1e-3, total_steps=10, pct_start=0.05, anneal_strategy="linear", cycle_momentum=False
    )
    load_training_state(tmp_path / "last", opt3, sched3)
    assert sched3.get_last_lr() == pytest.approx(sched.get_last_lr(), rel=0, abs=0)
    for m, o, s in ((model, opt, sched), (model3, opt3, sched3)):
        loss = sum((p.float() ** 2).sum() for p in m.parameters())
        o.zero_grad()
        loss.backward()
        o.step()
        s.step()
    a, b = model.state_dict(), model3.state_dict()
    assert max(float((a[k].float() - b[k].float()).abs().max()) for k in a) == 0.0


def test_inference_loader_accepts_stem_dir_and_files(tmp_path):
    model, mcfg, _ = _tiny()
    save_checkpoint(tmp_path / "run" / "last", model, mcfg, META)
    for p in (tmp_path / "run", tmp_path / "run" / "last", tmp_path / "run" / "last.safetensors"):
        m, cfg, meta = load_model_for_inference(p, "cpu")
        assert not m.training and meta.object_ids == [3, 7]
        assert all(not q.requires_grad for q in m.parameters())
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_model_for_inference(tmp_path / "nothing", "cpu")


def test_truncated_weights_give_checkpoint_error(tmp_path):
    model, mcfg, _ = _tiny()
    save_checkpoint(tmp_path / "last", model, mcfg, META)
    w = tmp_path / "last.safetensors"
    data = w.read_bytes()
    w.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(tmp_path / "last", "cpu")
    assert "SHA-256 mismatch" in str(e.value) and "\n" not in str(e.value)


def test_truncated_file_with_matching_sha_still_rejected(tmp_path):
    # Someone "fixes" the JSON's hash: safetensors itself must still refuse the short file.
    model, mcfg, _ = _tiny()
    save_checkpoint(tmp_path / "last", model, mcfg, META)
    w = tmp_path / "last.safetensors"
    w.write_bytes(w.read_bytes()[:-100])
    doc = json.loads((tmp_path / "last.json").read_text())
    doc["sha256"] = sha256_file(w)
    (tmp_path / "last.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="not a valid safetensors file"):
        load_checkpoint(tmp_path / "last", "cpu")


def test_other_architecture_gives_checkpoint_error(tmp_path):
    model, mcfg, _ = _tiny()
    save_checkpoint(tmp_path / "last", model, mcfg, META)
    # 1) the JSON claims another width: the weights' shapes no longer fit
    doc = json.loads((tmp_path / "last.json").read_text())
    doc["model_config"]["hidden_dim"] = 24
    (tmp_path / "last.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="shape mismatch|missing keys|unexpected keys"):
        load_checkpoint(tmp_path / "last", "cpu")
    # 2) a field this version does not know
    doc["model_config"]["hidden_dim"] = mcfg.hidden_dim
    doc["model_config"]["warp_drive"] = True
    (tmp_path / "last.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="warp_drive"):
        load_checkpoint(tmp_path / "last", "cpu")
    # 3) resume with a different requested config
    doc["model_config"].pop("warp_drive")
    (tmp_path / "last.json").write_text(json.dumps(doc))
    other = dataclasses.replace(mcfg, iters=5)
    with pytest.raises(CheckpointError, match="iters"):
        load_checkpoint(tmp_path / "last", "cpu", expected_config=other)
    # 4) missing keys: weights of a model without the mask head
    m2, c2, _ = _tiny(mask_head=False)
    save_checkpoint(tmp_path / "nomask", m2, c2, META)
    doc2 = json.loads((tmp_path / "nomask.json").read_text())
    doc2["model_config"]["mask_head"] = True
    (tmp_path / "nomask.json").write_text(json.dumps(doc2))
    with pytest.raises(CheckpointError, match="missing keys"):
        load_checkpoint(tmp_path / "nomask", "cpu")


def test_bad_json_and_pickle_are_refused(tmp_path):
    (tmp_path / "x.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="unreadable checkpoint JSON"):
        load_checkpoint(tmp_path / "x", "cpu")
    model, _, _ = _tiny()
    torch.save(model.state_dict(), tmp_path / "model.pt")  # a pickle: never loaded
    with pytest.raises(CheckpointError, match="checkpoint JSON not found"):
        load_checkpoint(tmp_path / "model.pt", "cpu")
    (tmp_path / "y.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(CheckpointError, match="not an scflow checkpoint"):
        load_checkpoint(tmp_path / "y", "cpu")


def _header(path):
    raw = open(path, "rb").read()
    n = int.from_bytes(raw[:8], "little")
    return raw[8 : 8 + n].decode(), n


def test_identical_saves_give_identical_bytes(tmp_path, weights_file):
    from safetensors import safe_open

    model, mcfg, _ = _tiny()
    opt, sched = _trained_optimizer(model)
    shas = set()
    for i in range(6):  # safetensors keeps metadata in a randomly ordered hash map: 2 keys, 6 saves
        save_checkpoint(tmp_path / f"c{i}", model, mcfg, META, opt, sched)
        doc = json.loads((tmp_path / f"c{i}.json").read_text())
        names = (doc.pop("weights_file"), doc.pop("optimizer_file"))
        assert names == (f"c{i}-0000012.safetensors", f"c{i}-0000012.optim.safetensors")
        shas.add(
            (
                sha256_file(weights_file(tmp_path / f"c{i}")),
                sha256_file(weights_file(tmp_path / f"c{i}", "optimizer_file")),
                json.dumps(doc),
            )
        )
    assert len(shas) == 1
    text, n = _header(weights_file(tmp_path / "c0"))
    meta = json.loads(text)["__metadata__"]
    assert list(meta) == sorted(meta) == ["arch", "format"] and text.startswith('{"__metadata__"')
    assert (8 + n) % 8 == 0
    with safe_open(str(weights_file(tmp_path / "c0")), "pt") as f:
        assert f.metadata() == {"arch": "scflow", "format": "scflow-checkpoint"}
    m2, _, _ = load_checkpoint(tmp_path / "c0", "cpu")
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), m2.state_dict().values()))


def test_novel_objects_field_round_trip_and_old_json(tmp_path):
    mcfg, _ = get_preset("tiny")
    model = SCFlow(mcfg)
    save_checkpoint(tmp_path / "n", model, mcfg, {**META, "novel_objects": True})
    assert json.loads((tmp_path / "n.json").read_text())["novel_objects"] is True
    assert load_checkpoint(tmp_path / "n", "cpu")[2].novel_objects is True
    save_checkpoint(tmp_path / "o", model, mcfg, META)
    doc = json.loads((tmp_path / "o.json").read_text())
    assert doc.pop("novel_objects") is False
    (tmp_path / "o.json").write_text(json.dumps(doc))  # a JSON from before the field existed
    meta = load_checkpoint(tmp_path / "o", "cpu")[2]
    assert meta.novel_objects is False and meta["novel_objects"] is False
    per_class, pc_cfg, _ = _tiny(class_agnostic=False)
    with pytest.raises(ValueError, match="class-agnostic"):
        save_checkpoint(tmp_path / "p", per_class, pc_cfg, {**META, "novel_objects": True})


def test_demo_name_finds_the_shipped_checkpoint(tmp_path, monkeypatch):
    import scflow.checkpoint as C

    monkeypatch.setattr(C, "_assets_root", lambda: tmp_path)
    with pytest.raises(CheckpointError, match=r"demo checkpoint is not installed.*demo_refiner\.json"):
        load_model_for_inference("demo", "cpu")
    model, mcfg, _ = _tiny()
    save_checkpoint(tmp_path / "demo_refiner", model, mcfg, META)
    assert C._named_checkpoint("demo") == tmp_path / "demo_refiner.json"
    m, _, meta = load_model_for_inference("demo", "cpu")
    assert meta.path == str(tmp_path / "demo_refiner") and meta.object_ids == [3, 7]
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_model_for_inference("nonexistent_name", "cpu")


def test_refiner_takes_the_checkpoints_recommended_cycles_unless_told(tmp_path):
    from scflow.refine import Refiner

    model, mcfg, _ = _tiny()
    save_checkpoint(tmp_path / "rec", model, mcfg, META, extra={"inference": {"cycles": 3}})
    save_checkpoint(tmp_path / "plain", model, mcfg, META)
    save_checkpoint(tmp_path / "bad", model, mcfg, META, extra={"inference": {"cycles": "two"}})
    assert Refiner.from_checkpoint(tmp_path / "rec", meshes={}, device="cpu").cycles == 3
    assert Refiner.from_checkpoint(tmp_path / "rec", meshes={}, device="cpu", cycles=1).cycles == 1
    assert Refiner.from_checkpoint(tmp_path / "plain", meshes={}, device="cpu").cycles == 1
    assert Refiner.from_checkpoint(tmp_path / "bad", meshes={}, device="cpu").cycles == 1

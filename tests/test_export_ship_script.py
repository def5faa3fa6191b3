"""benchmarks/long_run/export_ship.py: the exported checkpoint carries its validation row, provenance and the
inference settings it was judged with, and a Refiner loaded from it uses those settings by default."""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "long_run" / "export_ship.py"
spec = importlib.util.spec_from_file_location("export_ship", SCRIPT)
export_ship = importlib.util.module_from_spec(spec)
spec.loader.exec_module(export_ship)


def _run_folder(tmp_path: Path) -> Path:
    run = tmp_path / "run"
    run.mkdir()
    for suffix in (".json", ".safetensors"):
        shutil.copy(ROOT / "tests" / "assets" / f"tiny_pretrained{suffix}", run / f"best{suffix}")
    step = json.loads((run / "best.json").read_text())["step"]
    (run / "val.csv").write_text(
        "step,crops,elapsed_s,cpu_s,detector_add01,paper_add01\n"
        f"{step - 1},16,1.0,2.0,0.1,0.05\n"
        f"{step},32,3.5,4.25,0.625,0.25\n"
    )
    return run


def test_export_writes_val_row_inference_and_provenance(tmp_path):
    from scflow.checkpoint import load_checkpoint
    from scflow.refine import Refiner

    run = _run_folder(tmp_path)
    prov = tmp_path / "prov.txt"
    prov.write_text("Run X, step S:\n  ahead on all four.\n")
    out = tmp_path / "asset" / "demo_refiner"
    export_ship.main(["--checkpoint", str(run / "best.json"), "--provenance-file", str(prov), "--out", str(out)])
    doc = json.loads(out.with_suffix(".json").read_text())
    step = json.loads((run / "best.json").read_text())["step"]
    assert doc["extra"]["val"] == {
        "step": step,
        "crops": 32,
        "elapsed_s": 3.5,
        "cpu_s": 4.25,
        "detector_add01": 0.625,
        "paper_add01": 0.25,
    }
    assert doc["extra"]["inference"] == {"cycles": 2, "polish": "dis"}
    assert doc["extra"]["provenance"] == "Run X, step S: ahead on all four."
    a, _, _ = load_checkpoint(run / "best.json")
    b, _, _ = load_checkpoint(out.with_suffix(".json"))
    for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items()):
        assert ka == kb and torch.equal(va, vb)
    ref = Refiner.from_checkpoint(out.with_suffix(".json"), meshes={}, device="cpu")
    assert (ref.cycles, ref.polish) == (2, "dis")


def test_export_refuses_a_step_without_validation_row(tmp_path):
    run = _run_folder(tmp_path)
    (run / "val.csv").write_text("step,crops,detector_add01,paper_add01\n1,16,0.1,0.05\n")
    prov = tmp_path / "prov.txt"
    prov.write_text("x")
    with pytest.raises(SystemExit, match="no validation row"):
        export_ship.main(
            ["--checkpoint", str(run / "best.json"), "--provenance-file", str(prov), "--out", str(tmp_path / "o")]
        )
    assert not (tmp_path / "o.json").exists()

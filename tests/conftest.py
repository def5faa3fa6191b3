"""Fixtures shared by several test files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch


def write_block_models(d: Path) -> Path:
    """BOP models/ folder D with one box-shaped object 1 (90x60x36 mm, 2x subdivided) whose vertex-colour
    pattern breaks the box's symmetry; -> D."""
    import trimesh

    from scflow.bop.models import compute_model_info, save_models_info
    from scflow.mesh import Mesh, save_ply

    d.mkdir(parents=True, exist_ok=True)
    tm = trimesh.creation.box(extents=(90.0, 60.0, 36.0)).subdivide().subdivide()
    v = np.asarray(tm.vertices, np.float32)
    c = np.stack(
        [0.5 + 0.5 * np.sin(v[:, 0] / 9.0), 0.5 + 0.5 * np.cos(v[:, 1] / 7.0), np.clip((v[:, 2] + 18) / 36, 0, 1)], 1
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


def checkpoint_file(stem, key: str = "weights_file") -> Path:
    """The tensor file of checkpoint `stem` (e.g. RUN/last) that its JSON names under `key` ("weights_file"
    or "optimizer_file": training checkpoints use step-named files), else the inference default name."""
    import json

    stem = Path(stem)
    doc = json.loads(stem.with_name(stem.name + ".json").read_text())
    default = stem.name + (".safetensors" if key == "weights_file" else ".optim.safetensors")
    return stem.with_name(doc.get(key, default))


@pytest.fixture(scope="session")
def weights_file():
    """weights_file(stem) -> the weights file checkpoint `stem` names (checkpoint_file)."""
    return checkpoint_file


@pytest.fixture(scope="module")
def block_models(tmp_path_factory) -> Path:
    """write_block_models in a fresh folder, once per test module."""
    return write_block_models(tmp_path_factory.mktemp("models") / "models")


@pytest.fixture()
def one_thread():
    # The tiny model is far too small for two threads to help; on a shared 2-core machine they hurt, and
    # one thread gives in-process runs the arithmetic of the OMP_NUM_THREADS=1 subprocesses.
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)

"""BOP `models/`: models_info.json (diameter, 3D box, symmetries), the symmetry set used by the
evaluation, and the object meshes `obj_XXXXXX.ply`."""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from scflow.bop.jsonio import load_json, numbers, save_json
from scflow.errors import BopFormatError

_BOX_KEYS = ("min_x", "min_y", "min_z", "size_x", "size_y", "size_z")


@dataclass
class ModelInfo:
    """One models_info.json entry: diameter mm, box min (3,) and size (3,) mm, discrete symmetries as
    (4,4) float64 transforms (t in mm), continuous ones as dicts {"axis": (3,), "offset": (3,)}."""

    diameter: float
    min: np.ndarray
    size: np.ndarray
    symmetries_discrete: list[np.ndarray] = field(default_factory=list)
    symmetries_continuous: list[dict] = field(default_factory=list)

    def to_json(self) -> dict:
        d: dict[str, Any] = {"diameter": float(self.diameter)}
        if np.all(np.isfinite(self.min)) and np.all(np.isfinite(self.size)):  # NaN = box unknown
            for i, ax in enumerate("xyz"):
                d[f"min_{ax}"] = float(self.min[i])
            for i, ax in enumerate("xyz"):
                d[f"size_{ax}"] = float(self.size[i])
        if self.symmetries_discrete:
            d["symmetries_discrete"] = [
                np.asarray(s, np.float64).reshape(16).tolist() for s in self.symmetries_discrete
            ]
        if self.symmetries_continuous:
            d["symmetries_continuous"] = [
                {"axis": [float(a) for a in s["axis"]], "offset": [float(o) for o in s["offset"]]}
                for s in self.symmetries_continuous
            ]
        return d


def parse_model_info(entry: Any, where: str) -> ModelInfo:
    """Check and convert one models_info entry (`where` names file and object for errors)."""
    if not isinstance(entry, dict):
        raise BopFormatError(where, "entry must be a JSON object")
    if "diameter" not in entry:
        raise BopFormatError(where, "missing 'diameter'")
    diam = float(numbers(entry["diameter"], 1, where, "diameter")[0])
    if diam <= 0:
        raise BopFormatError(where, f"diameter must be positive, got {diam}")
    if all(k in entry for k in _BOX_KEYS):
        box = np.array([float(numbers(entry[k], 1, where, k)[0]) for k in _BOX_KEYS])
    else:  # some model variants omit the box; it is only informative
        box = np.full(6, np.nan)
    disc = []
    for i, s in enumerate(entry.get("symmetries_discrete", []) or []):
        m = numbers(s, 16, where, f"symmetries_discrete[{i}]").reshape(4, 4)
        R = m[:3, :3]
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-3 or abs(np.linalg.det(R) - 1) > 1e-3:
            raise BopFormatError(where, f"symmetries_discrete[{i}] is not a rotation (R R^T != I or det != 1)")
        disc.append(m)
    cont = []
    for i, s in enumerate(entry.get("symmetries_continuous", []) or []):
        if not isinstance(s, dict) or "axis" not in s or "offset" not in s:
            raise BopFormatError(where, f"symmetries_continuous[{i}] must have 'axis' and 'offset'")
        axis = numbers(s["axis"], 3, where, f"symmetries_continuous[{i}].axis")
        if np.linalg.norm(axis) == 0:
            raise BopFormatError(where, f"symmetries_continuous[{i}].axis is zero")
        cont.append({"axis": axis, "offset": numbers(s["offset"], 3, where, f"symmetries_continuous[{i}].offset")})
    return ModelInfo(diam, box[:3], box[3:], disc, cont)


def load_models_info(path: str | os.PathLike) -> dict[int, ModelInfo]:
    """models_info.json -> {obj_id: ModelInfo}; BopFormatError naming file and object on bad entries."""
    data = load_json(path, keys_to_int=True)
    if not isinstance(data, dict):
        raise BopFormatError(str(path), "must be a JSON object keyed by object id")
    out = {}
    for k, v in data.items():
        if not isinstance(k, int) or k < 0:
            raise BopFormatError(str(path), f"key {k!r} is not an object id")
        out[k] = parse_model_info(v, f"{path}: obj {k}")
    return out


def save_models_info(path: str | os.PathLike, infos: dict[int, ModelInfo]) -> None:
    save_json(path, {int(k): v.to_json() for k, v in infos.items()})


def _info_dict(info: ModelInfo | dict) -> dict:
    return info.to_json() if isinstance(info, ModelInfo) else info


def _rotation_about(angle: float, direction: np.ndarray) -> np.ndarray:
    """(3,3) rotation by `angle` about `direction`, with the same arithmetic as the toolkit's
    `transform.rotation_matrix` (so the discretised symmetries agree to the last bit)."""
    sina, cosa = math.sin(angle), math.cos(angle)
    d = np.array(direction[:3], dtype=np.float64, copy=True)
    d /= math.sqrt(np.dot(d, d))
    R = np.diag([cosa, cosa, cosa])
    R += np.outer(d, d) * (1.0 - cosa)
    d *= sina
    R += np.array([[0.0, -d[2], d[1]], [d[2], 0.0, -d[0]], [-d[1], d[0], 0.0]])
    return R


def symmetry_transformations(info: ModelInfo | dict, max_sym_disc_step: float = 0.01) -> list[dict]:
    """The toolkit's `misc.get_symmetry_transformations`: list of {"R": (3,3) float64, "t": (3,1) float64 mm}.

    Identity plus the discrete symmetries; each continuous symmetry becomes n = ceil(pi / step) rotations
    i * 2pi/n, i = 0..n-1 (so the identity is among them), t = offset - R offset; combined as
    R = R_c R_d, t = R_c t_d + t_c (continuous outer loop inside each discrete one)."""
    d = _info_dict(info)
    trans_disc = [{"R": np.eye(3), "t": np.array([[0, 0, 0]]).T}]
    for sym in d.get("symmetries_discrete", []) or []:
        m = np.reshape(np.asarray(sym, dtype=np.float64), (4, 4))
        trans_disc.append({"R": m[:3, :3], "t": m[:3, 3].reshape((3, 1))})
    trans_cont = []
    for sym in d.get("symmetries_continuous", []) or []:
        axis = np.array(sym["axis"], dtype=np.float64)
        offset = np.array(sym["offset"], dtype=np.float64).reshape((3, 1))
        steps = int(np.ceil(np.pi / max_sym_disc_step))
        step = 2.0 * np.pi / steps
        for i in range(steps):
            R = _rotation_about(i * step, axis)
            trans_cont.append({"R": R, "t": -R.dot(offset) + offset})
    out = []
    for td in trans_disc:
        if trans_cont:
            for tc in trans_cont:
                out.append({"R": tc["R"].dot(td["R"]), "t": tc["R"].dot(td["t"]) + tc["t"]})
        else:
            out.append(td)
    return out


def is_symmetric(info: ModelInfo | dict) -> bool:
    d = _info_dict(info)
    return bool(d.get("symmetries_discrete")) or bool(d.get("symmetries_continuous"))


def compute_model_info(mesh, symmetries_discrete: Iterable = (), symmetries_continuous: Iterable = ()) -> ModelInfo:
    """ModelInfo of a Mesh (as the toolkit's calc_model_info: vertex diameter and vertex box)."""
    return ModelInfo(
        diameter=float(mesh.diameter),
        min=np.asarray(mesh.bbox_min, np.float64),
        size=np.asarray(mesh.bbox_size, np.float64),
        symmetries_discrete=[np.asarray(s, np.float64).reshape(4, 4) for s in symmetries_discrete],
        symmetries_continuous=[
            {"axis": np.asarray(s["axis"], np.float64), "offset": np.asarray(s["offset"], np.float64)}
            for s in symmetries_continuous
        ],
    )


def model_path(models_dir: str | os.PathLike, obj_id: int) -> Path:
    return Path(models_dir) / f"obj_{int(obj_id):06d}.ply"


_MODEL_RE = re.compile(r"^obj_(\d{6})\.ply$")


def model_ids(models_dir: str | os.PathLike) -> list[int]:
    """Object ids of the obj_XXXXXX.ply files in `models_dir`, sorted."""
    d = Path(models_dir)
    if not d.is_dir():
        raise BopFormatError(str(d), "models folder not found")
    return sorted(int(m.group(1)) for p in d.iterdir() if (m := _MODEL_RE.match(p.name)))


def load_models(models_dir: str | os.PathLike, obj_ids: Iterable[int] | None = None) -> dict:
    """{obj_id: Mesh} for every obj_XXXXXX.ply in `models_dir` (or just `obj_ids`). Meshes must be in mm."""
    from scflow.mesh import load_mesh

    ids = model_ids(models_dir) if obj_ids is None else sorted(int(i) for i in obj_ids)
    if not ids:
        raise BopFormatError(str(models_dir), "no obj_XXXXXX.ply models found")
    out = {}
    for i in ids:
        p = model_path(models_dir, i)
        if not p.is_file():
            raise BopFormatError(str(p), f"model of object {i} not found")
        out[i] = load_mesh(p)
    return out

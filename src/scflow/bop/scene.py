"""Per-scene BOP JSON files: scene_camera, scene_gt, scene_gt_info, and test_targets_bop19.

Loaders return dicts keyed by int image id; matrices as float64 numpy arrays (K (3,3), R (3,3), t (3,)).
Every malformed entry raises BopFormatError naming the file, image id and field."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from scflow.bop.jsonio import load_json, numbers, save_json
from scflow.errors import BopFormatError


@dataclass(frozen=True)
class Target:
    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int


def _int(value: Any, where: str, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or int(value) != value:
        raise BopFormatError(where, f"'{what}' must be an integer, got {value!r:.40}")
    return int(value)


def _by_image(path, data) -> dict:
    if not isinstance(data, dict):
        raise BopFormatError(str(path), "must be a JSON object keyed by image id")
    for k in data:
        if not isinstance(k, int) or k < 0:
            raise BopFormatError(str(path), f"key {k!r} is not an image id")
    return data


def _check_rotation(R: np.ndarray, where: str, what: str) -> None:
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-3 or abs(np.linalg.det(R) - 1.0) > 1e-3:
        raise BopFormatError(where, f"'{what}' is not a rotation matrix (R R^T != I or det != +1)")


# ---------------------------------------------------------------------------------------------- camera


def check_intrinsics(K: np.ndarray, where: str) -> np.ndarray:
    """K (3,3) must be a pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0 (so it is
    invertible); anything else (a zero last row, a transposed K) would project to nonsense."""
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    if not np.all(np.isfinite(K)):
        raise BopFormatError(where, "'cam_K' has NaN or infinite values")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise BopFormatError(where, f"'cam_K' has non-positive focal lengths (fx {K[0, 0]:g}, fy {K[1, 1]:g})")
    tol = 1e-6 * max(abs(K[0, 0]), abs(K[1, 1]), 1.0)
    if abs(K[1, 0]) > tol or abs(K[2, 0]) > 1e-9 or abs(K[2, 1]) > 1e-9 or abs(K[2, 2] - 1.0) > 1e-9:
        raise BopFormatError(
            where,
            "'cam_K' is not a pinhole matrix [fx s cx, 0 fy cy, 0 0 1] "
            f"(rows 2-3 are {K[1].tolist()}, {K[2].tolist()}): singular or transposed?",
        )
    return K


def validate_camera(K: np.ndarray, width: int, height: int, where: str) -> None:
    """Raise BopFormatError when K (3,3) cannot belong to a width x height image: not a pinhole matrix
    (see check_intrinsics), a principal point outside the image (0 <= cx < W, 0 <= cy < H), or cx within
    a tenth of the width of the left/right border (|cx/W - 0.5| > 0.4).

    A correctly adjusted K of a cropped image may put the principal point anywhere inside the image, so
    only these are refused. K meant for an image of double (or more) this size puts cx at the right border
    or beyond: caught. K meant for half this size puts cx near W/4, which a crop can give too: it passes."""
    K = check_intrinsics(K, where)
    cx, cy = float(K[0, 2]), float(K[1, 2])
    if not (0.0 <= cx < width and 0.0 <= cy < height) or abs(cx / width - 0.5) > 0.4:
        raise BopFormatError(
            where,
            f"'cam_K' principal point ({cx:g}, {cy:g}) is outside or at the border of the "
            f"{width}x{height} image: K does not match the image size",
        )


def load_scene_camera(path: str | os.PathLike) -> dict[int, dict]:
    """{im_id: {"cam_K": (3,3), "depth_scale": float | None, ["cam_R_w2c": (3,3), "cam_t_w2c": (3,)], ...}}.

    depth_scale is None when the entry has none: RGB-only use works, reading depth then raises."""
    data = _by_image(path, load_json(path))
    out = {}
    for im_id, e in data.items():
        where = f"{path}: im {im_id}"
        if not isinstance(e, dict) or "cam_K" not in e:
            raise BopFormatError(where, "missing 'cam_K'")
        K = check_intrinsics(numbers(e["cam_K"], 9, where, "cam_K"), where)
        cam = dict(e)
        cam["cam_K"] = K
        scale = None
        if e.get("depth_scale") is not None:
            scale = float(numbers(e["depth_scale"], 1, where, "depth_scale")[0])
            if scale <= 0:
                raise BopFormatError(where, f"'depth_scale' must be positive, got {scale:g}")
        cam["depth_scale"] = scale
        if "cam_R_w2c" in e:
            cam["cam_R_w2c"] = numbers(e["cam_R_w2c"], 9, where, "cam_R_w2c").reshape(3, 3)
        if "cam_t_w2c" in e:
            cam["cam_t_w2c"] = numbers(e["cam_t_w2c"], 3, where, "cam_t_w2c")
        out[im_id] = cam
    return out


def save_scene_camera(path: str | os.PathLike, cameras: dict[int, dict]) -> None:
    out = {}
    for im_id, e in cameras.items():
        d = {k: v for k, v in e.items()}
        d["cam_K"] = np.asarray(e["cam_K"], np.float64).reshape(9).tolist()
        if e.get("depth_scale") is not None:
            d["depth_scale"] = float(e["depth_scale"])
        else:
            d.pop("depth_scale", None)
        if "cam_R_w2c" in e:
            d["cam_R_w2c"] = np.asarray(e["cam_R_w2c"], np.float64).reshape(9).tolist()
        if "cam_t_w2c" in e:
            d["cam_t_w2c"] = np.asarray(e["cam_t_w2c"], np.float64).reshape(3).tolist()
        out[int(im_id)] = d
    save_json(path, out)


# ---------------------------------------------------------------------------------------------- gt


def _per_instance(path, parse) -> dict[int, list[dict]]:
    """A file keyed by image id whose values are lists of per-instance objects (scene_gt, scene_gt_info)
    -> {im_id: [parse(entry, where), ...]} (list index = gt_id); `where` names file, image and gt_id."""
    out = {}
    for im_id, insts in _by_image(path, load_json(path)).items():
        if not isinstance(insts, list):
            raise BopFormatError(f"{path}: im {im_id}", "must be a list of instances")
        lst = []
        for gt_id, e in enumerate(insts):
            where = f"{path}: im {im_id} gt {gt_id}"
            if not isinstance(e, dict):
                raise BopFormatError(where, "instance must be a JSON object")
            lst.append(parse(e, where))
        out[im_id] = lst
    return out


def _parse_gt(e: dict, where: str) -> dict:
    for k in ("obj_id", "cam_R_m2c", "cam_t_m2c"):
        if k not in e:
            raise BopFormatError(where, f"missing '{k}'")
    R = numbers(e["cam_R_m2c"], 9, where, "cam_R_m2c").reshape(3, 3)
    _check_rotation(R, where, "cam_R_m2c")
    inst = dict(e)
    inst.update(
        obj_id=_int(e["obj_id"], where, "obj_id"), cam_R_m2c=R, cam_t_m2c=numbers(e["cam_t_m2c"], 3, where, "cam_t_m2c")
    )
    return inst


def load_scene_gt(path: str | os.PathLike) -> dict[int, list[dict]]:
    """{im_id: [{"obj_id": int, "cam_R_m2c": (3,3), "cam_t_m2c": (3,) mm}, ...]} (list index = gt_id)."""
    return _per_instance(path, _parse_gt)


def _save_per_instance(path, data: dict[int, list[dict]], fmt) -> None:
    save_json(path, {int(im_id): [fmt(e) for e in insts] for im_id, insts in data.items()})


def _format_gt(e: dict) -> dict:
    d = dict(e)
    d["obj_id"] = int(e["obj_id"])
    d["cam_R_m2c"] = np.asarray(e["cam_R_m2c"], np.float64).reshape(9).tolist()
    d["cam_t_m2c"] = np.asarray(e["cam_t_m2c"], np.float64).reshape(3).tolist()
    return d


def save_scene_gt(path: str | os.PathLike, scene_gt: dict[int, list[dict]]) -> None:
    _save_per_instance(path, scene_gt, _format_gt)


_INFO_INT = ("px_count_all", "px_count_valid", "px_count_visib")


def _parse_gt_info(e: dict, where: str) -> dict:
    info = dict(e)
    for k in ("bbox_obj", "bbox_visib"):
        if k in e:
            info[k] = numbers(e[k], 4, where, k).astype(np.int64)
    for k in _INFO_INT:
        if k in e:
            info[k] = _int(e[k], where, k)
    if "visib_fract" in e:
        info["visib_fract"] = float(numbers(e["visib_fract"], 1, where, "visib_fract")[0])
    return info


def load_scene_gt_info(path: str | os.PathLike) -> dict[int, list[dict]]:
    """{im_id: [{"bbox_obj": (4,) int, "bbox_visib": (4,) int, "px_count_*": int, "visib_fract": float}]}."""
    return _per_instance(path, _parse_gt_info)


def _format_gt_info(e: dict) -> dict:
    d = dict(e)
    for k in ("bbox_obj", "bbox_visib"):
        if k in e:
            d[k] = [int(x) for x in np.asarray(e[k]).reshape(4)]
    for k in _INFO_INT:
        if k in e:
            d[k] = int(e[k])
    if "visib_fract" in e:
        d["visib_fract"] = float(e["visib_fract"])
    return d


def save_scene_gt_info(path: str | os.PathLike, gt_info: dict[int, list[dict]]) -> None:
    _save_per_instance(path, gt_info, _format_gt_info)


# ---------------------------------------------------------------------------------------------- targets


def load_test_targets(path: str | os.PathLike) -> list[Target]:
    data = load_json(path)
    if not isinstance(data, list):
        raise BopFormatError(str(path), "must be a JSON list of targets")
    out = []
    for i, e in enumerate(data):
        where = f"{path}: target {i}"
        if not isinstance(e, dict):
            raise BopFormatError(where, "target must be a JSON object")
        vals = []
        for k in ("scene_id", "im_id", "obj_id", "inst_count"):
            if k not in e:
                raise BopFormatError(where, f"missing '{k}'")
            vals.append(_int(e[k], where, k))
        if vals[3] < 0:
            raise BopFormatError(where, f"'inst_count' must be >= 0, got {vals[3]}")
        out.append(Target(*vals))
    return out


def save_test_targets(path: str | os.PathLike, targets: list[Target]) -> None:
    save_json(
        path,
        [{"im_id": t.im_id, "inst_count": t.inst_count, "obj_id": t.obj_id, "scene_id": t.scene_id} for t in targets],
    )

"""Refine the objects of one image without a BOP folder (`scflow refine --image`): an image, a camera, meshes
and initial poses in small JSON files, the way HappyPose's example folders hold them.

File formats (all poses model -> camera, OpenCV camera: x right, y down, z forward):

- camera: a JSON file `{"K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], "resolution": [H, W]}` (HappyPose's
  camera_data.json; "resolution" is optional and, when given, must be the image's size; BOP's flat
  "cam_K" of 9 numbers is accepted too), or the string "fx,fy,cx,cy" (pixels).
- initial poses: a JSON list with one entry per object instance, each with its mesh's "label" and either
  "R" (3x3 rows) and "t" (3 numbers, MILLIMETRES), or HappyPose's "TWO": [[qx, qy, qz, qw], [x, y, z]]
  (quaternion in HappyPose's x, y, z, w order, translation in METRES, as HappyPose writes it). Other keys
  are ignored. A label may appear several times (several instances of one object).
- output: the same list, each entry {"label", "R", "t" (mm), "R_init", "t_init" (mm), "TWO" (the refined
  pose in HappyPose's form: xyzw quaternion, metres), "confidence", "status"}; status is "refined" or
  "unchanged: <reason>" for an initial pose that cannot be refined (behind the camera, outside the image,
  a few pixels), which is then written unchanged.

`refine_image` is the library call; `make_refiner` builds the `Refiner` it uses (the objects get the
internal ids `object_ids` picks); `overlay` draws the contours picture.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from scflow.errors import BopFormatError, CheckpointError, InputError

ROT_TOLERANCE = 1e-3  # max |R R^T - I| (and |det R - 1| / 10), as for BOP results CSVs
METRES_MAX_Z = 5.0  # mm: an object this close to the camera means "t" was given in metres
MIN_DIAMETER_MM = 1.0  # a mesh smaller than this is in metres (the bound of mesh.validate_mesh)
TWO_MAX_Z = 100.0  # m: a HappyPose translation this far means it was given in millimetres


# ----------------------------------------------------------------------------------------------- camera


def _check_K(K, where: str) -> np.ndarray:
    """K must be 3x3 finite numbers [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0 (the rules of
    `bop.scene.check_intrinsics`, worded for 'K')."""
    try:
        K = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError):
        raise BopFormatError(where, "'K' must be 3x3 numbers") from None
    if K.size != 9:
        raise BopFormatError(where, f"'K' must be 3x3 numbers, got {K.size}")
    K = K.reshape(3, 3)
    if not np.all(np.isfinite(K)):
        raise BopFormatError(where, "'K' has NaN or infinite values")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise BopFormatError(
            where, f"'K' has non-positive focal lengths (fx {K[0, 0]:g}, fy {K[1, 1]:g}): they must be > 0 (pixels)"
        )
    tol = 1e-6 * max(abs(K[0, 0]), abs(K[1, 1]), 1.0)
    if abs(K[1, 0]) > tol or abs(K[2, 0]) > 1e-9 or abs(K[2, 1]) > 1e-9 or abs(K[2, 2] - 1.0) > 1e-9:
        raise BopFormatError(
            where,
            "'K' is not a pinhole matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] "
            f"(rows 2-3 are {K[1].tolist()}, {K[2].tolist()}): transposed?",
        )
    return K


def parse_camera(spec: str, image_hw: tuple[int, int] | None = None) -> np.ndarray:
    """K (3,3) float64 from a camera JSON file or the string "fx,fy,cx,cy" (see the module docstring).

    image_hw (H, W): when given, the JSON's "resolution" [H, W] must match it, and the principal point
    must lie inside the image (`bop.scene.validate_camera`). Raises BopFormatError / InputError naming the
    file (or --camera) and the problem."""
    from scflow.bop.jsonio import load_json

    spec = str(spec)
    path = Path(spec)
    parts = spec.split(",")
    if len(parts) == 4 and not path.is_file():
        where = f"--camera {spec}"
        try:
            fx, fy, cx, cy = (float(p) for p in parts)
        except ValueError:
            raise InputError(where, "expected 'fx,fy,cx,cy' (4 numbers, pixels) or a camera JSON file") from None
        K = _check_K([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], where)
    else:
        if not path.is_file():
            raise InputError(spec, "camera file not found (give a JSON file or 'fx,fy,cx,cy')")
        where = str(path)
        data = load_json(path, keys_to_int=False)
        if not isinstance(data, dict) or ("K" not in data and "cam_K" not in data):
            raise BopFormatError(where, "expected an object with 'K': [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]")
        K = _check_K(data["K"] if "K" in data else data["cam_K"], where)
        res = data.get("resolution")
        if res is not None:
            try:
                hw = [int(v) for v in np.asarray(res, dtype=np.float64).reshape(-1)]
            except (TypeError, ValueError):
                hw = []
            if len(hw) != 2 or min(hw) <= 0:
                raise BopFormatError(where, f"'resolution' must be [H, W] (two positive integers), got {res}")
            if image_hw is not None and tuple(hw) != tuple(image_hw):
                raise BopFormatError(
                    where, f"'resolution' is [H, W] = {hw} but the image is {image_hw[0]}x{image_hw[1]} (H x W)"
                )
    if image_hw is not None:  # the rule of bop.scene.validate_camera: K of another image size is caught
        H, W = int(image_hw[0]), int(image_hw[1])
        cx, cy = float(K[0, 2]), float(K[1, 2])
        if not (0.0 <= cx < W and 0.0 <= cy < H) or abs(cx / W - 0.5) > 0.4:
            raise BopFormatError(
                where,
                f"principal point ({cx:g}, {cy:g}) is outside or at the border of the "
                f"{W}x{H} image: K does not match the image size",
            )
    return K


# ----------------------------------------------------------------------------------------------- meshes


def parse_mesh_spec(spec: str) -> tuple[str, Path]:
    """'mug.ply' -> ('mug', Path('mug.ply')); 'mug=path/to/mesh.obj' -> ('mug', Path(...)). A spec that is
    an existing file is always a path (even with '=' in its name)."""
    spec = str(spec)
    if "=" in spec and not Path(spec).is_file():
        label, path = spec.split("=", 1)
        if not label.strip() or not path:
            raise InputError(f"--mesh {spec}", "expected PATH or LABEL=PATH")
        return label.strip(), Path(path)
    return Path(spec).stem, Path(spec)


def load_meshes(specs: Sequence[str]) -> dict:
    """{label: Mesh (mm)} from --mesh specs, in order. Each file goes through `mesh.load_mesh` (MeshError
    naming it when missing, unreadable, degenerate, or in metres: diameter < 1, with the command that
    converts it); a label given twice is an InputError."""
    from scflow.errors import MeshError
    from scflow.mesh import load_mesh

    if not specs:
        raise InputError("--mesh", "give at least one mesh: --mesh [LABEL=]PATH")
    meshes: dict = {}
    for spec in specs:
        label, path = parse_mesh_spec(spec)
        if label in meshes:
            raise InputError(f"--mesh {spec}", f"label '{label}' is given twice; name them: --mesh LABEL=PATH")
        mesh = load_mesh(path, allow_metres=True)  # every other check of load_mesh applies
        if mesh.diameter < MIN_DIAMETER_MM:  # load_mesh's own unit check, with a hint for this command
            raise MeshError(
                str(path),
                f"diameter is {mesh.diameter:.4g}: the mesh looks like it is in metres; "
                f"meshes must be in millimetres: convert it with 'scflow models import {path} --out DIR "
                f"--scale 1000' and give --mesh {label}=DIR/obj_000001.ply",
            )
        meshes[label] = mesh
    return meshes


# ---------------------------------------------------------------------------------------- initial poses


def check_rotation(R: np.ndarray, where: str, tol: float = ROT_TOLERANCE) -> np.ndarray:
    """R (3,3) must be finite, orthonormal and of determinant +1 (within tol); -> R."""
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    if err > tol:
        raise BopFormatError(where, f"'R' is not a rotation: not orthonormal (max |R R^T - I| = {err:.3g})")
    det = float(np.linalg.det(R))
    if abs(det - 1.0) > 10 * tol:
        raise BopFormatError(where, f"'R' is not a rotation: determinant {det:.4g}, not +1 (a reflection?)")
    return R


def quaternion_xyzw_to_matrix(q) -> np.ndarray:
    """Unit quaternion [x, y, z, w] (normalised here; HappyPose's order) -> R (3,3) float64."""
    x, y, z, w = (float(v) for v in np.asarray(q, dtype=np.float64).reshape(4) / np.linalg.norm(q))
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quaternion_xyzw(R: np.ndarray) -> list[float]:
    """R (3,3) -> unit quaternion [x, y, z, w] with w >= 0 (HappyPose's order)."""
    import torch

    from scflow.geometry import matrix_to_quaternion

    w, x, y, z = matrix_to_quaternion(torch.as_tensor(np.asarray(R, dtype=np.float64)).reshape(1, 3, 3))[0].tolist()
    return [x, y, z, w]


def _entry_pose(e: dict, where: str) -> tuple[np.ndarray, np.ndarray]:
    from scflow.bop.jsonio import numbers

    has_rt, has_two = "R" in e or "t" in e, "TWO" in e
    if has_rt and has_two:
        raise BopFormatError(where, "give either 'R' and 't' (mm) or 'TWO' (quaternion xyzw, metres), not both")
    if has_two:
        two = e["TWO"]
        if not isinstance(two, (list, tuple)) or len(two) != 2:
            raise BopFormatError(where, "'TWO' must be [[qx, qy, qz, qw], [x, y, z]] (translation in metres)")
        q = numbers(two[0], 4, where, "TWO quaternion [qx, qy, qz, qw]")
        if np.linalg.norm(q) < 1e-6:
            raise BopFormatError(where, "'TWO' quaternion is zero")
        t_m = numbers(two[1], 3, where, "TWO translation [x, y, z] (metres)")
        if t_m[2] > TWO_MAX_Z:
            raise BopFormatError(
                where,
                f"'TWO' translation z = {t_m[2]:g} m: looks like millimetres; "
                "TWO's translation is in metres (or give 't' in mm)",
            )
        return quaternion_xyzw_to_matrix(q), t_m * 1000.0
    if "R" not in e or "t" not in e:
        raise BopFormatError(where, "needs 'R' (3x3) and 't' (mm), or 'TWO' ([[qx, qy, qz, qw], [x, y, z]] in metres)")
    R = check_rotation(numbers(e["R"], 9, where, "R"), where)
    t = numbers(e["t"], 3, where, "t")
    if 0.0 < t[2] < METRES_MAX_Z:
        raise BopFormatError(
            where,
            f"'t' has z = {t[2]:g} mm: looks like metres; 't' is in millimetres "
            "(multiply by 1000, or give HappyPose's 'TWO', whose translation is in metres)",
        )
    return R, t


def load_initial_poses(path: str | os.PathLike, labels: Sequence[str] | None = None) -> list[dict]:
    """INIT.json -> [{"label": str, "R": (3,3) float64, "t": (3,) float64 mm}], in file order.

    Each entry needs "label" and either "R"/"t" (mm) or "TWO" (quaternion xyzw, metres: converted). R must
    be a rotation, t finite with z > 0; with `labels`, every label must be one of them. Raises
    BopFormatError / InputError naming the file, the entry and the problem."""
    from scflow.bop.jsonio import load_json

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "initial-pose JSON not found")
    data = load_json(path, keys_to_int=False)
    if not isinstance(data, list):
        raise BopFormatError(str(path), 'expected a list of objects [{"label": ..., "R": ..., "t": ...}, ...]')
    if not data:
        raise BopFormatError(str(path), "holds no objects")
    out = []
    for i, e in enumerate(data):
        where = f"{path}: entry {i + 1}"
        if not isinstance(e, dict):
            raise BopFormatError(where, f"expected an object with 'label', got {type(e).__name__}")
        label = e.get("label")
        if not isinstance(label, str) or not label:
            raise BopFormatError(where, "missing 'label' (the mesh's label, e.g. its file name without extension)")
        where = f"{path}: entry {i + 1} ('{label}')"
        if labels is not None and label not in labels:
            raise InputError(where, f"unknown label '{label}': no --mesh has it (meshes: {', '.join(labels)})")
        R, t = _entry_pose(e, where)
        if not t[2] > 0:
            raise BopFormatError(
                where, f"translation z = {t[2]:g} mm: the object must be in front of the camera (z > 0)"
            )
        out.append({"label": label, "R": R, "t": t})
    return out


# ------------------------------------------------------------------------------------------- refinement


def object_ids(trained_ids: Sequence[int], labels: Sequence[str]) -> dict[str, int]:
    """{label: internal obj id}: consecutive ids after the largest id the checkpoint was trained on, so a
    class-agnostic checkpoint refines them as novel objects and no trained object's diameter record (the
    mismatch warning of `Refiner.check_objects`) applies."""
    base = max([int(o) for o in trained_ids] or [0])
    return {label: base + 1 + k for k, label in enumerate(labels)}


def make_refiner(checkpoint: str | os.PathLike = "demo", meshes: Mapping | None = None, device="auto", **kw):
    """A `Refiner` for the meshes {label: Mesh} -> (refiner, {label: internal obj id}).

    The checkpoint must be class-agnostic (the default of `scflow train`; the shipped demo refiner): a
    per-class one has a pose head per trained object id and cannot take meshes by label. kw: Refiner's
    (iters, cycles, batch_size, memory_budget_mb, precision, channels_last, compile, renderer,
    polish)."""
    from scflow.checkpoint import load_model_for_inference
    from scflow.refine import Refiner
    from scflow.runtime import resolve_device

    dev = resolve_device(device)
    model, cfg, meta = load_model_for_inference(checkpoint, dev)
    if not getattr(cfg, "class_agnostic", False):
        raise CheckpointError(
            checkpoint,
            "is a per-class checkpoint (one pose head per trained object id); "
            "refining one image by mesh labels needs a class-agnostic one (scflow train's "
            "default, the shipped demo refiner); use the BOP path with your ids instead",
        )
    # The trained ids as Refiner.object_ids reads them (the checkpoint's record, else the model config's).
    trained = (meta.get("object_ids") if meta is not None else None) or getattr(cfg, "object_ids", ()) or ()
    ids = object_ids(trained, list(meshes or {}))
    by_id = {ids[label]: m for label, m in (meshes or {}).items()}
    refiner = Refiner(model, cfg, meta, by_id, device=dev, name=str(checkpoint), **kw)
    assert not set(ids.values()) & set(refiner.object_ids)
    return refiner, ids


def refine_image(
    image: np.ndarray,
    K: np.ndarray,
    meshes: Mapping,
    initial: Sequence[dict],
    checkpoint: str | os.PathLike = "demo",
    refiner=None,
    ids: Mapping[str, int] | None = None,
    **kw,
) -> list[dict]:
    """Refine the initial poses of the objects in one image.

    image (H,W,3) uint8 RGB; K (3,3) pixels (OpenCV); meshes {label: Mesh in mm}; initial: one dict per
    instance {"label", "R" (3,3), "t" (3,) mm}, model -> camera (as `load_initial_poses` returns).
    checkpoint: a checkpoint path or shipped name (class-agnostic; default the demo refiner); or pass a
    `refiner` and its `ids` from `make_refiner` (kw then unused), else kw go to `make_refiner` (device,
    iters, cycles, batch_size, precision, ...).

    Returns one dict per instance, in input order: {"label", "R" (3,3) float64, "t" (3,) mm, "R_init",
    "t_init", "confidence" (float in [0,1], 0 when unchanged), "status": "refined" | "unchanged: <reason>",
    "iter_poses": (iters*cycles, 4, 4) float64 poses after each iteration}. Unusable initial poses (behind
    the camera, outside the image, < 100 px) are returned unchanged with the reason."""
    if refiner is None:
        refiner, ids = make_refiner(checkpoint, meshes, **kw)
    elif ids is None:
        raise InputError("refine_image", "pass the ids make_refiner returned along with its refiner")
    for j, e in enumerate(initial):
        if e["label"] not in ids:
            raise InputError(f"initial pose {j + 1}", f"unknown label '{e['label']}' (meshes: {', '.join(ids)})")
    T = np.tile(np.eye(4), (len(initial), 1, 1))
    for j, e in enumerate(initial):
        T[j, :3, :3] = np.asarray(e["R"], dtype=np.float64).reshape(3, 3)
        T[j, :3, 3] = np.asarray(e["t"], dtype=np.float64).reshape(3)
    res = refiner.refine(image, np.asarray(K, dtype=np.float64), [ids[e["label"]] for e in initial], T)
    out = []
    for j, e in enumerate(initial):
        Tj = res.poses[j].numpy()
        reason = res.reasons[j]
        out.append(
            {
                "label": e["label"],
                "R": Tj[:3, :3].copy(),
                "t": Tj[:3, 3].copy(),
                "R_init": T[j, :3, :3].copy(),
                "t_init": T[j, :3, 3].copy(),
                "confidence": float(res.confidence[j]),
                "status": "refined" if reason is None else f"unchanged: {reason}",
                "iter_poses": np.stack([p[j].numpy() for p in res.iter_poses]),
            }
        )
    return out


def results_json(results: Sequence[dict]) -> list[dict]:
    """`refine_image`'s results as JSON-ready dicts (lists of floats; iter_poses dropped; "TWO" added)."""
    out = []
    for r in results:
        R, t = np.asarray(r["R"], dtype=np.float64), np.asarray(r["t"], dtype=np.float64)
        out.append(
            {
                "label": r["label"],
                "R": R.tolist(),
                "t": t.tolist(),
                "R_init": np.asarray(r["R_init"], dtype=np.float64).tolist(),
                "t_init": np.asarray(r["t_init"], dtype=np.float64).tolist(),
                "TWO": [matrix_to_quaternion_xyzw(R), (t / 1000.0).tolist()],
                "confidence": round(float(r["confidence"]), 6),
                "status": r["status"],
            }
        )
    return out


def overlay(
    renderer, image: np.ndarray, K: np.ndarray, ids: Mapping[str, int], results: Sequence[dict], thickness: int = 2
) -> np.ndarray:
    """(H,W,3) uint8: the image with each instance's contour at its initial pose (red) and refined pose
    (green). renderer: one holding the meshes under `ids` (the refiner's, after `refine_image`)."""
    import torch

    from scflow.visualize import refinement_figure

    n = len(results)
    T0, T1 = np.tile(np.eye(4), (n, 1, 1)), np.tile(np.eye(4), (n, 1, 1))
    for j, r in enumerate(results):
        T0[j, :3, :3], T0[j, :3, 3] = r["R_init"], r["t_init"]
        T1[j, :3, :3], T1[j, :3, 3] = r["R"], r["t"]
    return refinement_figure(
        renderer,
        image,
        K,
        [ids[r["label"]] for r in results],
        torch.from_numpy(T0),
        torch.from_numpy(T1),
        thickness=thickness,
    )

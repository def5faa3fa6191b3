"""Read a BOP dataset folder: `BopDataset(root).split("test")` -> `BopSplit` with per-image access.

File paths are built only from validated ids and fixed templates, and checked to stay inside the root,
so a split name or id can never point outside the dataset."""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from scflow.bop import images
from scflow.bop.models import ModelInfo, load_models_info
from scflow.bop.jsonio import load_json
from scflow.bop.scene import (
    Target,
    load_scene_camera,
    load_scene_gt,
    load_scene_gt_info,
    load_test_targets,
    validate_camera,
)
from scflow.errors import BopFormatError, InputError

PIXEL_CONVENTIONS = ("opencv", "corner")
SETTINGS_FILE = "scflow.json"  # optional, in the dataset root: {"pixel_convention": ...}
_SCENE_RE = re.compile(r"^\d{6}$")
_SPLIT_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
RGB_DIRS = ("rgb", "gray")
RGB_EXTS = (".png", ".jpg", ".jpeg", ".tif")
DEPTH_EXTS = (".png", ".tif", ".tiff")


def opencv_intrinsics(K: np.ndarray, convention: str = "opencv") -> np.ndarray:
    """K of an image in pixel `convention` -> the K of the same camera in OpenCV's convention (integer
    coordinates are pixel centres), the one every scflow stage uses (docs/bop.md, "Pixel convention").

    "opencv": K unchanged (a copy). "corner" (origin at the top-left pixel's corner: the BOP toolkit's
    renderer, BlenderProc's PBR images): the principal point (cx, cy) is the OpenCV point
    (cx - 0.5, cy - 0.5), so a point on the optical axis lands there."""
    if convention not in PIXEL_CONVENTIONS:
        raise InputError("pixel_convention", f"must be one of {', '.join(PIXEL_CONVENTIONS)}, got {convention!r}")
    K = np.array(K, dtype=np.float64).reshape(3, 3)
    if convention == "corner":
        K[0, 2] -= 0.5
        K[1, 2] -= 0.5
    return K


def _convention_spec(value, where: str, error=InputError):
    """A pixel_convention setting: one convention for every split, or {split name: convention} (splits
    not named: "opencv")."""
    if isinstance(value, str) and value in PIXEL_CONVENTIONS:
        return value
    if isinstance(value, dict) and all(isinstance(k, str) and v in PIXEL_CONVENTIONS for k, v in value.items()):
        return dict(value)
    raise error(
        where,
        f"pixel_convention must be one of {', '.join(map(repr, PIXEL_CONVENTIONS))} or a "
        f"{{split name: convention}} mapping, got {value!r}",
    )


@dataclass
class GtInstance:
    obj_id: int
    R: np.ndarray  # (3,3) float64 model -> camera
    t: np.ndarray  # (3,) float64 mm
    gt_id: int = 0  # position in scene_gt.json (used in mask file names)


def _inside(root: Path, path: Path) -> Path:
    """`path` if it stays under `root` lexically (symlinked sub-folders are allowed)."""
    norm = Path(os.path.normpath(path))
    try:
        norm.relative_to(Path(os.path.normpath(root)))
    except ValueError:
        raise BopFormatError(str(path), f"path leaves the dataset root {root}") from None
    return norm


def _check_id(value, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0 or value > 999999:
        raise BopFormatError(what, f"id must be an integer 0..999999, got {value!r}")
    return int(value)


class BopDataset:
    """A BOP dataset root (`models/`, split folders, `test_targets_bop19.json`).

    pixel_convention: the convention of the images' K (docs/bop.md, "Pixel convention"): "opencv" or
    "corner" for every split, or {split name: convention} (splits not named: "opencv"). None reads it from
    the optional `scflow.json` in the root (`{"pixel_convention": ...}`, same values), else "opencv".
    `BopSplit.camera` returns K converted to OpenCV's convention, so every later stage uses that one."""

    def __init__(
        self,
        root: str | os.PathLike,
        models_subdir: str = "models",
        pixel_convention: str | dict[str, str] | None = None,
    ):
        self.root = Path(os.path.abspath(root))
        if not self.root.is_dir():
            raise BopFormatError(str(self.root), "dataset folder not found")
        if not _SPLIT_RE.match(models_subdir):
            raise BopFormatError(models_subdir, "models folder name must be a plain folder name")
        self.models_dir = _inside(self.root, self.root / models_subdir)
        if pixel_convention is None:
            self._pixel_convention = self._settings().get("pixel_convention", "opencv")
        else:
            self._pixel_convention = _convention_spec(pixel_convention, "pixel_convention")

    def _settings(self) -> dict:
        """The optional ROOT/scflow.json, checked: a JSON object whose only key is "pixel_convention"."""
        p = self.root / SETTINGS_FILE
        if not p.is_file():
            return {}
        data = load_json(p, keys_to_int=False)
        if not isinstance(data, dict):
            raise BopFormatError(str(p), 'must hold a JSON object such as {"pixel_convention": "corner"}')
        unknown = sorted(set(data) - {"pixel_convention"})
        if unknown:
            raise BopFormatError(str(p), f"unknown key(s) {', '.join(map(repr, unknown))} (known: 'pixel_convention')")
        if "pixel_convention" in data:
            data["pixel_convention"] = _convention_spec(data["pixel_convention"], str(p), BopFormatError)
        return data

    def pixel_convention(self, split: str) -> str:
        """The pixel convention of split `split`'s images: "opencv" or "corner"."""
        spec = self._pixel_convention
        return spec if isinstance(spec, str) else spec.get(split, "opencv")

    @cached_property
    def models_info(self) -> dict[int, ModelInfo]:
        return load_models_info(self.models_dir / "models_info.json")

    @cached_property
    def image_size(self) -> tuple[int, int] | None:
        """(width, height) from the root camera.json when it has them (every image must be that size)."""
        p = self.root / "camera.json"
        if not p.is_file():
            return None
        data = load_json(p)
        if not isinstance(data, dict) or "width" not in data or "height" not in data:
            return None
        w, h = data["width"], data["height"]
        if (
            isinstance(w, bool)
            or isinstance(h, bool)
            or not isinstance(w, int)
            or not isinstance(h, int)
            or w < 1
            or h < 1
        ):
            raise BopFormatError(str(p), f"'width'/'height' must be positive integers, got {w!r}, {h!r}")
        return w, h

    @property
    def targets_path(self) -> Path:
        return self.root / "test_targets_bop19.json"

    def split_names(self) -> list[str]:
        return sorted(
            p.name
            for p in self.root.iterdir()
            if p.is_dir() and any(_SCENE_RE.match(c.name) for c in p.iterdir() if c.is_dir())
        )

    def split(self, name: str) -> "BopSplit":
        if not isinstance(name, str) or not _SPLIT_RE.match(name) or ".." in name:
            raise BopFormatError(str(name), "split name must be a plain folder name such as 'test' or 'train_pbr'")
        path = _inside(self.root, self.root / name)
        if not path.is_dir():
            avail = ", ".join(self.split_names()) or "none"
            raise BopFormatError(str(path), f"split '{name}' not found (splits here: {avail})")
        split = BopSplit(self, name, path)
        if not split.scene_ids:
            raise BopFormatError(str(path), f"split '{name}' is empty: no scene folders (000000/, ...)")
        return split


class BopSplit:
    """One split folder of scenes `{scene_id:06d}/` with scene_camera.json and optionally GT files."""

    def __init__(self, dataset: BopDataset, name: str, path: Path):
        self.dataset, self.name, self.path = dataset, name, path
        self.pixel_convention = dataset.pixel_convention(name)
        self._json: dict[tuple[int, str], dict] = {}

    def __repr__(self) -> str:
        return f"BopSplit({str(self.path)!r})"

    @cached_property
    def scene_ids(self) -> list[int]:
        return sorted(int(p.name) for p in self.path.iterdir() if p.is_dir() and _SCENE_RE.match(p.name))

    def scene_dir(self, scene_id: int) -> Path:
        sid = _check_id(scene_id, f"{self.path}: scene")
        d = _inside(self.dataset.root, self.path / f"{sid:06d}")
        if not d.is_dir():
            raise BopFormatError(str(d), f"scene {sid} not found in split '{self.name}'")
        return d

    def _load(self, scene_id: int, fname: str, loader) -> dict:
        key = (int(scene_id), fname)
        if key not in self._json:
            path = self.scene_dir(scene_id) / fname
            if not path.is_file():
                raise BopFormatError(str(path), f"{fname} not found")
            self._json[key] = loader(path)
        return self._json[key]

    def has_gt(self, scene_id: int) -> bool:
        return (self.scene_dir(scene_id) / "scene_gt.json").is_file()

    def scene_camera(self, scene_id: int) -> dict[int, dict]:
        return self._load(scene_id, "scene_camera.json", load_scene_camera)

    def scene_gt(self, scene_id: int) -> dict[int, list[dict]]:
        return self._load(scene_id, "scene_gt.json", load_scene_gt)

    def scene_gt_info(self, scene_id: int) -> dict[int, list[dict]]:
        return self._load(scene_id, "scene_gt_info.json", load_scene_gt_info)

    def image_ids(self, scene_id: int) -> list[int]:
        return sorted(self.scene_camera(scene_id))

    def _entry(self, table: dict, scene_id: int, im_id: int, fname: str):
        im = _check_id(im_id, f"{self.path}: image")
        if im not in table:
            raise BopFormatError(str(self.scene_dir(scene_id) / fname), f"no entry for image {im}")
        return table[im]

    def camera(self, scene_id: int, im_id: int) -> tuple[np.ndarray, float | None]:
        """(K (3,3) float64, depth_scale) of one image; depth_scale is None when scene_camera.json has
        none (RGB-only data: `depth()` then raises instead of guessing a scale).

        K is in OpenCV's pixel convention: the stored `cam_K` for an "opencv" split, and for a "corner"
        split with (cx, cy) moved by -0.5 px (`opencv_intrinsics`; docs/bop.md, "Pixel convention").
        `scene_camera()` gives the stored values."""
        cam = self._entry(self.scene_camera(scene_id), scene_id, im_id, "scene_camera.json")
        scale = cam.get("depth_scale")
        return opencv_intrinsics(cam["cam_K"], self.pixel_convention), None if scale is None else float(scale)

    def _check_size(self, scene_id: int, im_id: int, img: np.ndarray, path: Path) -> None:
        """The image must have camera.json's size (when given) and fit its K (principal point inside)."""
        h, w = img.shape[:2]
        size = self.dataset.image_size
        if size is not None and (w, h) != size:
            raise BopFormatError(
                str(path), f"image is {w}x{h} but {self.dataset.root / 'camera.json'} says {size[0]}x{size[1]}"
            )
        cams = self.scene_camera(scene_id)
        if int(im_id) in cams:
            validate_camera(
                cams[int(im_id)]["cam_K"],
                w,
                h,
                f"{self.scene_dir(scene_id) / 'scene_camera.json'}: im {int(im_id)} (image {w}x{h})",
            )

    def gt(self, scene_id: int, im_id: int) -> list[GtInstance]:
        insts = self._entry(self.scene_gt(scene_id), scene_id, im_id, "scene_gt.json")
        return [GtInstance(e["obj_id"], e["cam_R_m2c"].copy(), e["cam_t_m2c"].copy(), i) for i, e in enumerate(insts)]

    def gt_info(self, scene_id: int, im_id: int) -> list[dict]:
        info = self._entry(self.scene_gt_info(scene_id), scene_id, im_id, "scene_gt_info.json")
        n_gt = len(self.scene_gt(scene_id).get(int(im_id), info)) if self.has_gt(scene_id) else len(info)
        if len(info) != n_gt:
            raise BopFormatError(
                str(self.scene_dir(scene_id) / "scene_gt_info.json"),
                f"image {im_id} has {len(info)} entries but scene_gt.json has {n_gt}",
            )
        return info

    def _find(self, scene_id: int, dirs, stem: str, exts) -> Path:
        sdir = self.scene_dir(scene_id)
        for d in dirs:
            for ext in exts:
                p = sdir / d / (stem + ext)
                if p.is_file():
                    return p
        tried = (
            f" (also tried {', '.join(f'{d}/*{e}' for d in dirs for e in exts)})" if len(dirs) * len(exts) > 1 else ""
        )
        raise BopFormatError(str(sdir / dirs[0] / (stem + exts[0])), f"image file not found{tried}")

    def rgb_path(self, scene_id: int, im_id: int) -> Path:
        return self._find(scene_id, RGB_DIRS, f"{_check_id(im_id, 'image'):06d}", RGB_EXTS)

    def rgb(self, scene_id: int, im_id: int) -> np.ndarray:
        """(H,W,3) uint8 RGB (gray images repeated to 3 channels); its size is checked against
        camera.json and the image's K (BopFormatError naming the file otherwise)."""
        path = self.rgb_path(scene_id, im_id)
        img = images.read_rgb(path)
        self._check_size(scene_id, im_id, img, path)
        return img

    def depth(self, scene_id: int, im_id: int) -> np.ndarray:
        """(H,W) float32 mm (raw PNG values times the image's depth_scale)."""
        _, scale = self.camera(scene_id, im_id)
        if scale is None:
            raise BopFormatError(
                f"{self.scene_dir(scene_id) / 'scene_camera.json'}: im {int(im_id)}",
                "missing 'depth_scale' (needed to read the depth image)",
            )
        p = self._find(scene_id, ("depth",), f"{_check_id(im_id, 'image'):06d}", DEPTH_EXTS)
        depth = images.read_depth(p, scale)
        self._check_size(scene_id, im_id, depth, p)
        return depth

    def _mask(self, sub: str, scene_id: int, im_id: int, gt_id: int) -> np.ndarray:
        stem = f"{_check_id(im_id, 'image'):06d}_{_check_id(gt_id, 'gt'):06d}"
        return images.read_mask(self._find(scene_id, (sub,), stem, (".png",)))

    def mask(self, scene_id: int, im_id: int, gt_id: int) -> np.ndarray:
        """(H,W) bool full silhouette of GT instance gt_id."""
        return self._mask("mask", scene_id, im_id, gt_id)

    def mask_visib(self, scene_id: int, im_id: int, gt_id: int) -> np.ndarray:
        """(H,W) bool visible part of GT instance gt_id."""
        return self._mask("mask_visib", scene_id, im_id, gt_id)

    def targets(self) -> list[Target]:
        """test_targets_bop19.json (for test splits, when present) restricted to this split's scenes,
        else one target per (scene, image, object) with inst_count = number of GT instances of it."""
        tpath = self.dataset.targets_path
        if self.name.startswith("test") and tpath.is_file():
            scenes = set(self.scene_ids)
            return [t for t in load_test_targets(tpath) if t.scene_id in scenes]
        out = []
        for sid in self.scene_ids:
            if not self.has_gt(sid):
                raise BopFormatError(
                    str(self.scene_dir(sid) / "scene_gt.json"),
                    f"not found, and there is no {tpath.name} to list the targets",
                )
            for im_id, insts in sorted(self.scene_gt(sid).items()):
                counts: dict[int, int] = {}
                for e in insts:
                    counts[e["obj_id"]] = counts.get(e["obj_id"], 0) + 1
                out += [Target(sid, im_id, obj, n) for obj, n in sorted(counts.items())]
        return out

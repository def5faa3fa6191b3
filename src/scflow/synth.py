"""Synthetic BOP data (`scflow synth`): a resumable BOP split of images from `scflow.synth_scene`.

Every image draws from its own generator seeded by (seed, image index), so output is byte-identical for a
seed and an interrupted run resumes at the first unfinished image without touching finished ones. Scenes of up
to 1000 images; their JSONs are flushed (atomically) every FLUSH_EVERY images.
"""

from __future__ import annotations

import json
import re
import shutil
import sys
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scflow.backgrounds import ImageBackgrounds
from scflow.errors import InputError
from scflow.synth_scene import (
    SceneObject,
    SynthImage,
    default_K,
    distance_factor,
    fit_warnings,
    noise_bank,
    render_image,
)

IMAGES_PER_SCENE = 1000
DEPTH_SCALE = 0.1  # mm per depth unit: 0.1 mm resolution up to 6.5 m, like BOP's PBR data
FLUSH_EVERY = 25  # images between scene-JSON flushes (what an interruption can cost)
SYNTH_VERSION = 1
MAX_PENDING = 3  # images handed to the writer threads and not yet on disk (keeps memory flat)


@dataclass
class SynthSummary:
    out_dir: Path
    split: str
    n_images: int
    n_written: int
    n_skipped: int
    seconds: float
    n_scenes: int = 0
    images_per_s: float = 0.0


def _scene_gt_entry(ob: SceneObject) -> dict:
    return {"cam_R_m2c": ob.T[:3, :3], "cam_t_m2c": ob.T[:3, 3], "obj_id": ob.obj_id}


def _write_image(split_dir: Path, scene_id: int, im_id: int, im: SynthImage) -> None:
    from scflow.bop import images

    sdir = split_dir / f"{scene_id:06d}"
    for gt_id in range(len(im.objects)):
        images.write_mask(sdir / "mask" / f"{im_id:06d}_{gt_id:06d}.png", im.masks[gt_id])
        images.write_mask(sdir / "mask_visib" / f"{im_id:06d}_{gt_id:06d}.png", im.masks_visib[gt_id])
    images.write_depth(sdir / "depth" / f"{im_id:06d}.png", im.depth, DEPTH_SCALE)
    images.write_rgb(sdir / "rgb" / f"{im_id:06d}.png", im.rgb)  # last: its presence marks the image done


class _SceneState:
    """The three scene JSONs of one scene, loaded for resuming and flushed atomically."""

    def __init__(self, sdir: Path):
        from scflow.bop import scene

        self.sdir = sdir
        self.cam, self.gt, self.info = {}, {}, {}
        if (sdir / "scene_gt.json").exists():
            self.cam = scene.load_scene_camera(sdir / "scene_camera.json")
            self.gt = scene.load_scene_gt(sdir / "scene_gt.json")
            self.info = scene.load_scene_gt_info(sdir / "scene_gt_info.json")
        self.dirty = False

    def done(self, im_id: int) -> bool:
        return im_id in self.gt and im_id in self.info and (self.sdir / "rgb" / f"{im_id:06d}.png").exists()

    def add(self, im_id: int, K: np.ndarray, im: SynthImage) -> None:
        self.cam[im_id] = {"cam_K": K, "depth_scale": DEPTH_SCALE}
        self.gt[im_id] = [_scene_gt_entry(o) for o in im.objects]
        self.info[im_id] = im.gt_info
        self.dirty = True

    def flush(self) -> None:
        from scflow.bop import scene

        if not self.dirty:
            return
        # scene_gt last: its entries are the list of finished images.
        scene.save_scene_camera(self.sdir / "scene_camera.json", self.cam)
        scene.save_scene_gt_info(self.sdir / "scene_gt_info.json", self.info)
        scene.save_scene_gt(self.sdir / "scene_gt.json", self.gt)
        self.dirty = False


def write_test_targets(out_dir: Path, split: str, min_visib: float = 0.1) -> int:
    """test_targets_bop19.json at the dataset root: per image and object, the instances visible >= 10%."""
    from scflow.bop import scene

    targets = []
    for sdir in sorted(p for p in (out_dir / split).iterdir() if p.is_dir() and re.fullmatch(r"\d{6}", p.name)):
        if not (sdir / "scene_gt.json").exists():
            continue
        gt = scene.load_scene_gt(sdir / "scene_gt.json")
        info = scene.load_scene_gt_info(sdir / "scene_gt_info.json")
        for im_id in sorted(gt):
            counts: dict[int, int] = {}
            for g, gi in zip(gt[im_id], info[im_id]):
                if gi["visib_fract"] >= min_visib:
                    counts[g["obj_id"]] = counts.get(g["obj_id"], 0) + 1
            targets += [scene.Target(int(sdir.name), im_id, o, c) for o, c in sorted(counts.items())]
    scene.save_test_targets(out_dir / "test_targets_bop19.json", targets)
    return len(targets)


def _prepare_out_dir(models_dir: Path, out_dir: Path, split: str, config: dict) -> None:
    """Copy models/, write camera.json, and check that a folder being resumed used the same settings."""
    from scflow.io_utils import write_json_atomic

    out_models = out_dir / "models"
    if not out_models.exists():
        tmp = out_dir / ".models.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(models_dir, tmp)
        tmp.rename(out_models)
    elif out_models.resolve() != models_dir.resolve():
        a = json.loads((models_dir / "models_info.json").read_text())
        b = json.loads((out_models / "models_info.json").read_text())
        if a != b:
            raise InputError(str(out_models), f"holds other models than {models_dir}; use a new --out folder")
    cfg_path = out_dir / split / "synth_config.json"
    if cfg_path.exists():
        old = json.loads(cfg_path.read_text())
        diff = sorted(k for k in config if old.get(k) != config[k])
        if diff:
            raise InputError(
                str(cfg_path),
                f"this split was generated with other settings ({', '.join(diff)}); "
                "resume with the same settings or use a new --out folder",
            )
    else:
        write_json_atomic(cfg_path, config)
    cam_path = out_dir / "camera.json"
    if not cam_path.exists():
        K = np.asarray(config["cam_K"]).reshape(3, 3)
        write_json_atomic(
            cam_path,
            {
                "cx": K[0, 2],
                "cy": K[1, 2],
                "depth_scale": DEPTH_SCALE,
                "fx": K[0, 0],
                "fy": K[1, 1],
                "height": config["height"],
                "width": config["width"],
            },
        )


def _check_arguments(models_dir: Path, split: str, objects_per_image, n_images: int, width: int, height: int):
    """synthesize's arguments -> (min, max) objects per image; InputError naming the first bad one."""
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_\-]*", split):
        raise InputError("--split", f"{split!r} is not a plain folder name (letters, digits, _ and -)")
    lo, hi = int(objects_per_image[0]), int(objects_per_image[1])
    if not 1 <= lo <= hi:
        raise InputError("--objects-per-image", f"need 1 <= MIN <= MAX, got {lo}-{hi}")
    if n_images < 0 or width < 16 or height < 16:
        raise InputError("synth", f"need images >= 0 and size >= 16x16, got {n_images} images of {width}x{height}")
    if not (models_dir / "models_info.json").is_file():
        raise InputError(str(models_dir), "not a BOP models folder (no models_info.json)")
    return lo, hi


def synthesize(
    models_dir,
    out_dir,
    split: str = "train",
    n_images: int = 100,
    seed: int = 0,
    objects_per_image: tuple[int, int] = (3, 6),
    width: int = 640,
    height: int = 480,
    backgrounds_dir=None,
    progress: bool = True,
    backend: str = "gl",
    warn=None,
) -> SynthSummary:
    """Write (or resume) a BOP split `out_dir/split` of `n_images` synthetic images; -> SynthSummary.

    Images go to scenes 000000, 000001, ... of 1000 images each; test splits (name starting with "test")
    also get out_dir/test_targets_bop19.json. Memory stays flat in n_images; re-running with the same
    arguments skips finished images (same bytes as an uninterrupted run). Objects that cannot fit the
    camera distances (`fit_warnings`) are reported through `warn` (default: one line each on stderr).
    """
    from tqdm import tqdm

    from scflow.bop.models import load_models, load_models_info
    from scflow.render.base import create_renderer

    models_dir, out_dir = Path(models_dir), Path(out_dir)
    lo, hi = _check_arguments(models_dir, split, objects_per_image, n_images, width, height)
    infos = load_models_info(models_dir / "models_info.json")
    meshes = load_models(models_dir, sorted(infos))  # every object in models_info.json, each with its .ply
    backgrounds = ImageBackgrounds(backgrounds_dir) if backgrounds_dir else None
    K = default_K(width, height)
    for msg in fit_warnings({int(o): float(i.diameter) for o, i in infos.items()}, K, width, height):
        if warn is None:
            print(msg, file=sys.stderr, flush=True)
        else:
            warn(msg)
    config = {
        "version": SYNTH_VERSION,
        "seed": int(seed),
        "objects_per_image": [lo, hi],
        "width": int(width),
        "height": int(height),
        "cam_K": K.reshape(9).tolist(),
        "obj_ids": sorted(int(o) for o in infos),
        "backgrounds": str(Path(backgrounds_dir).resolve()) if backgrounds_dir else None,
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    _prepare_out_dir(models_dir, out_dir, split, config)

    radii = {int(o): float(np.linalg.norm(np.asarray(m.vertices, np.float64), axis=1).max()) for o, m in meshes.items()}
    renderer = None  # created on the first image that needs it: a fully resumed run renders nothing
    dist_factor = distance_factor(K, height, width)
    noise = None
    split_dir = out_dir / split
    t0 = time.perf_counter()
    n_written = n_skipped = 0
    state: _SceneState | None = None
    # PNG encoding and fsync release the GIL: a few writer threads overlap them with rendering. An image
    # enters the scene JSONs only once all its files are on disk.
    pool = ThreadPoolExecutor(max_workers=2)
    pending: deque = deque()

    def finish_one() -> None:
        nonlocal n_written
        fut, st, im_id, im = pending.popleft()
        fut.result()
        st.add(im_id, K, im)
        n_written += 1
        bar.update(1)

    bar = tqdm(total=n_images, desc=f"synth {split}", unit="img", disable=not progress)
    try:
        for idx in range(n_images):
            scene_id, im_id = divmod(idx, IMAGES_PER_SCENE)
            if state is None or state.sdir.name != f"{scene_id:06d}":
                while pending:
                    finish_one()
                if state is not None:
                    state.flush()
                state = _SceneState(split_dir / f"{scene_id:06d}")
            if state.done(im_id):
                n_skipped += 1
                bar.update(1)
                continue
            if renderer is None:
                renderer = create_renderer(backend)
                for o, m in meshes.items():
                    renderer.add_mesh(int(o), m)
                noise = noise_bank(seed, height, width)
            rng = np.random.default_rng([int(seed), idx])
            im = render_image(renderer, rng, radii, K, width, height, (lo, hi), backgrounds, dist_factor, noise)
            pending.append((pool.submit(_write_image, split_dir, scene_id, im_id, im), state, im_id, im))
            while len(pending) > MAX_PENDING:
                finish_one()
                if n_written % FLUSH_EVERY == 0:
                    state.flush()
        while pending:
            finish_one()
    finally:
        # Also on Ctrl-C or an error: record every image whose files made it to disk, so none is redone.
        for fut, st, im_id, im in pending:
            if fut.exception() is None:
                st.add(im_id, K, im)
        pool.shutdown(wait=True)
        if state is not None:
            state.flush()
        bar.close()
    if split.startswith("test"):
        write_test_targets(out_dir, split)
    secs = time.perf_counter() - t0
    return SynthSummary(
        out_dir,
        split,
        n_images,
        n_written,
        n_skipped,
        secs,
        n_scenes=(n_images + IMAGES_PER_SCENE - 1) // IMAGES_PER_SCENE,
        images_per_s=n_written / secs if secs > 0 and n_written else 0.0,
    )

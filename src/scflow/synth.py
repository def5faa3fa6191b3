"""Synthetic BOP data: several objects per image, occluding each other, on varied backgrounds.

Per image: sample a tabletop-like arrangement (uniform rotations, 300-1000 mm), render every object alone
in ONE batched call on a canvas large enough for the full silhouettes (BOP counts truncated pixels in
px_count_all), composite by nearest depth, then jitter light/colour and add noise and blur.
Every image draws from its own generator seeded by (seed, image index), so output is byte-identical for a
seed and an interrupted run resumes at the first unfinished image without touching finished ones.
"""

from __future__ import annotations

import json
import math
import re
import shutil
import sys
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from scflow.backgrounds import ImageBackgrounds, make_background
from scflow.errors import InputError

IMAGES_PER_SCENE = 1000
DEPTH_SCALE = 0.1  # mm per depth unit: 0.1 mm resolution up to 6.5 m, like BOP's PBR data
VISIB_DELTA_MM = 5.0  # BOP's delta for synthetic (PBR) data
Z_RANGE_MM = (300.0, 1000.0)
FLUSH_EVERY = 25  # images between scene-JSON flushes (what an interruption can cost)
SYNTH_VERSION = 1
MIN_SEPARATION = 0.85  # centre distance >= this x (r_i + r_j) of the bounding spheres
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


@dataclass
class SceneObject:
    """One placed instance: obj_id and pose T (4,4) float64 model -> camera, mm."""

    obj_id: int
    T: np.ndarray


@dataclass
class SynthImage:
    """One composed image: rgb (H,W,3) uint8, depth (H,W) float32 mm, masks/masks_visib (N,H,W) bool,
    objects (N), gt_info (N dicts as in scene_gt_info.json)."""

    rgb: np.ndarray
    depth: np.ndarray
    masks: np.ndarray
    masks_visib: np.ndarray
    objects: list[SceneObject]
    gt_info: list[dict] = field(default_factory=list)


def default_K(width: int, height: int) -> np.ndarray:
    """(3,3) intrinsics with a LINEMOD-like field of view (fx = 0.9 W) and the centre between pixels."""
    f = 0.9 * width
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


# An object smaller than this (px across) at the farthest synth distance is too small to learn from.
MIN_OBJECT_PX = 10.0


def fit_warnings(
    diameters: dict[int, float], K: np.ndarray, width: int, height: int, z_range: tuple[float, float] = Z_RANGE_MM
) -> list[str]:
    """One line per object that cannot fit the synth camera distances: diameters {obj_id: mm}, K the
    camera; an object is about fx * diameter / z pixels across at distance z. Warns when it is wider than
    the frame (its shorter side) at the nearest distance, or under MIN_OBJECT_PX at the farthest: both
    almost always mean the model is not in millimetres."""
    f = float(min(K[0, 0], K[1, 1]))
    near, far = float(z_range[0]), float(z_range[1])
    side = min(int(width), int(height))
    out = []
    for o in sorted(diameters):
        d = float(diameters[o])
        big, small = f * d / near, f * d / far
        if big > side:
            out.append(
                f"warning: obj {o} (diameter {d:.4g} mm) is {big:.0f} px across at the nearest camera "
                f"distance ({near:g} mm; {small:.0f} px at {far:g} mm), more than the {width}x{height} "
                "frame: is its model in millimetres? (re-import it with `scflow models import --scale "
                "NAME=FACTOR`)"
            )
        elif small < MIN_OBJECT_PX:
            out.append(
                f"warning: obj {o} (diameter {d:.4g} mm) is only {small:.1f} px across at the farthest "
                f"camera distance ({far:g} mm), under {MIN_OBJECT_PX:g} px on this {width}x{height} "
                "camera: is its model in millimetres? (re-import it with `scflow models import --scale "
                "NAME=FACTOR`)"
            )
    return out


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """(3,3) rotation uniform on SO(3) (normalised Gaussian quaternion)."""
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def sample_arrangement(
    rng: np.random.Generator, radii: dict[int, float], K: np.ndarray, width: int, height: int, n_range: tuple[int, int]
) -> list[SceneObject]:
    """A cluster of objects around a random image point at similar depths, so that they occlude.

    radii: obj_id -> bounding radius (max |vertex|, mm). Bounding spheres may overlap by at most 15% of
    the radii sum (bounding spheres are loose, so actual interpenetration is slight, like objects resting against
    each other); centres project inside the image so objects are at most partly truncated.
    """
    ids = sorted(radii)
    n = int(rng.integers(n_range[0], n_range[1] + 1))
    chosen = rng.choice(ids, size=n, replace=n > len(ids))
    fx = K[0, 0]
    Kinv = np.linalg.inv(K)
    z0 = rng.uniform(Z_RANGE_MM[0] + 150.0, Z_RANGE_MM[1] - 150.0)
    u0 = rng.uniform(0.25 * width, 0.75 * width)
    v0 = rng.uniform(0.25 * height, 0.75 * height)
    mean_r = float(np.mean([radii[int(o)] for o in chosen]))
    placed: list[tuple[np.ndarray, float]] = []
    out = []
    for o in chosen:
        r = radii[int(o)]
        for attempt in range(60):
            spread = 1.8 * fx * mean_r / z0 * (1.0 + attempt / 15.0)  # widen the cluster when crowded
            ang, rad = rng.uniform(0, 2 * np.pi), spread * math.sqrt(rng.uniform())
            u = float(np.clip(u0 + rad * math.cos(ang), 0.05 * width, 0.95 * width))
            v = float(np.clip(v0 + rad * math.sin(ang), 0.05 * height, 0.95 * height))
            z = float(np.clip(z0 + rng.uniform(-150.0, 150.0), *Z_RANGE_MM))
            t = z * (Kinv @ np.array([u, v, 1.0]))
            if all(np.linalg.norm(t - tj) >= MIN_SEPARATION * (r + rj) for tj, rj in placed):
                break
        placed.append((t, r))
        T = np.eye(4)
        T[:3, :3] = random_rotation(rng)
        T[:3, 3] = t
        out.append(SceneObject(int(o), T))
    return out


def silhouette_roi(objects: list[SceneObject], radii: dict[int, float], K: np.ndarray, width: int, height: int):
    """Pixel box (x0, y0, x1, y1), inclusive, that holds every object's whole silhouette.

    Bounds each bounding sphere's projection (x/z is extreme at a corner of the sphere's x and z ranges),
    and may extend past the image so truncated pixels count in px_count_all; capped at BOP's 3x canvas.
    Rendering only this box is exact and much cheaper than the full (enlarged) image.
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    umin = vmin = np.inf
    umax = vmax = -np.inf
    for ob in objects:
        x, y, z = ob.T[:3, 3]
        r = radii[ob.obj_id]
        zs = (max(z - r, 1.0), z + r)
        umin = min(umin, cx + fx * min((x - r) / zz for zz in zs))
        umax = max(umax, cx + fx * max((x + r) / zz for zz in zs))
        vmin = min(vmin, cy + fy * min((y - r) / zz for zz in zs))
        vmax = max(vmax, cy + fy * max((y + r) / zz for zz in zs))
    return _bucket_box(math.floor(umin), math.floor(vmin), math.ceil(umax), math.ceil(vmax), width, height)


ROI_SIDES = (192, 256, 384, 512, 768, 1024, 1536, 2048)


def _bucket_box(x0: int, y0: int, x1: int, y1: int, width: int, height: int) -> tuple[int, int, int, int]:
    """Grow a box to a square of a few fixed sides (the renderer caches framebuffers by size, so a
    handful of sizes render much faster than a new size per image), kept inside BOP's 3x canvas
    [-W, 2W-1] x [-H, 2H-1]."""
    side = next((s for s in ROI_SIDES if s >= max(x1 - x0 + 1, y1 - y0 + 1)), ROI_SIDES[-1])
    out = []
    for a, b, n in ((x0, x1, width), (y0, y1, height)):
        lo_lim, hi_lim = -n, 2 * n - 1
        a, b = max(a, lo_lim), min(b, hi_lim)
        size = min(side, hi_lim - lo_lim + 1)
        a = (a + b + 1 - size) // 2 if b - a + 1 < size else a
        a = min(max(a, lo_lim), hi_lim - size + 1)
        b = a + size - 1 if b - a + 1 <= size else b
        out.append((a, b))
    (x0, x1), (y0, y1) = out
    return int(x0), int(y0), int(x1), int(y1)


def bbox_xywh(mask: np.ndarray, dx: int = 0, dy: int = 0) -> list[int]:
    """BOP `calc_2d_bbox`: [x, y, max_x - min_x, max_y - min_y] of a (H,W) mask whose pixel (0,0) is
    image pixel (dx, dy); [-1, -1, -1, -1] when empty."""
    cols, rows = np.flatnonzero(mask.any(axis=0)), np.flatnonzero(mask.any(axis=1))
    if len(cols) == 0:
        return [-1, -1, -1, -1]
    return [int(cols[0]) + dx, int(rows[0]) + dy, int(cols[-1] - cols[0]), int(rows[-1] - rows[0])]


def distance_factor(K: np.ndarray, height: int, width: int) -> np.ndarray:
    """(H,W) float32 ratio of a pixel ray's distance to its depth (BOP tests visibility on distances)."""
    u = (np.arange(width, dtype=np.float64) - K[0, 2]) / K[0, 0]
    v = (np.arange(height, dtype=np.float64) - K[1, 2]) / K[1, 1]
    return np.sqrt(1.0 + u[None, :] ** 2 + v[:, None] ** 2).astype(np.float32)


def composite(depths: np.ndarray, masks: np.ndarray, dist_factor: np.ndarray, delta: float = VISIB_DELTA_MM):
    """Nearest-depth composite of N objects rendered alone.

    depths (N,H,W) float32 mm, masks (N,H,W) bool, dist_factor (H,W) -> (front (H,W) int index of the
    front-most object, scene_depth (H,W) float32 mm (0 = background), visib (N,H,W) bool). visib is BOP's
    test: the object's distance is at most `delta` behind the scene's (exact here, so the front-most object
    is always visible).
    """
    inf = np.float32(np.inf)
    scene = np.full(depths.shape[1:], inf, np.float32)
    front = np.zeros(depths.shape[1:], np.int64)
    for i in range(len(depths)):  # N is small: N passes beat argmin/take_along_axis on (N,H,W)
        closer = masks[i] & (depths[i] < scene)
        scene = np.where(closer, depths[i], scene)
        front[closer] = i
    fg = scene < inf
    scene[~fg] = 0.0
    visib = masks & ((depths - scene[None]) * dist_factor[None] <= delta)
    return front, scene, visib


def gt_info_entry(
    mask_roi: np.ndarray,
    roi_xy: tuple[int, int],
    mask_win: np.ndarray,
    visib_win: np.ndarray,
    scene_win: np.ndarray,
    win_xy: tuple[int, int],
) -> dict:
    """One scene_gt_info.json entry (BOP calc_gt_info).

    mask_roi: the whole silhouette on the render box whose top-left pixel is image pixel roi_xy (it may lie
    outside the image); mask_win, visib_win, scene_win: the same window of the image whose top-left pixel
    is win_xy, holding everything of this object that is inside the image.
    """
    px_all = int(np.count_nonzero(mask_roi))
    px_visib = int(np.count_nonzero(visib_win))
    return {
        "bbox_obj": bbox_xywh(mask_roi, *roi_xy),
        "bbox_visib": bbox_xywh(visib_win, *win_xy),
        "px_count_all": px_all,
        "px_count_valid": int(np.count_nonzero(mask_win & (scene_win > 0))),
        "px_count_visib": px_visib,
        "visib_fract": float(px_visib / px_all) if px_all > 0 else 0.0,
    }


def noise_bank(seed: int, height: int, width: int) -> np.ndarray:
    """(H+32, W+32, 3) float32 standard normals; images take shifted windows (drawing fresh normals for
    every pixel would cost more than the rest of the augmentation)."""
    return np.random.default_rng([int(seed), 0x5EED]).standard_normal((height + 32, width + 32, 3), dtype=np.float32)


def color_matrix(rng: np.random.Generator) -> np.ndarray:
    """(3,4) affine colour jitter: white balance gains, then saturation, then contrast and brightness."""
    gain = np.diag(rng.uniform(0.85, 1.15, size=3))
    s = rng.uniform(0.7, 1.3)
    sat = s * np.eye(3) + (1.0 - s) / 3.0 * np.ones((3, 3))  # mix with the grey (channel mean)
    c = rng.uniform(0.75, 1.25)
    b = rng.uniform(-0.08, 0.08)
    M = c * (sat @ gain)
    return np.hstack([M, np.full((3, 1), 0.5 - 0.5 * c + b)]).astype(np.float32)


def jitter_image(rgb: np.ndarray, rng: np.random.Generator, noise: np.ndarray) -> np.ndarray:
    """Colour jitter, blur and Gaussian noise on (H,W,3) float32 [0,1] -> (H,W,3) uint8."""
    H, W = rgb.shape[:2]
    img = cv2.transform(rgb, color_matrix(rng))
    if rng.random() < 0.6:
        img = cv2.GaussianBlur(img, (0, 0), float(rng.uniform(0.3, 1.4)))
    sd = float(rng.uniform(0.0, 0.03))
    dy, dx = int(rng.integers(0, noise.shape[0] - H + 1)), int(rng.integers(0, noise.shape[1] - W + 1))
    img = cv2.scaleAdd(noise[dy : dy + H, dx : dx + W], sd, img)
    img = cv2.convertScaleAbs(np.maximum(img, 0.0, out=img), alpha=255.0)  # rounds and saturates at 255
    return img


def random_light(rng: np.random.Generator):
    """A light from the camera's side (within ~70 degrees of the optical axis), varied strength."""
    from scflow.render.base import Light

    d = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), -rng.uniform(0.35, 1.0)])
    return Light(
        direction=d / np.linalg.norm(d), ambient=float(rng.uniform(0.2, 0.55)), diffuse=float(rng.uniform(0.45, 0.9))
    )


@dataclass
class SceneRender:
    """Composite of one arrangement on the image: rgb (H,W,3) float32 (0 on background), scene_depth (H,W)
    float32 mm (0 = background), masks / visib (N,H,W) bool, gt_info (N dicts of scene_gt_info.json)."""

    rgb: np.ndarray
    scene_depth: np.ndarray
    masks: np.ndarray
    visib: np.ndarray
    gt_info: list[dict]


def render_scene(
    renderer,
    objects: list[SceneObject],
    radii: dict[int, float],
    K: np.ndarray,
    width: int,
    height: int,
    light=None,
    dist_factor: np.ndarray | None = None,
) -> SceneRender:
    """Render every object alone in ONE batched call on the box holding all silhouettes, then composite."""
    import torch

    if dist_factor is None:
        dist_factor = distance_factor(K, height, width)
    x0, y0, x1, y1 = silhouette_roi(objects, radii, K, width, height)
    Kc = K.copy()
    Kc[0, 2] -= x0
    Kc[1, 2] -= y0
    n = len(objects)
    poses = torch.from_numpy(np.stack([o.T for o in objects]).astype(np.float32))
    Ks = torch.from_numpy(np.repeat(Kc[None].astype(np.float32), n, 0))
    out = renderer.render([o.obj_id for o in objects], poses, Ks, (y1 - y0 + 1, x1 - x0 + 1), light, xyz=False)
    mask_roi = out.mask.cpu().numpy()
    # The part of the render box inside the image, in box rows/cols [box] and image rows/cols [ia:ib, ja:jb].
    ia, ib = max(0, y0), min(height - 1, y1) + 1
    ja, jb = max(0, x0), min(width - 1, x1) + 1
    box = (slice(None), slice(ia - y0, ib - y0), slice(ja - x0, jb - x0))
    masks_w = mask_roi[box]
    front, scene_w, visib_w = composite(out.depth.cpu().numpy()[box], masks_w, dist_factor[ia:ib, ja:jb])
    rgb_w = out.rgb.cpu().numpy()[box]
    rgb = np.zeros((height, width, 3), np.float32)
    win = rgb[ia:ib, ja:jb]
    fg_w = scene_w > 0
    for i in range(n):
        np.copyto(win, rgb_w[i], where=((front == i) & fg_w)[..., None])
    scene_depth = np.zeros((height, width), np.float32)
    scene_depth[ia:ib, ja:jb] = scene_w
    masks = np.zeros((n, height, width), bool)
    masks[:, ia:ib, ja:jb] = masks_w
    visib = np.zeros((n, height, width), bool)
    visib[:, ia:ib, ja:jb] = visib_w
    info = [gt_info_entry(mask_roi[i], (x0, y0), masks_w[i], visib_w[i], scene_w, (ja, ia)) for i in range(n)]
    return SceneRender(rgb, scene_depth, masks, visib, info)


def render_image(
    renderer,
    rng: np.random.Generator,
    radii: dict[int, float],
    K: np.ndarray,
    width: int,
    height: int,
    n_range: tuple[int, int],
    backgrounds: ImageBackgrounds | None,
    dist_factor: np.ndarray,
    noise: np.ndarray,
) -> SynthImage:
    """Sample an arrangement, render and composite it, put it on a background and augment it."""
    objects = sample_arrangement(rng, radii, K, width, height, n_range)
    light = random_light(rng)
    bg = make_background(rng, height, width, backgrounds)
    sc = render_scene(renderer, objects, radii, K, width, height, light, dist_factor)
    img = bg.astype(np.float32) * np.float32(1.0 / 255.0)
    np.copyto(img, sc.rgb, where=(sc.scene_depth > 0)[..., None])
    rgb = jitter_image(img, rng, noise)
    return SynthImage(rgb, sc.scene_depth, sc.masks, sc.visib, objects, sc.gt_info)


# ----------------------------------------------------------------------------------------------------------
# Dataset writing: scenes of up to 1000 images, JSONs flushed every FLUSH_EVERY images, resumable.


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

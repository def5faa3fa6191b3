"""Synthetic scenes: one image of several objects, occluding each other, on a varied background.

Per image: sample a tabletop-like arrangement (uniform rotations, 300-1000 mm), render every object alone
in ONE batched call on a canvas large enough for the full silhouettes (BOP counts truncated pixels in
px_count_all), composite by nearest depth, then jitter light/colour and add noise and blur. Pure functions of
their arguments and generator; `scflow.synth` writes the images as a BOP split.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from scflow.backgrounds import ImageBackgrounds, make_background

VISIB_DELTA_MM = 5.0  # BOP's delta for synthetic (PBR) data
Z_RANGE_MM = (300.0, 1000.0)
MIN_SEPARATION = 0.85  # centre distance >= this x (r_i + r_j) of the bounding spheres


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

#!/usr/bin/env python
"""A held-out BOP test split of the 7 demo objects rendered by an INDEPENDENT renderer (pyrender).

scflow's refiners are trained on scflow's own renders (its moderngl/torch rasterisers, Lambert shading,
procedural or user backgrounds). This script renders the same objects with pyrender (MIT; PBR
metallic-roughness shading, a directional light with shadows + a point light + ambient, coloured lights,
4x MSAA) in front of real photographs shipped inside scikit-image's wheel, and writes a BOP test split with
scflow's own BOP writers, laid out exactly like `scflow synth --split test` (rgb/, depth/, mask/,
mask_visib/, the scene JSONs, camera.json, models/, test_targets_bop19.json), so that `scflow perturb`,
`scflow refine` and `scflow eval` run on it unchanged.

    pip install -r benchmarks/requirements-foreign.txt
    python benchmarks/foreign_split/make_split.py --out /work/data/foreign --images 30 --seed 7

Before writing anything it checks that pyrender's camera agrees with scflow's (OpenCV pixel centres at
integer coordinates): per demo object, silhouettes from both renderers at one pose, IoU and mask-centroid
offset; it refuses to write the split when an offset is 0.3 px or more (see README.md).

Determinism: every image draws from np.random.default_rng([seed, image index]); the poses, lights,
background crops and noise are identical on every machine, and the images byte-identical for the same
software stack (the same Mesa/GPU driver rasterises the same way).
"""

from __future__ import annotations

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")  # headless pyrender; must be set before OpenGL is imported

import argparse
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

if not hasattr(np, "infty"):  # pyrender 0.1.45 still uses np.infty (Mesh.bounds), removed in NumPy 2
    np.infty = np.inf

VERSION = 1
WIDTH, HEIGHT = 640, 480
Z_RANGE_MM = (400.0, 900.0)
OBJECTS_PER_IMAGE = (3, 6)
DEPTH_SCALE = 0.1  # as scflow synth: 0.1 mm per depth unit
VISIB_DELTA_MM = 5.0  # BOP's delta for synthetic data, as scflow synth
MAX_OFFSET_PX = 0.3  # alignment check: largest allowed mask-centroid offset
MIN_IOU = 0.98  # alignment check: smallest allowed silhouette IoU
MAX_ALBEDO_DIFF = 0.06  # alignment check: mean |rgb difference| of unlit colours (texture orientation)
CHECK_SEED = 20240607  # the check's poses do not depend on --seed
ZNEAR_M, ZFAR_M = 0.1, 3.0
CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV camera axes (x right, y down, z forward) -> OpenGL's

# Real photographs inside scikit-image's wheel (no download). name -> (loader name, licence/source)
BACKGROUNDS = {
    "astronaut": "public domain (NASA Great Images database)",
    "coffee": "CC0 (Rachel Michetti, courtesy of Pikolo Espresso Bar)",
    "chelsea": "CC0 (Stefan van der Walt)",
    "rocket": "public domain (SpaceX photos)",
    "camera": "CC0 (Lav Varshney)",
    "brick": "CC0 (CC0Textures, Bricks25)",
    "grass": "CC0 (DeviantArt, linolafett Grass-01)",
    "gravel": "CC0 (CC0Textures, Gravel04)",
    "clock": "public domain (Stefan van der Walt)",
}


# ------------------------------------------------------------------------------------------- pyrender


def _patch_msaa():
    """pyrender's offscreen framebuffer is hard-wired to 4x MSAA, and its depth is resolved by a NEAREST
    blit, i.e. it reports ONE of the 4 samples, which sits off the pixel centre (measured: masks from that
    depth are shifted by about (+0.13, -0.36) px on Mesa). Route the sample count through SAMPLES so that
    the mask/depth renderer gets a single-sample framebuffer (exact pixel-centre sampling) while the
    colour renderer keeps 4x MSAA (anti-aliased edges, like a camera)."""
    import pyrender.renderer as prr

    if getattr(prr, "_foreign_split_patched", False):
        return
    original = prr.glRenderbufferStorageMultisample

    def storage(target, samples, fmt, width, height):
        return original(target, SAMPLES[0], fmt, width, height)

    prr.glRenderbufferStorageMultisample = storage
    prr._foreign_split_patched = True


SAMPLES = [4]


def _look_along(z_axis: np.ndarray) -> np.ndarray:
    """(3,3) rotation whose third column is the unit vector z_axis."""
    z = z_axis / np.linalg.norm(z_axis)
    a = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


@dataclass
class Lighting:
    ambient: np.ndarray  # (3,) rgb
    dir_to_light: np.ndarray  # (3,) unit, camera (OpenCV) frame, from the surface towards the light
    dir_color: np.ndarray
    dir_intensity: float
    point_pos_m: np.ndarray  # (3,) camera frame, metres
    point_color: np.ndarray
    point_intensity: float
    shadows: bool = True


class PyRenderer:
    """Two pyrender offscreen renderers on EGL: `colour` (W x H, 4x MSAA, PBR lighting, RGBA) and `masks`
    (3W x 3H single-sample canvas whose pixel (0,0) is image pixel (-W,-H), depth only or unlit colour),
    each with its own copy of the meshes (pyrender keeps GL buffers on the mesh objects)."""

    def __init__(self, models_dir: Path, obj_ids: list[int], width: int, height: int):
        _patch_msaa()
        import pyrender
        import trimesh

        self.pyrender = pyrender
        self.W, self.H = width, height
        self.mesh_colour, self.mesh_plain = {}, {}
        for o in obj_ids:
            tm = trimesh.load(models_dir / f"obj_{o:06d}.ply", process=False)  # trimesh's own PLY reader
            tm.apply_scale(0.001)  # mm -> m: pyrender's point lights fall off with distance in scene units
            for store, linear in ((self.mesh_colour, True), (self.mesh_plain, False)):
                m = pyrender.Mesh.from_trimesh(tm.copy(), smooth=True)
                for p in m.primitives:
                    tex = getattr(p.material, "baseColorTexture", None)
                    p.material = pyrender.MetallicRoughnessMaterial(
                        baseColorFactor=[1.0, 1.0, 1.0, 1.0],
                        baseColorTexture=tex,
                        metallicFactor=0.0,
                        roughnessFactor=0.7,
                        alphaMode="OPAQUE",
                        doubleSided=True,
                    )
                    if linear and p.color_0 is not None:
                        # pyrender multiplies vertex colours into the LINEAR result and then gamma-encodes
                        # (pow 1/2.2), while it decodes textures from sRGB: linearise vertex colours so
                        # both kinds of object show their model colour under unit light.
                        c = np.array(p.color_0, np.float32)
                        c[:, :3] = c[:, :3] ** 2.2
                        p.color_0 = c
                store[o] = m
        SAMPLES[0] = 4
        self.colour = pyrender.OffscreenRenderer(width, height)
        SAMPLES[0] = 0
        self.masks = pyrender.OffscreenRenderer(3 * width, 3 * height)

    def _camera(self, K: np.ndarray, dx: float = 0.0, dy: float = 0.0, half_pixel: bool = True):
        # pyrender (OpenGL) samples pixel (row i, col j) at the continuous point (j + 0.5, i + 0.5) of its
        # principal-point convention; scflow/OpenCV/BOP sample it at (j, i): shift the principal point by
        # +0.5 px so that both sample the same rays (verified by alignment_check).
        s = 0.5 if half_pixel else 0.0
        return self.pyrender.IntrinsicsCamera(
            K[0, 0], K[1, 1], K[0, 2] + s + dx, K[1, 2] + s + dy, znear=ZNEAR_M, zfar=ZFAR_M
        )

    @staticmethod
    def _pose_m(T: np.ndarray) -> np.ndarray:
        Tm = np.array(T, np.float64).copy()
        Tm[:3, 3] *= 0.001
        return Tm

    def object_canvas(self, obj_id: int, T: np.ndarray, K: np.ndarray, flat: bool = False, half_pixel: bool = True):
        """One object alone on the 3x canvas -> depth (3H,3W) float32 mm (0 = background) or, flat=True,
        (unlit rgb (3H,3W,3) float32 [0,1], depth)."""
        pr = self.pyrender
        scene = pr.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[0.0, 0.0, 0.0])
        scene.add(self.mesh_plain[obj_id], pose=self._pose_m(T))
        scene.add(self._camera(K, self.W, self.H, half_pixel), pose=CV_TO_GL)
        SAMPLES[0] = 0
        if flat:
            rgb, depth = self.masks.render(scene, flags=pr.RenderFlags.FLAT)
            return rgb.astype(np.float32) / 255.0, (depth * 1000.0).astype(np.float32)
        depth = self.masks.render(scene, flags=pr.RenderFlags.DEPTH_ONLY)
        return (depth * 1000.0).astype(np.float32)

    def scene_rgba(self, obj_ids, poses, K: np.ndarray, light: Lighting, materials=None) -> np.ndarray:
        """All objects together, lit -> (H,W,4) float32 [0,1]; alpha = MSAA coverage."""
        pr = self.pyrender
        scene = pr.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=light.ambient.tolist())
        for i, (o, T) in enumerate(zip(obj_ids, poses)):
            m = self.mesh_colour[o]
            if materials is not None:
                for p in m.primitives:
                    p.material.metallicFactor, p.material.roughnessFactor = materials[i]
            scene.add(m, pose=self._pose_m(T))
        scene.add(self._camera(K), pose=CV_TO_GL)
        Ld = np.eye(4)
        Ld[:3, :3] = _look_along(light.dir_to_light)  # a directional light shines along its node's -z
        scene.add(pr.DirectionalLight(color=light.dir_color.tolist(), intensity=light.dir_intensity), pose=Ld)
        Lp = np.eye(4)
        Lp[:3, 3] = light.point_pos_m
        scene.add(pr.PointLight(color=light.point_color.tolist(), intensity=light.point_intensity), pose=Lp)
        flags = pr.RenderFlags.RGBA
        if light.shadows:
            flags |= pr.RenderFlags.SHADOWS_DIRECTIONAL
        SAMPLES[0] = 4
        rgba, _ = self.colour.render(scene, flags=flags)
        return rgba.astype(np.float32) / 255.0


# ------------------------------------------------------------------------------------- alignment check


def _mask_stats(ref: np.ndarray, m: np.ndarray) -> tuple[float, float, float]:
    """IoU and centroid offset (dx, dy) px of mask m relative to mask ref."""
    union = np.count_nonzero(ref | m)
    iou = np.count_nonzero(ref & m) / union if union else 0.0
    ya, xa = np.nonzero(ref)
    yb, xb = np.nonzero(m)
    return float(iou), float(xb.mean() - xa.mean()), float(yb.mean() - ya.mean())


def check_poses(obj_ids, radii, K, width, height):
    """One pose per object (fixed seed), anywhere in the image at 400-900 mm, the object inside it."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(CHECK_SEED)
    out = []
    for o in obj_ids:
        z = rng.uniform(*Z_RANGE_MM)
        rpx = K[0, 0] * radii[o] / z
        u = rng.uniform(rpx, width - 1 - rpx) if width - 1 > 2 * rpx else width / 2
        v = rng.uniform(rpx, height - 1 - rpx) if height - 1 > 2 * rpx else height / 2
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
        T[:3, 3] = z * np.linalg.inv(K) @ np.array([u, v, 1.0])
        out.append((o, T))
    return out


def alignment_check(pr: PyRenderer, models_dir: Path, obj_ids, radii, K, backend: str = "gl") -> dict:
    """Render every demo object at one pose with scflow's renderer and with pyrender; compare silhouettes
    (IoU, centroid offset), depth and unlit colour. -> dict with per-object rows and the verdict."""
    import torch

    from scflow.mesh import load_mesh
    from scflow.render.base import Light, create_renderer

    W, H = pr.W, pr.H
    ref = create_renderer(backend)
    for o in obj_ids:
        ref.add_mesh(o, load_mesh(models_dir / f"obj_{o:06d}.ply"))
    win = (slice(H, 2 * H), slice(W, 2 * W))
    rows = []
    albedo = Light(direction=(0.0, 0.0, -1.0), ambient=1.0, diffuse=0.0)
    neutral = Lighting(
        np.full(3, 0.3), np.array([0.0, 0.0, -1.0]), np.ones(3), 3.0, np.zeros(3), np.ones(3), 0.0, shadows=False
    )
    for o, T in check_poses(obj_ids, radii, K, W, H):
        out = ref.render(
            [o],
            torch.tensor(T[None], dtype=torch.float32),
            torch.tensor(K[None], dtype=torch.float32),
            (H, W),
            albedo,
            xyz=False,
        )
        m_ref, d_ref, c_ref = out.mask[0].numpy(), out.depth[0].numpy(), out.rgb[0].numpy()
        c_pr, d_can = pr.object_canvas(o, T, K, flat=True)
        d_pr, c_pr = d_can[win], c_pr[win]
        m_pr = d_pr > 0
        iou, dx, dy = _mask_stats(m_ref, m_pr)
        both = m_ref & m_pr
        inner = cv2.erode(both.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        a_pr = pr.scene_rgba([o], [T], K, neutral)[..., 3] >= 0.5  # the colour renderer (4x MSAA) coverage
        ciou, cdx, cdy = _mask_stats(m_ref, a_pr)
        d0 = pr.object_canvas(o, T, K, half_pixel=False)[win] > 0  # diagnostic: no half-pixel shift
        _, ndx, ndy = _mask_stats(m_ref, d0)
        rows.append(
            {
                "obj_id": int(o),
                "px": int(m_ref.sum()),
                "iou": iou,
                "dx": dx,
                "dy": dy,
                "depth_med_abs_mm": float(np.median(np.abs(d_ref[both] - d_pr[both]))),
                "albedo_mean_abs": float(np.abs(c_ref[inner] - c_pr[inner]).mean()),
                "colour_iou": ciou,
                "colour_dx": cdx,
                "colour_dy": cdy,
                "no_shift_dx": ndx,
                "no_shift_dy": ndy,
            }
        )
    worst = max(max(abs(r[k]) for k in ("dx", "dy", "colour_dx", "colour_dy")) for r in rows)
    ok = (
        worst < MAX_OFFSET_PX
        and min(min(r["iou"], r["colour_iou"]) for r in rows) >= MIN_IOU
        and max(r["albedo_mean_abs"] for r in rows) < MAX_ALBEDO_DIFF
    )
    return {
        "backend": backend,
        "rows": rows,
        "max_abs_offset_px": worst,
        "min_iou": min(r["iou"] for r in rows),
        "min_colour_iou": min(r["colour_iou"] for r in rows),
        "max_depth_med_abs_mm": max(r["depth_med_abs_mm"] for r in rows),
        "max_albedo_mean_abs": max(r["albedo_mean_abs"] for r in rows),
        "ok": bool(ok),
    }


def print_check(chk: dict) -> None:
    print(f"alignment check: pyrender vs scflow '{chk['backend']}' renderer, one pose per object")
    print(" obj     px    IoU     dx     dy | colour IoU     dx     dy | depth mm | albedo | no +0.5 shift dx dy")
    for r in chk["rows"]:
        print(
            f"  {r['obj_id']:2d} {r['px']:6d} {r['iou']:.4f} {r['dx']:+.3f} {r['dy']:+.3f} |     {r['colour_iou']:.4f} "
            f"{r['colour_dx']:+.3f} {r['colour_dy']:+.3f} |   {r['depth_med_abs_mm']:.4f} | {r['albedo_mean_abs']:.4f} "
            f"| {r['no_shift_dx']:+.3f} {r['no_shift_dy']:+.3f}"
        )
    print(
        f" max |offset| {chk['max_abs_offset_px']:.3f} px (limit {MAX_OFFSET_PX}), min IoU {chk['min_iou']:.4f} "
        f"(colour {chk['min_colour_iou']:.4f}; limit {MIN_IOU}), max median |depth diff| "
        f"{chk['max_depth_med_abs_mm']:.4f} mm, max albedo diff {chk['max_albedo_mean_abs']:.4f} "
        f"(limit {MAX_ALBEDO_DIFF}) -> {'OK' if chk['ok'] else 'MISALIGNED'}"
    )


# --------------------------------------------------------------------------------------------- scenes


def load_backgrounds() -> list[tuple[str, np.ndarray, bool]]:
    """[(name, (h,w,3) uint8 RGB, gray)] of the photographs in BACKGROUNDS (gray ones repeated to 3
    channels)."""
    import skimage.data

    out = []
    for name in BACKGROUNDS:
        img = np.asarray(getattr(skimage.data, name)())
        gray = img.ndim == 2
        if gray:
            img = np.repeat(img[..., None], 3, axis=2)
        out.append((name, np.ascontiguousarray(img[..., :3]).astype(np.uint8), gray))
    return out


def sample_background(rng: np.random.Generator, photos, width: int, height: int) -> tuple[str, np.ndarray]:
    """A random crop (output aspect, 40-100% of the largest), rescaled to W x H, maybe mirrored, with a
    brightness gain and (for gray photos) a colour tint -> (name, (H,W,3) float32 [0,1])."""
    name, img, gray = photos[int(rng.integers(len(photos)))]
    h, w = img.shape[:2]
    ch = min(h, int(w * height / width))
    cw = min(w, int(ch * width / height))
    s = rng.uniform(0.4, 1.0)
    ch, cw = max(8, int(ch * s)), max(8, int(cw * s))
    y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
    crop = img[y0 : y0 + ch, x0 : x0 + cw]
    crop = cv2.resize(crop, (width, height), interpolation=cv2.INTER_AREA if cw > width else cv2.INTER_CUBIC)
    if rng.random() < 0.5:
        crop = crop[:, ::-1]
    out = crop.astype(np.float32) / 255.0
    gain = rng.uniform(0.7, 1.15)
    tint = rng.uniform(0.85, 1.15, size=3) if gray else np.ones(3)
    return name, np.clip(out * np.float32(gain) * tint.astype(np.float32), 0.0, 1.0)


def sample_arrangement(rng: np.random.Generator, obj_ids, radii, K, width: int, height: int):
    """3-6 distinct objects clustered around a random image point at similar depths (so that they occlude
    each other), 400-900 mm away, each bounding sphere inside the image, bounding spheres overlapping by
    at most 25% of their radii sum; uniform random rotations. -> [(obj_id, T (4,4) mm)]."""
    from scipy.spatial.transform import Rotation

    fx = K[0, 0]
    Kinv = np.linalg.inv(K)
    for _ in range(50):
        n = int(rng.integers(OBJECTS_PER_IMAGE[0], OBJECTS_PER_IMAGE[1] + 1))
        chosen = [int(o) for o in rng.choice(np.asarray(obj_ids), size=n, replace=False)]
        z0 = rng.uniform(Z_RANGE_MM[0] + 120.0, Z_RANGE_MM[1] - 150.0)
        u0, v0 = rng.uniform(0.3 * width, 0.7 * width), rng.uniform(0.3 * height, 0.7 * height)
        mean_r = float(np.mean([radii[o] for o in chosen]))
        placed = []
        for o in chosen:
            r = radii[o]
            for attempt in range(120):
                z = float(np.clip(z0 + rng.uniform(-120.0, 120.0), *Z_RANGE_MM))
                spread = 1.5 * fx * mean_r / z0 * (1.0 + attempt / 25.0)
                ang, rad = rng.uniform(0.0, 2 * np.pi), spread * np.sqrt(rng.uniform())
                u, v = u0 + rad * np.cos(ang), v0 + rad * np.sin(ang)
                rpx = fx * r / np.sqrt(max(z * z - r * r, 1.0))  # the sphere's image radius (bound)
                if not (rpx <= u <= width - 1 - rpx and rpx <= v <= height - 1 - rpx):
                    continue
                t = z * (Kinv @ np.array([u, v, 1.0]))
                if all(np.linalg.norm(t - tj) >= 0.75 * (r + rj) for _, tj, rj in placed):
                    placed.append((o, t, r))
                    break
            else:
                break
        if len(placed) == n:
            out = []
            for o, t, _ in placed:
                T = np.eye(4)
                T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
                T[:3, 3] = t
                out.append((o, T))
            return out
    raise RuntimeError("could not place the objects (is a model not in millimetres?)")


def _tint(rng: np.random.Generator, spread: float) -> np.ndarray:
    c = rng.uniform(1.0 - spread, 1.0 + spread, size=3)
    return c / c.mean()


def sample_lighting(rng: np.random.Generator, centre_m: np.ndarray) -> Lighting:
    """Ambient + a directional light from anywhere on the camera's side (down to grazing, 0-84 degrees off
    the optical axis) + a point light 0.3-1.0 m from the objects, on the camera's side; warm/cool tints."""
    ambient = rng.uniform(0.04, 0.3) * _tint(rng, 0.15)
    d = np.array([rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0), -rng.uniform(0.1, 1.0)])
    d /= np.linalg.norm(d)
    off = np.array([rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0), -rng.uniform(0.3, 1.0)])
    off *= rng.uniform(0.3, 1.0) / np.linalg.norm(off)
    p = centre_m + off
    dist2 = float(np.sum(off * off))
    return Lighting(
        ambient=ambient,
        dir_to_light=d,
        dir_color=_tint(rng, 0.2),
        dir_intensity=float(rng.uniform(1.0, 4.0)),
        point_pos_m=p,
        point_color=_tint(rng, 0.2),
        point_intensity=float(rng.uniform(0.5, 3.0) * dist2),
    )


def post_effects(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    """Mild camera effects on (H,W,3) float32 [0,1]: maybe a slight blur, a little Gaussian noise ->
    uint8."""
    if rng.random() < 0.5:
        img = cv2.GaussianBlur(img, (0, 0), float(rng.uniform(0.3, 0.8)))
    sd = float(rng.uniform(0.002, 0.012))
    img = img + rng.standard_normal(img.shape, dtype=np.float32) * np.float32(sd)
    return np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)


@dataclass
class ForeignImage:
    rgb: np.ndarray  # (H,W,3) uint8
    depth: np.ndarray  # (H,W) float32 mm, objects only (0 = background)
    masks: np.ndarray  # (N,H,W) bool
    visib: np.ndarray  # (N,H,W) bool
    objects: list  # [(obj_id, T)]
    gt_info: list
    background: str


def make_image(pr: PyRenderer, rng: np.random.Generator, obj_ids, radii, K, photos, dist_factor) -> ForeignImage:
    from scflow.synth_scene import composite, gt_info_entry

    W, H = pr.W, pr.H
    objects = sample_arrangement(rng, obj_ids, radii, K, W, H)
    centre = np.mean([T[:3, 3] for _, T in objects], axis=0) * 0.001
    light = sample_lighting(rng, centre)
    materials = [(float(rng.uniform(0.0, 0.4)), float(rng.uniform(0.25, 0.9))) for _ in objects]
    bg_name, bg = sample_background(rng, photos, W, H)
    # Full silhouettes on the 3x canvas (BOP counts truncated pixels), then BOP's visibility test on the
    # image window: an object pixel is visible when at most VISIB_DELTA_MM behind the nearest surface.
    canvas = np.stack([pr.object_canvas(o, T, K) for o, T in objects])
    win = (slice(None), slice(H, 2 * H), slice(W, 2 * W))
    depths = canvas[win]
    masks = depths > 0
    _, scene_depth, visib = composite(depths, masks, dist_factor, VISIB_DELTA_MM)
    info = [
        gt_info_entry(canvas[i] > 0, (-W, -H), masks[i], visib[i], scene_depth, (0, 0)) for i in range(len(objects))
    ]
    rgba = pr.scene_rgba([o for o, _ in objects], [T for _, T in objects], K, light, materials)
    alpha = rgba[..., 3:4]
    img = bg * (1.0 - alpha) + rgba[..., :3] * alpha  # pyrender's colour is premultiplied-free: rgb of the object
    rgb = post_effects(rng, img.astype(np.float32))
    return ForeignImage(rgb, scene_depth, masks, visib, objects, info, bg_name)


# ---------------------------------------------------------------------------------------------- output


def prepare_out(out: Path, models_dir: Path, K: np.ndarray, width: int, height: int) -> None:
    """Refuse a non-empty folder this script did not write; otherwise (re)create models/ and camera.json
    (as scflow synth writes it) and an empty test/."""
    from scflow.io_utils import write_json_atomic

    marker = out / "test" / "foreign_config.json"
    if out.exists() and any(out.iterdir()) and not marker.is_file():
        raise SystemExit(f"error: {out} exists and was not written by this script; use a new --out folder")
    for sub in ("test", "models"):
        shutil.rmtree(out / sub, ignore_errors=True)
    for f in ("camera.json", "test_targets_bop19.json"):
        (out / f).unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(marker, {"generator": "benchmarks/foreign_split/make_split.py", "complete": False})
    shutil.copytree(models_dir, out / "models")
    write_json_atomic(
        out / "camera.json",
        {
            "cx": K[0, 2],
            "cy": K[1, 2],
            "depth_scale": DEPTH_SCALE,
            "fx": K[0, 0],
            "fy": K[1, 1],
            "height": height,
            "width": width,
        },
    )


def write_image(sdir: Path, im_id: int, im: ForeignImage) -> None:
    from scflow.bop import images

    for gt_id in range(len(im.objects)):
        images.write_mask(sdir / "mask" / f"{im_id:06d}_{gt_id:06d}.png", im.masks[gt_id])
        images.write_mask(sdir / "mask_visib" / f"{im_id:06d}_{gt_id:06d}.png", im.visib[gt_id])
    images.write_depth(sdir / "depth" / f"{im_id:06d}.png", im.depth, DEPTH_SCALE)
    images.write_rgb(sdir / "rgb" / f"{im_id:06d}.png", im.rgb)


def software_versions() -> dict:
    import importlib.metadata as md

    v = {}
    for p in ("pyrender", "PyOpenGL", "trimesh", "scikit-image", "numpy", "opencv-python-headless", "scflow"):
        try:
            v[p] = md.version(p)
        except md.PackageNotFoundError:
            v[p] = None
    return v


def gl_renderer_string(pr: PyRenderer) -> str:
    try:
        from OpenGL.GL import GL_RENDERER, GL_VERSION, glGetString

        pr.colour._platform.make_current()
        return f"{glGetString(GL_RENDERER).decode()} / {glGetString(GL_VERSION).decode()}"
    except Exception as err:  # noqa: BLE001 - informational only
        return f"unknown ({err})"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="/work/data/foreign", help="BOP dataset folder to write (default %(default)s)")
    ap.add_argument("--images", type=int, default=30, help="number of test images (default %(default)s, at most 1000)")
    ap.add_argument("--seed", type=int, default=7, help="seed (default %(default)s)")
    ap.add_argument(
        "--check-backend",
        default="gl",
        choices=("gl", "torch"),
        help="scflow renderer the alignment check compares with (default %(default)s)",
    )
    ap.add_argument("--check-only", action="store_true", help="run the alignment check and stop")
    args = ap.parse_args(argv)
    if not 1 <= args.images <= 1000:
        ap.error("--images must be 1..1000 (one BOP scene)")

    from scflow.assets import demo_models_dir
    from scflow.bop import scene as bop_scene
    from scflow.bop.models import load_models_info
    from scflow.io_utils import write_json_atomic
    from scflow.synth import write_test_targets
    from scflow.synth_scene import default_K, distance_factor

    t0 = time.perf_counter()
    models_dir = Path(demo_models_dir())
    infos = load_models_info(models_dir / "models_info.json")
    obj_ids = sorted(int(o) for o in infos)
    import trimesh

    radii = {
        o: float(np.linalg.norm(trimesh.load(models_dir / f"obj_{o:06d}.ply", process=False).vertices, axis=1).max())
        for o in obj_ids
    }
    W, H = WIDTH, HEIGHT
    K = default_K(W, H)  # fx = fy = 576, (cx, cy) = (319.5, 239.5): the demo split's camera
    pr = PyRenderer(models_dir, obj_ids, W, H)
    gl_info = gl_renderer_string(pr)
    print(f"pyrender on {gl_info}")
    chk = alignment_check(pr, models_dir, obj_ids, radii, K, args.check_backend)
    print_check(chk)
    if not chk["ok"]:
        print("error: pyrender's camera does not agree with scflow's; refusing to write a split", file=sys.stderr)
        return 3
    if args.check_only:
        return 0

    out = Path(args.out)
    prepare_out(out, models_dir, K, W, H)
    sdir = out / "test" / "000000"
    photos = load_backgrounds()
    dist_factor = distance_factor(K, H, W)
    cams, gts, infos_out = {}, {}, {}
    bg_used: dict[str, int] = {}
    t_img = time.perf_counter()
    for idx in range(args.images):
        rng = np.random.default_rng([int(args.seed), idx])
        im = make_image(pr, rng, obj_ids, radii, K, photos, dist_factor)
        write_image(sdir, idx, im)
        cams[idx] = {"cam_K": K, "depth_scale": DEPTH_SCALE}
        gts[idx] = [{"cam_R_m2c": T[:3, :3], "cam_t_m2c": T[:3, 3], "obj_id": int(o)} for o, T in im.objects]
        infos_out[idx] = im.gt_info
        bg_used[im.background] = bg_used.get(im.background, 0) + 1
    render_s = time.perf_counter() - t_img
    bop_scene.save_scene_camera(sdir / "scene_camera.json", cams)
    bop_scene.save_scene_gt_info(sdir / "scene_gt_info.json", infos_out)
    bop_scene.save_scene_gt(sdir / "scene_gt.json", gts)
    n_targets = write_test_targets(out, "test")  # instances with visib_fract >= 0.1, as scflow synth

    vf = np.array([e["visib_fract"] for im_id in sorted(infos_out) for e in infos_out[im_id]])
    per_obj = {}
    for im_id in sorted(gts):
        for g, e in zip(gts[im_id], infos_out[im_id]):
            if e["visib_fract"] >= 0.1:
                per_obj[g["obj_id"]] = per_obj.get(g["obj_id"], 0) + 1
    summary = {
        "images": args.images,
        "seed": args.seed,
        "instances": len(vf),
        "targets": sum(per_obj.values()),
        "target_rows": int(n_targets),
        "instances_below_0.1_visib": int((vf < 0.1).sum()),
        "occluded_instances(visib<0.95)": int((vf < 0.95).sum()),
        "visib_fract": {
            "mean": float(vf.mean()),
            "median": float(np.median(vf)),
            "min": float(vf.min()),
            "p10": float(np.percentile(vf, 10)),
            "max": float(vf.max()),
        },
        "targets_per_obj": {str(k): v for k, v in sorted(per_obj.items())},
        "backgrounds_used": dict(sorted(bg_used.items())),
        "render_seconds": round(render_s, 2),
        "seconds": round(time.perf_counter() - t0, 2),
    }
    config = {
        "version": VERSION,
        "generator": "benchmarks/foreign_split/make_split.py",
        "complete": True,
        "seed": args.seed,
        "images": args.images,
        "width": W,
        "height": H,
        "cam_K": K.reshape(9).tolist(),
        "obj_ids": obj_ids,
        "objects_per_image": list(OBJECTS_PER_IMAGE),
        "z_range_mm": list(Z_RANGE_MM),
        "visib_delta_mm": VISIB_DELTA_MM,
        "backgrounds": BACKGROUNDS,
        "gl": gl_info,
        "software": software_versions(),
        "alignment_check": chk,
        "summary": summary,
    }
    write_json_atomic(out / "test" / "foreign_config.json", config)
    print(
        f"wrote {out}: {args.images} images, {summary['instances']} instances, {summary['targets']} targets "
        f"(visib_fract >= 0.1), {summary['instances_below_0.1_visib']} instances below 0.1, "
        f"{summary['occluded_instances(visib<0.95)']} occluded (visib < 0.95)"
    )
    v = summary["visib_fract"]
    print(f"visib_fract mean {v['mean']:.3f} median {v['median']:.3f} p10 {v['p10']:.3f} min {v['min']:.3f}")
    print(f"targets per object {summary['targets_per_obj']}; backgrounds {summary['backgrounds_used']}")
    print(f"{summary['seconds']:.1f} s in all ({render_s:.1f} s for the images, {render_s / args.images:.2f} s/image)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

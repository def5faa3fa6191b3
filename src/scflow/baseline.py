"""The learning-free baseline every refiner has to beat: render, OpenCV DIS flow, RANSAC-PnP, repeat.

For each instance and iteration: a square crop around the object's projected box at the current pose
(`Params.crop_scale` x the box, resized to `Params.crop_size`^2, K_crop = M @ K from scflow.crop), the
object rendered there, OpenCV DIS optical flow (MEDIUM preset) from the grey render to the grey real crop,
the render's silhouette pixels back-projected to model points (geometry.depth_to_object_points) and matched
to render pixel + flow, mapped back to full-image pixels, then cv2.solvePnPRansac (SOLVEPNP_ITERATIVE,
useExtrinsicGuess from the current pose, 3 px, full K). Instances with too few correspondences or inliers
(or an unusable pose) keep their pose. No training, no learned weights.

Why the flow input is not the plain render (flow_pair): DIS on a render over black against a photo aligns the
render's black silhouette edge, an edge the photo does not have; measured at the GT pose on the shipped demo
split (48 instances), the plain input gives a mean flow of (-3.0, +1.1) crop px and a median -5.8% apparent
scale change, so PnP pushes objects away (median 13 mm). Pasting the render over the real crop, blurring it by
about the camera's blur, normalising local contrast and a forward-backward check bring that to -0.35% and
1.2 mm. These settings were chosen on the shipped demo split, not on a benchmark split.

`scflow demo` runs it beside the refiner on the same initial poses; `benchmarks/baselines/dis_pnp.py` is its
benchmark (both protocols, both flow-input variants, results.json / results.md).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import torch

from scflow.pnp import ransac_pnp
from scflow.render.base import Light
from scflow.shading import ALBEDO_LIGHT, fitted_render, shade


@dataclass
class Params:
    """Baseline settings.

    iters: render-flow-PnP rounds. crop_size / crop_scale: the square crop (px) and its side over the
    projected box's. PnP: reproj_px threshold, ransac_iters, at most max_points random correspondences,
    at least min_points correspondences and inliers. Flow input (see flow_pair): background "real" pastes
    the render over the real crop ("black" leaves it on black), render_blur_px (image px) blurs the render
    like a camera, lcn_sigma / lcn_floor the local contrast normalisation (0 = off), fb_px the
    forward-backward check (0 = off). fit_light: render the object under the light fitted to the image
    (`scflow.shading`; the polish's setting, off for the baseline). occlusion: leave out of the flow, the
    fit and PnP the pixels where another instance of the same image, rendered at its current pose, is in
    front by more than occlusion_mm (occlusion_masks).
    draws: RANSAC runs on different subsamples (above max_points), the one with most inliers kept;
    refit_all: each one's pose refined on all correspondences (`scflow.pnp.ransac_pnp`). seed: correspondence
    subsampling. min_box_px: an instance whose projected box (longest side, at its start pose) is smaller keeps
    its pose (small_keep "pose": its DIS and PnP are skipped, it still occludes the others) or only its depth
    ("depth": refined, then its translation scaled back to the start's z); 0 refines every instance.
    depth_blend: the start pose's share of every refined instance's final depth (its translation scaled along
    the ray to z = w z_start + (1 - w) z_refined; 0 keeps the refined depth): for a start that is an
    independent estimate (the network's pose in the polish). Measured at 0.2: better from detector-like starts,
    worse from the paper protocol's, so off by default (`benchmarks/polish/README.md`, session 14)."""

    iters: int = 3
    crop_size: int = 256
    crop_scale: float = 1.2
    reproj_px: float = 3.0
    ransac_iters: int = 100
    max_points: int = 2000
    min_points: int = 20
    background: str = "real"
    render_blur_px: float = 1.0
    lcn_sigma: float = 8.0
    lcn_floor: float = 12.0
    fb_px: float = 2.0
    fit_light: bool = False
    occlusion: bool = False
    occlusion_mm: float = 10.0
    draws: int = 1
    refit_all: bool = False
    seed: int = 0
    min_box_px: float = 0.0
    small_keep: str = "pose"
    depth_blend: float = 0.0

    def __post_init__(self):
        if self.small_keep not in ("pose", "depth"):  # any other spelling would silently polish every instance
            raise ValueError(f"Params.small_keep must be 'pose' or 'depth', got {self.small_keep!r}")
        if not 0.0 <= self.depth_blend <= 1.0:
            raise ValueError(f"Params.depth_blend must be in [0, 1], got {self.depth_blend!r}")


def to_grey(rgb: np.ndarray) -> np.ndarray:
    """(H,W,3) float RGB in [0,1] -> (H,W) uint8 grey (what DIS takes)."""
    u8 = np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)
    return cv2.cvtColor(u8, cv2.COLOR_RGB2GRAY)


def local_contrast(grey: np.ndarray, sigma: float, floor: float = 4.0) -> np.ndarray:
    """(H,W) uint8 -> (H,W) uint8 locally normalised ((x - local mean) / local std, Gaussian window
    `sigma` px); sigma <= 0 returns the input."""
    if sigma <= 0:
        return grey
    x = grey.astype(np.float32)
    mu = cv2.GaussianBlur(x, (0, 0), sigma)
    sd = np.sqrt(cv2.GaussianBlur((x - mu) ** 2, (0, 0), sigma)) + floor  # flat areas (noise only) stay flat
    return np.clip((x - mu) / sd * 40.0 + 128.0, 0, 255).astype(np.uint8)


def flow_pair(
    render_rgb: np.ndarray, mask: np.ndarray, real_rgb: np.ndarray, params: Params, crop_px_per_image_px: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """The two grey (S,S) uint8 images DIS sees: the render (blurred by params.render_blur_px image px,
    i.e. that times crop_px_per_image_px crop px; pasted over the real crop with background="real", else
    on black) and the real crop, both locally contrast-normalised when params.lcn_sigma > 0. Why each
    step: the module docstring (a render's sharp edges, black background and shading bias DIS)."""
    if params.render_blur_px > 0:
        render_rgb = cv2.GaussianBlur(
            np.ascontiguousarray(render_rgb), (0, 0), params.render_blur_px * crop_px_per_image_px
        )
    ren, real = to_grey(render_rgb), to_grey(real_rgb)
    if params.background == "real":
        ren = np.where(mask, ren, real)
    return (
        local_contrast(ren, params.lcn_sigma, params.lcn_floor),
        local_contrast(real, params.lcn_sigma, params.lcn_floor),
    )


def crop_real(image: np.ndarray, Ms: np.ndarray, size: int) -> np.ndarray:
    """image (H,W,3) float32 [0,1], Ms (n,3,3) affine image px -> crop px -> (n,size,size,3) float32 crops,
    grey 0.5 outside the image. The same samples as `scflow.crop.crop_images(..., pad=0.5)` (equal to ~1e-7;
    `tests/test_baseline.py`), by OpenCV's affine warp at ~1/8 of its cost on one thread."""
    return np.stack(
        [
            cv2.warpAffine(
                image,
                np.asarray(M, np.float64)[:2],
                (size, size),
                flags=cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=(0.5, 0.5, 0.5),
            )
            for M in Ms
        ]
    )


def occlusion_masks(depth: np.ndarray, Ms: np.ndarray, margin_mm: float, obj_ids=None, grow_px: int = 2) -> np.ndarray:
    """depth (n,S,S) mm, each instance rendered alone in its own crop (0 off it), Ms (n,3,3) the image ->
    crop maps -> (n,S,S) bool: pixels of instance j's silhouette where instance k's render, carried into
    crop j (crop k -> image -> crop j, nearest pixel), is nearer than j's by more than margin_mm; grown by
    grow_px so the occluder's edge is left out too. obj_ids (n,): an instance of the same object whose
    silhouette overlaps j's with IoU > 0.5 is taken for a second hypothesis of the same physical object
    (results often hold several per object), not an occluder."""
    n, S = depth.shape[0], depth.shape[-1]
    occ = np.zeros(depth.shape, bool)
    d32 = np.asarray(depth, np.float32)
    for j in range(n):
        sj = d32[j] > 0
        for k in range(n):
            if k == j:
                continue
            A = (Ms[j] @ np.linalg.inv(Ms[k]))[:2].astype(np.float64)  # crop k -> crop j
            dk = cv2.warpAffine(d32[k], A, (S, S), flags=cv2.INTER_NEAREST, borderValue=0.0)
            sk = dk > 0
            if obj_ids is not None and obj_ids[k] == obj_ids[j]:
                if (sj & sk).sum() > 0.5 * max(1, (sj | sk).sum()):
                    continue
            occ[j] |= sk & sj & (dk < d32[j] - margin_mm)
        if grow_px > 0 and occ[j].any():
            k2 = 2 * grow_px + 1
            occ[j] = (cv2.dilate(occ[j].astype(np.uint8), np.ones((k2, k2), np.uint8)) > 0) & sj
    return occ


def fb_consistent(fwd: np.ndarray, bwd: np.ndarray, tol: float) -> np.ndarray:
    """Forward-backward check: fwd (S,S,2) a -> b, bwd (S,S,2) b -> a -> (S,S) bool, True where going
    there and back lands within tol px of the start (|fwd(p) + bwd(p + fwd(p))| <= tol)."""
    S0, S1 = fwd.shape[:2]
    gx, gy = np.meshgrid(np.arange(S1, dtype=np.float32), np.arange(S0, dtype=np.float32))
    back = cv2.remap(
        bwd,
        gx + fwd[..., 0],
        gy + fwd[..., 1],
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=(1e4, 1e4),
    )
    return np.linalg.norm(fwd + back, axis=2) <= tol


def flow_correspondences(
    flow: np.ndarray, X: np.ndarray, mask: np.ndarray, M: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """flow (S,S,2) render -> real crop (DIS: render(v,u) ~ real(v + dv, u + du)), X (S,S,3) model points
    of the render, mask (S,S) bool silhouette, M (3,3) image px -> crop px
    -> (points3d (n,3) model mm, points2d (n,2) full-image px), float64."""
    vv, uu = np.nonzero(mask)
    # Crop pixel (v, u) sits at crop coordinate (u, v) (pixel centres at integers); its match is + flow.
    uv_crop = np.stack([uu + flow[vv, uu, 0], vv + flow[vv, uu, 1]], 1).astype(np.float64)
    Minv = np.linalg.inv(M.astype(np.float64))
    uv_img = uv_crop @ Minv[:2, :2].T + Minv[:2, 2]  # M is affine (crop.box_to_matrix)
    keep = np.isfinite(uv_img).all(1)
    return X[vv, uu].astype(np.float64)[keep], uv_img[keep]


class DisPnP:
    """The baseline on one renderer: `refine_image(image, K, obj_ids, T)` refines an image's instances.

    Either models_dir (meshes loaded and added to a new `backend` renderer on first use), or renderer and
    points together: a renderer that already holds the meshes and a function obj_id -> (P,3) crop points
    (how `scflow.polish` runs its rounds on the Refiner's renderer without loading anything twice)."""

    def __init__(
        self,
        models_dir: str | os.PathLike | None = None,
        params: Params | None = None,
        backend: str = "gl",
        renderer=None,
        points=None,
    ):
        if (renderer is None) != (points is None) or (models_dir is None) == (renderer is None):
            raise ValueError("DisPnP takes models_dir, or renderer and points together")
        self.params = params or Params()
        self.models_dir = None if models_dir is None else Path(models_dir)
        if renderer is None:
            from scflow.render import create_renderer

            renderer = create_renderer(backend, device="cpu")
        self.renderer = renderer
        self._points_of = points
        self.dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
        self._points: dict[int, torch.Tensor] = {}

    def prepare(self, obj_ids) -> None:
        """Load meshes and their crop points (1000 surface samples, as the Refiner) once per object."""
        from scflow.bop.models import model_path
        from scflow.mesh import load_mesh

        for o in sorted({int(i) for i in obj_ids} - set(self._points)):
            if self._points_of is not None:  # the caller's renderer holds the mesh already
                self._points[o] = self._points_of(o).cpu()
                continue
            mesh = load_mesh(model_path(self.models_dir, o))
            self.renderer.add_mesh(o, mesh)
            self._points[o] = torch.from_numpy(mesh.sample_points(1000, seed=0))

    def refine_image(
        self, image: np.ndarray, K: np.ndarray, obj_ids: list[int], T0: np.ndarray
    ) -> tuple[np.ndarray, list[str | None], list[int]]:
        """image (H,W,3) uint8, K (3,3), N obj_ids, T0 (N,4,4) mm -> (poses (N,4,4) float64, reason per
        instance it was passed through unchanged or None, PnP updates accepted per instance)."""
        from scflow.crop import crop_transform
        from scflow.geometry import depth_to_object_points
        from scflow.instances import instance_problems

        p = self.params
        S = p.crop_size
        self.prepare(obj_ids)
        N = len(obj_ids)
        H, W = image.shape[:2]
        T = np.asarray(T0, np.float64).copy()
        z0 = T[:, 2, 3].copy()
        Kt = torch.as_tensor(np.asarray(K, np.float64))[None].expand(N, 3, 3)
        pts = torch.stack([self._points[int(o)] for o in obj_ids]).double()
        reasons = instance_problems(pts, torch.from_numpy(T), Kt, torch.tensor([[H, W]] * N))
        live = [i for i in range(N) if reasons[i] is None]
        updates = [0] * N
        small = set()
        if p.min_box_px > 0 and live:
            sel = torch.tensor(live)
            box = crop_transform(pts[sel], torch.from_numpy(T[live]), Kt[sel], S, scale=1.0).box
            small = {i for i, b in zip(live, (box[:, 2] - box[:, 0]).tolist()) if b < p.min_box_px}
        skip = small if p.small_keep == "pose" else set()
        img = np.ascontiguousarray(image, np.float32) / 255.0
        for _ in range(p.iters):
            if not live:
                break
            sel = torch.tensor(live)
            Tl = torch.from_numpy(T[live])
            ct = crop_transform(pts[sel], Tl, Kt[sel], S, scale=p.crop_scale)
            Ms = ct.M.numpy()
            real_np = crop_real(img, Ms, S)
            rgb, mask, depth, normals = self._render([obj_ids[i] for i in live], Tl, ct.K_crop)
            X = depth_to_object_points(depth, ct.K_crop, Tl).numpy()
            if p.occlusion and len(live) > 1:
                # seen: what of each instance the image can show (its own silhouette less the other
                # instances in front of it); the render is pasted, fitted and matched only there
                seen = mask & ~occlusion_masks(depth.numpy(), Ms, p.occlusion_mm, [obj_ids[i] for i in live])
            else:
                seen = mask
            if p.fit_light:
                rgb = self._fit_light(rgb, normals, mask, real_np, Ms, seen)
            before = T[live].copy()
            for j, i in enumerate(live):
                if i in skip:
                    continue
                a, b = flow_pair(rgb[j], seen[j], real_np[j], p, float(Ms[j][0, 0]))
                flow = self.dis.calc(a, b, None)
                keep = seen[j]
                if p.fb_px > 0:
                    keep = keep & fb_consistent(flow, self.dis.calc(b, a, None), p.fb_px)
                p3, p2 = flow_correspondences(flow, X[j], keep, Ms[j])
                Tn, _ = ransac_pnp(
                    p3,
                    p2,
                    K,
                    T[i],
                    p.reproj_px,
                    p.ransac_iters,
                    p.max_points,
                    p.min_points,
                    p.draws,
                    p.refit_all,
                    p.seed,
                )
                if Tn is not None:
                    T[i] = Tn
                    updates[i] += 1
            # An update that made the pose unusable (behind the camera, off the image) failed: that instance
            # goes back to its pose before this round and is not refined further.
            again = instance_problems(pts[sel], torch.from_numpy(T[live]), Kt[sel], torch.tensor([[H, W]] * len(live)))
            for j, (i, r) in enumerate(zip(live, again)):
                if r is not None:
                    T[i] = before[j]
                    updates[i] -= 1
            live = [i for i, r in zip(live, again) if r is None]
        for i in range(N):
            if reasons[i] is not None or i in skip:
                continue
            # the refined rotation and image-plane position; the depth the start's share w of the two
            w = 1.0 if (i in small and p.small_keep == "depth") else p.depth_blend
            if w > 0:
                T[i, :3, 3] *= (w * z0[i] + (1.0 - w) * T[i, 2, 3]) / T[i, 2, 3]
        return T, reasons, updates

    def _render(self, obj_ids: list[int], T: torch.Tensor, K_crop: torch.Tensor):
        """-> rgb (n,S,S,3) float32 (with fit_light: the albedo), mask (n,S,S) bool, depth (n,S,S) float64
        CPU tensor, normals (n,S,S,3) float32 or None (with fit_light only)."""
        S, fit = self.params.crop_size, self.params.fit_light
        light = ALBEDO_LIGHT if fit else None
        ren = self.renderer.render(obj_ids, T.float(), K_crop.float(), (S, S), light=light, xyz=False, normals=fit)
        normals = ren.normals.cpu().numpy() if fit else None
        return ren.rgb.cpu().numpy(), ren.mask.cpu().numpy(), ren.depth.cpu().double(), normals

    def _fit_light(self, albedo, normals, mask: np.ndarray, real: np.ndarray, Ms: np.ndarray, seen=None) -> np.ndarray:
        """(n,S,S,3) albedo renders and their normals -> (n,S,S,3) renders under each crop's fitted light,
        fitted on the `seen` pixels (default: mask); where the fit has too few pixels, under the renderer's
        default light (what fit_light=False renders)."""
        seen = mask if seen is None else seen
        out = []
        for j in range(len(albedo)):
            # compare after ~half an image pixel of blur: the image's noise averages out, its edges stay
            f = fitted_render(
                albedo[j], normals[j], mask[j], real[j], blur_px=0.5 * float(Ms[j][0, 0]), fit_mask=seen[j]
            )
            if f is None:
                dflt = Light()
                gains = np.array([[dflt.ambient, dflt.diffuse]] * 3, np.float32)
                f = shade(albedo[j], normals[j], np.asarray(dflt.direction), gains) * mask[j][..., None]
            out.append(f)
        return np.stack(out)


def refine_estimates(
    split,
    models_dir,
    estimates: list,
    params: Params | None = None,
    warmup: bool = True,
    log=print,
    backend: str = "gl",
) -> tuple[list, dict]:
    """Refine BOP19 `PoseEstimate` rows image by image -> (refined rows in input order, summary).

    time of each output row = its image's refinement wall time in s (crop, render, flow, PnP; not image
    loading). With warmup the first image is refined once untimed first (GL context, caches). backend: the
    renderer (`scflow.render.create_renderer` name; "auto" where EGL may be missing).
    summary: images, instances, passed_through, pnp_updates (accepted PnP solves), ms_per_object (median
    over images of image wall time / instances), cpu_ms_per_object (the same with process CPU time),
    ms_per_object_mean, seconds."""
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)  # single-thread timings, like the rest of this machine's benchmarks; restored after
    try:
        return _refine_estimates(split, models_dir, estimates, params, warmup, log, backend)
    finally:
        cv2.setNumThreads(threads)


def _refine_estimates(split, models_dir, estimates, params, warmup, log, backend) -> tuple[list, dict]:
    base = DisPnP(models_dir, params, backend)
    by_image: dict[tuple[int, int], list[int]] = {}
    for i, e in enumerate(estimates):
        by_image.setdefault((int(e.scene_id), int(e.im_id)), []).append(i)
    out = list(estimates)
    per_obj_ms, per_obj_cpu_ms, total, n_pass, n_upd = [], [], 0.0, 0, 0
    base.prepare({e.obj_id for e in estimates})
    for k, ((s, im), rows) in enumerate(by_image.items()):
        image = split.rgb(s, im)
        K = np.asarray(split.camera(s, im)[0], np.float64)
        ids = [int(estimates[r].obj_id) for r in rows]
        T0 = np.stack([_pose(estimates[r]) for r in rows])
        if warmup and k == 0:
            base.refine_image(image, K, ids, T0)
        t0, c0 = time.perf_counter(), time.process_time()
        T, reasons, upd = base.refine_image(image, K, ids, T0)
        dt = time.perf_counter() - t0
        total += dt
        per_obj_ms.append(1000.0 * dt / len(rows))
        # CPU time of this process (all its threads): the figure a busy shared machine distorts least.
        per_obj_cpu_ms.append(1000.0 * (time.process_time() - c0) / len(rows))
        for j, r in enumerate(rows):
            e = estimates[r]
            if reasons[j] is not None:
                n_pass += 1
                log(f"warning: scene {s} image {im} obj {e.obj_id}: passed through unchanged: {reasons[j]}")
                out[r] = replace(e, time=dt)
            else:
                n_upd += upd[j]
                out[r] = replace(e, R=T[j, :3, :3].copy(), t=T[j, :3, 3].copy(), time=dt)
    summary = {
        "images": len(by_image),
        "instances": len(estimates),
        "passed_through": n_pass,
        "pnp_updates": n_upd,
        "ms_per_object": float(np.median(per_obj_ms)) if per_obj_ms else None,
        "cpu_ms_per_object": float(np.median(per_obj_cpu_ms)) if per_obj_cpu_ms else None,
        "ms_per_object_mean": float(1000.0 * total / max(1, len(estimates))),
        "seconds": total,
    }
    return out, summary


def _pose(e) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(e.R, np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(e.t, np.float64).reshape(3)
    return T

"""Shading: render an object lit as the image shows it, so that the polish's flow follows geometry, not light.

pipeline: ... -> pose -> polish (render, DIS flow, PnP) <- **shading** fits the render's light to the image

Why: DIS matches intensities. On a weakly textured object most of the visible pattern is shading, and a
render under scflow's fixed light (from the camera) has its shading elsewhere than the photograph, so the
flow, and PnP's depth after it, follows the light. Measured on the own data's val split (276 instances, session
10's scratch runs, `benchmarks/polish/README.md`): started AT the GT pose, one DIS + PnP round keeps 0.80 of the
instances within 0.1 d with the fixed light and 0.86 with the fitted one (median depth error of object 3 5.1 ->
1.8 mm). It models scflow's own renderer's light: on pyrender's images (other lights, shadows, materials) it
gains less, and loses on the weakly textured lego brick (`benchmarks/polish/results.md`).

The model is the renderer's own Lambertian one, fitted per instance on the object's pixels:
    image_c ~ a_c * albedo_c + b_c * albedo_c * max(0, n . d)
with one direction d on the camera's side and per-channel gains a_c, b_c >= 0 (a camera's colour balance).
One render at the pose gives everything: under ALBEDO_LIGHT (ambient 1, no diffuse) its rgb is the albedo,
and its normals target (`render(..., normals=True)`) the n the renderer shades with. Then any d is a dot
product: no further renders. d is the best of a fixed spiral of directions, each with its closed-form
least-squares gains.

All images (S,S,3) float32 RGB in [0,1]; directions and normals in the camera frame (OpenCV: +z forward).
"""

from __future__ import annotations

import cv2
import numpy as np

from scflow.render.base import Light

ALBEDO_LIGHT = Light(direction=(0.0, 0.0, -1.0), ambient=1.0, diffuse=0.0)  # rgb = the (textured) albedo
GREY = np.array([0.299, 0.587, 0.114], np.float32)
MIN_ALBEDO = 0.03  # darker pixels say little about the light


def light_directions(n: int = 320, max_z: float = -0.2) -> np.ndarray:
    """About n unit directions spread evenly (Fibonacci spiral) over the camera-side cap z <= max_z -> (D,3)
    float32. max_z -0.2: lights up to ~78 degrees off the optical axis (a light behind the object leaves
    nothing to fit)."""
    m = int(round(2.0 * n / (1.0 + max_z)))  # spiral points over the whole sphere, ~n of them on the cap
    i = np.arange(m) + 0.5
    z = 1.0 - 2.0 * i / m
    r = np.sqrt(1.0 - z * z)
    ph = np.pi * (1.0 + 5.0**0.5) * i
    d = np.stack([r * np.cos(ph), r * np.sin(ph), z], 1)
    return d[d[:, 2] <= max_z].astype(np.float32)


DIRECTIONS = light_directions()


def shade(albedo: np.ndarray, normals: np.ndarray, d: np.ndarray, gains: np.ndarray) -> np.ndarray:
    """albedo (S,S,3), normals (S,S,3), d (3,), gains (3,2) per channel (ambient a_c, diffuse b_c) -> (S,S,3)
    a_c * albedo_c + b_c * albedo_c * max(0, n . d), clipped to [0, 1]."""
    s = np.maximum(normals @ np.asarray(d, np.float32), 0.0)[..., None]
    return np.clip(albedo * (gains[:, 0] + gains[:, 1] * s), 0.0, 1.0).astype(np.float32)


def fit_light(
    albedo: np.ndarray,
    normals: np.ndarray,
    ok: np.ndarray,
    mask: np.ndarray,
    image: np.ndarray,
    blur_px: float = 0.0,
    max_points: int = 2000,
    min_points: int = 30,
) -> tuple[np.ndarray, np.ndarray] | None:
    """Fit the light of `image` (S,S,3, the real crop) on the render's object pixels -> (d (3,), gains (3,2))
    or None (fewer than min_points usable pixels).

    Pixels: inside the silhouette `mask` eroded by 2 px (the render's edge mixes object and background in the
    image when the pose is off), where `ok`; at most max_points of them, the same every call (seed 0).
    blur_px (crop px): the image is compared after a blur of about the camera's, so its noise averages out."""
    inner = (cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0) & ok
    vv, uu = np.nonzero(inner)
    if len(vv) < min_points:
        return None
    if len(vv) > max_points:
        sel = np.random.default_rng(0).choice(len(vv), max_points, replace=False)
        vv, uu = vv[sel], uu[sel]
    img = cv2.GaussianBlur(image, (0, 0), blur_px) if blur_px > 0 else image
    A, y = albedo[vv, uu].astype(np.float64), img[vv, uu].astype(np.float64)  # (m,3)
    s = np.maximum(normals[vv, uu] @ DIRECTIONS.T, 0.0).astype(np.float64)  # (m,D) shading of each direction
    # Per direction and channel, least squares of y_c on [A_c, A_c * s]: the 2x2 normal equations from sums
    # (two matrix products for all directions and channels), solved in closed form; the residual from the
    # same sums, at the gains clipped to >= 0.
    a2, ay = A * A, A * y  # (m,3)
    s12, b2 = a2.T @ s, ay.T @ s  # (3,D)
    s22 = a2.T @ (s * s)
    s11, b1, yy = a2.sum(0)[:, None], ay.sum(0)[:, None], (y * y).sum(0)[:, None]  # (3,1)
    det = s11 * s22 - s12**2 + 1e-12
    ga = np.maximum((s22 * b1 - s12 * b2) / det, 0.0)
    gb = np.maximum((s11 * b2 - s12 * b1) / det, 0.0)
    resid = (yy - 2 * (ga * b1 + gb * b2) + ga**2 * s11 + 2 * ga * gb * s12 + gb**2 * s22).sum(0)  # (D,)
    j = int(np.argmin(resid))
    return DIRECTIONS[j].astype(np.float64), np.stack([ga[:, j], gb[:, j]], 1).astype(np.float32)


def fitted_render(
    albedo: np.ndarray,
    normals: np.ndarray,
    mask: np.ndarray,
    image: np.ndarray,
    blur_px: float = 0.0,
    fit_mask: np.ndarray | None = None,
) -> np.ndarray | None:
    """albedo (S,S,3) (a render under ALBEDO_LIGHT), normals (S,S,3) (its normals target), mask (S,S) bool,
    image (S,S,3) the real crop -> the render under the light fitted to the image (S,S,3) float32, 0 off the
    silhouette, or None where the fit had too few pixels. fit_mask (S,S) bool: the pixels the image shows
    of the object (default: mask; less where something occludes it). Pixels too dark to fit keep their albedo
    times the mean shading."""
    fm = mask if fit_mask is None else fit_mask & mask
    bright = albedo @ GREY > MIN_ALBEDO
    fit = fit_light(albedo, normals, fm & bright, fm, image, blur_px)
    if fit is None:
        return None
    d, gains = fit
    out = shade(albedo, normals, d, gains)
    dark = mask & ~bright
    out[dark] = np.clip(albedo[dark] * (gains[:, 0] + 0.5 * gains[:, 1]), 0.0, 1.0)
    return out  # 0 off the silhouette: the albedo and the normals are

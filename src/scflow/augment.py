"""Augmentation of the real crop (docs/method.md, "Training"): background swap, HSV jitter, shading, blur, noise.

Each function takes the `numpy.random.Generator` it draws from, so a sample's augmentation is a pure
function of its seed (exact resume). Images are float32 numpy arrays (S,S,3) RGB in [0,1]: the crops are
small, and OpenCV's colour conversion and blur are much faster than the torch equivalents on CPU.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np


@dataclass
class AugmentParams:
    """p_background: chance of a random background (only where `synthetic`); hsv_jitter (dh turns, ds, dv
    relative); noise_std: max std of the Gaussian noise; p_blur: chance of a Gaussian blur (sigma 0.5-1.5 px
    at 256 px, scaled with the crop size)."""

    p_background: float = 0.3
    hsv_jitter: tuple = (0.02, 0.3, 0.3)
    noise_std: float = 0.02
    p_blur: float = 0.2
    p_shading: float = 0.0  # chance of other lighting: a smooth gain field and a gamma (shade_lighting)
    shading_std: float = 0.25  # std of the log gain at the field's 3x3 control points, and of log gamma

    @classmethod
    def from_train_config(cls, tc) -> "AugmentParams":
        return cls(
            tc.p_background,
            tuple(tc.hsv_jitter),
            tc.noise_std,
            tc.p_blur,
            getattr(tc, "p_shading", 0.0),
            getattr(tc, "shading_std", 0.25),
        )


def hsv_jitter(img: np.ndarray, dh: float, ds: float, dv: float) -> np.ndarray:
    """img (H,W,3) float32 RGB [0,1]; hue += dh turns, saturation *= (1+ds), value *= (1+dv)."""
    hsv = cv2.cvtColor(np.ascontiguousarray(img, dtype=np.float32), cv2.COLOR_RGB2HSV)  # H in degrees
    hsv[..., 0] = np.mod(hsv[..., 0] + 360.0 * dh, 360.0)
    hsv[..., 1] = np.clip(hsv[..., 1] * (1.0 + ds), 0.0, 1.0)
    hsv[..., 2] = np.clip(hsv[..., 2] * (1.0 + dv), 0.0, 1.0)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def gaussian_blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """(H,W,3) -> (H,W,3) blurred with an isotropic Gaussian of `sigma` px (kernel 2*ceil(3 sigma)+1)."""
    k = 2 * int(np.ceil(3.0 * sigma)) + 1
    return cv2.GaussianBlur(img, (k, k), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REFLECT)


def shade_lighting(img: np.ndarray, log_gains: np.ndarray, gamma: float) -> np.ndarray:
    """Other lighting than the renderer's: img (H,W,3) float32 [0,1] times a smooth gain field (the 3x3
    control points exp(log_gains) interpolated bicubically over the crop: a light from another side, a
    falloff), then raised to `gamma` (another tone curve). Renders of the same object by another renderer
    differ from scflow's mostly in such low-frequency shading (benchmarks/foreign_split)."""
    H, W = img.shape[:2]
    field = cv2.resize(
        np.exp(np.asarray(log_gains, dtype=np.float32)).reshape(3, 3), (W, H), interpolation=cv2.INTER_CUBIC
    )
    out = np.clip(img * np.clip(field, 0.2, 5.0)[..., None], 0.0, 1.0)
    return np.power(out, np.float32(gamma)).astype(np.float32)


def swap_background(img: np.ndarray, foreground: np.ndarray, background: np.ndarray) -> np.ndarray:
    """Keep img where foreground (H,W) bool (every object in the scene), take background (H,W,3) elsewhere."""
    return np.where(foreground[..., None], img, background).astype(np.float32)


def augment_crop(
    img: np.ndarray,
    rng: np.random.Generator,
    params: AugmentParams,
    foreground: np.ndarray | Callable[[], np.ndarray] | None = None,
) -> np.ndarray:
    """The training augmentation of one real crop (H,W,3) float32 [0,1] -> (H,W,3) float32 [0,1].

    foreground (H,W) bool, or a callable returning it (called only when the swap happens): pixels of any
    object; when given (synthetic data) the rest is replaced by a procedural background with probability
    p_background. The draws happen in a fixed order whatever is
    applied, so changing one probability does not reshuffle the other augmentations of a sample.
    """
    from scflow.backgrounds import procedural_background

    H, W = img.shape[:2]
    u_bg, u_blur = rng.random(), rng.random()
    dh, ds, dv = (rng.uniform(-1.0, 1.0, 3) * np.asarray(params.hsv_jitter, dtype=np.float64)).tolist()
    sigma_blur = rng.uniform(0.5, 1.5) * H / 256.0
    noise_std = rng.uniform(0.0, params.noise_std)
    bg_seed = int(rng.integers(2**31))
    noise_seed = int(rng.integers(2**31))
    out = img.astype(np.float32, copy=True)
    if foreground is not None and u_bg < params.p_background:
        bg = procedural_background(np.random.default_rng(bg_seed), H, W).astype(np.float32) / 255.0
        fg = foreground() if callable(foreground) else foreground
        out = swap_background(out, np.asarray(fg, dtype=bool), bg)
    out = hsv_jitter(out, dh, ds, dv)
    if params.p_shading > 0:  # drawn only when on, so runs without it replay their samples exactly
        u_shade = rng.random()
        log_gains = rng.normal(0.0, params.shading_std, 9)
        gamma = float(np.exp(rng.normal(0.0, params.shading_std)))
        if u_shade < params.p_shading:
            out = shade_lighting(out, log_gains, gamma)
    if u_blur < params.p_blur and sigma_blur > 0.2:
        out = gaussian_blur(out, sigma_blur)
    if noise_std > 0:
        out = out + np.random.default_rng(noise_seed).normal(0.0, noise_std, out.shape).astype(np.float32)
    return np.clip(out, 0.0, 1.0)

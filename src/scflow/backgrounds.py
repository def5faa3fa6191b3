"""Backgrounds for synthetic images: seeded procedural textures, or a folder of user images.

Every function draws only from the `numpy.random.Generator` it is given, so an image's background is fixed
by its seed. Textures are built at low resolution and resized: cheap at 640x480 and smooth like real clutter.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from scflow.errors import InputError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
KINDS = ("noise", "gradient", "checker", "stripes", "blobs", "table")


def _random_colors(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n,3) float32 RGB in [0,1], drawn in HSV so saturation and value vary independently."""
    hsv = np.stack([rng.uniform(0, 180, n), rng.uniform(0, 255, n), rng.uniform(30, 255, n)], axis=1)
    rgb = cv2.cvtColor(hsv.astype(np.uint8)[None], cv2.COLOR_HSV2RGB)[0]
    return rgb.astype(np.float32) / 255.0


def value_noise(rng: np.random.Generator, height: int, width: int, octaves: int = 4) -> np.ndarray:
    """(H,W) float32 in [0,1]: multi-octave value noise (Perlin-like fractal), seeded by `rng`."""
    out = np.zeros((height, width), np.float32)
    amp, total = 1.0, 0.0
    cells = int(rng.integers(2, 6))
    for _ in range(octaves):
        grid = rng.random((cells + 1, cells + 1)).astype(np.float32)
        out += amp * cv2.resize(grid, (width, height), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= 0.5
        cells *= 2
    out /= total
    lo, hi = float(out.min()), float(out.max())
    return (out - lo) / max(hi - lo, 1e-6)


def _colorize(t: np.ndarray, c0: np.ndarray, c1: np.ndarray) -> np.ndarray:
    """Blend two colours (3,) by a (H,W) weight map in [0,1] -> (H,W,3) float32."""
    return c0[None, None] * (1.0 - t[..., None]) + c1[None, None] * t[..., None]


def _rotated_coords(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """(H,W) float32 coordinate along a random direction, in pixels."""
    ang = rng.uniform(0, np.pi)
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    return xs * np.float32(np.cos(ang)) + ys * np.float32(np.sin(ang))


def procedural_background(rng: np.random.Generator, height: int, width: int, kind: str | None = None) -> np.ndarray:
    """(H,W,3) uint8 RGB procedural texture. `kind` in KINDS, or None to draw one at random.

    Built at half resolution and upsampled: 4x cheaper, and the images get blurred later anyway.
    """
    full = (width, height)
    height, width = max(2, (height + 1) // 2), max(2, (width + 1) // 2)
    if kind is None:
        kind = KINDS[int(rng.integers(len(KINDS)))]
    c0, c1, c2 = _random_colors(rng, 3)
    if kind == "noise":
        img = _colorize(value_noise(rng, height, width, octaves=int(rng.integers(3, 6))), c0, c1)
    elif kind == "gradient":
        coord = _rotated_coords(rng, height, width)
        t = (coord - coord.min()) / max(float(np.ptp(coord)), 1.0)
        img = _colorize(t, c0, c1)
    elif kind in ("checker", "stripes"):
        period = float(rng.uniform(6, 45))
        if kind == "stripes":
            t = (np.floor(_rotated_coords(rng, height, width) / period) % 2).astype(np.float32)
        else:
            ys, xs = np.mgrid[0:height, 0:width]
            t = ((xs // int(period) + ys // int(period)) % 2).astype(np.float32)
        img = _colorize(t, c0, c1)
    elif kind == "blobs":
        img = _colorize(value_noise(rng, height, width, 3), c0, c1)
        for _ in range(int(rng.integers(5, 25))):
            centre = (int(rng.integers(0, width)), int(rng.integers(0, height)))
            axes = (int(rng.integers(5, width // 4)), int(rng.integers(5, height // 4)))
            col = tuple(float(c) for c in _random_colors(rng, 1)[0])
            cv2.ellipse(img, centre, axes, float(rng.uniform(0, 180)), 0, 360, col, -1)
    elif kind == "table":  # wood-like: stretched noise bands, like a tabletop
        n = value_noise(rng, max(height // 16, 4), width, octaves=3)
        n = cv2.resize(n, (width, height), interpolation=cv2.INTER_LINEAR)
        img = _colorize(0.5 + 0.5 * np.sin(n * rng.uniform(10, 40)), c0, c2)
    else:
        raise InputError("background kind", f"unknown kind {kind!r}; expected one of {', '.join(KINDS)}")
    # Fine grain on top so no background is perfectly flat (real sensors never are).
    grain = value_noise(rng, height, width, octaves=2)[..., None] - 0.5
    img = img + np.float32(rng.uniform(0.0, 0.15)) * grain
    img = cv2.resize(img, full, interpolation=cv2.INTER_LINEAR)
    return cv2.convertScaleAbs(np.maximum(img, 0.0, out=img), alpha=255.0)


class ImageBackgrounds:
    """Backgrounds drawn from a folder of user images (searched recursively, sorted for determinism)."""

    def __init__(self, folder: str | Path):
        folder = Path(folder)
        if not folder.is_dir():
            raise InputError(str(folder), "backgrounds folder does not exist")
        self.paths = sorted(p for p in folder.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self.paths:
            raise InputError(str(folder), f"no images ({', '.join(IMAGE_SUFFIXES)}) in the backgrounds folder")

    def __len__(self) -> int:
        return len(self.paths)

    def sample(self, rng: np.random.Generator, height: int, width: int) -> np.ndarray:
        """(H,W,3) uint8 RGB: a random crop of a random image, resized to (H,W), maybe mirrored."""
        path = self.paths[int(rng.integers(len(self.paths)))]
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise InputError(str(path), "cannot read this background image")
        h, w = bgr.shape[:2]
        # Crop with the output's aspect ratio, at 50-100% of the largest such crop.
        aspect = width / height
        ch = min(h, int(w / aspect))
        cw = min(w, int(ch * aspect))
        s = rng.uniform(0.5, 1.0)
        ch, cw = max(1, int(ch * s)), max(1, int(cw * s))
        y0 = int(rng.integers(0, h - ch + 1))
        x0 = int(rng.integers(0, w - cw + 1))
        crop = bgr[y0 : y0 + ch, x0 : x0 + cw]
        crop = cv2.resize(crop, (width, height), interpolation=cv2.INTER_AREA if cw > width else cv2.INTER_LINEAR)
        if rng.random() < 0.5:
            crop = crop[:, ::-1]
        return np.ascontiguousarray(crop[..., ::-1])


def make_background(
    rng: np.random.Generator, height: int, width: int, images: ImageBackgrounds | None = None
) -> np.ndarray:
    """(H,W,3) uint8: a user image when a folder was given, else a procedural texture."""
    if images is not None:
        return images.sample(rng, height, width)
    return procedural_background(rng, height, width)

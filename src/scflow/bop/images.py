"""BOP images: rgb/gray (PNG/JPG), 16-bit depth PNG (or TIFF), 0/255 masks. Writers are atomic."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from scflow.errors import BopFormatError, InputError
from scflow.io_utils import write_bytes_atomic


def _read(path: str | os.PathLike, flags: int) -> np.ndarray:
    import cv2

    path = Path(path)
    if not path.is_file():
        raise BopFormatError(str(path), "image file not found")
    buf = np.fromfile(path, dtype=np.uint8)
    img = cv2.imdecode(buf, flags) if buf.size else None
    if img is None:
        raise BopFormatError(str(path), "cannot decode image (corrupt or truncated?)")
    return img


def read_rgb(path: str | os.PathLike) -> np.ndarray:
    """(H,W,3) uint8 RGB; grayscale images are repeated to 3 channels, 16-bit ones scaled to 8 bits."""
    import cv2

    img = _read(path, cv2.IMREAD_UNCHANGED)
    if img.dtype == np.uint16:
        img = (img // 257).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise BopFormatError(str(path), f"unsupported image type {img.dtype}")
    if img.ndim == 2:
        return np.repeat(img[:, :, None], 3, axis=2)
    if img.shape[2] in (1, 2):  # gray, gray + alpha
        return np.repeat(img[:, :, :1], 3, axis=2)
    if img.shape[2] == 4:
        img = img[:, :, :3]
    if img.shape[2] != 3:
        raise BopFormatError(str(path), f"image has {img.shape[2]} channels (expected RGB or gray)")
    return np.ascontiguousarray(img[:, :, ::-1])  # BGR -> RGB


def read_depth(path: str | os.PathLike, depth_scale: float = 1.0) -> np.ndarray:
    """(H,W) float32 depth in mm: raw values times `depth_scale`; 0 = no measurement."""
    import cv2

    # UNCHANGED, not ANYDEPTH: that would silently turn a colour or 8-bit image into "depth".
    img = _read(path, cv2.IMREAD_UNCHANGED)
    if img.ndim != 2:
        raise BopFormatError(str(path), f"depth image must have one channel, got {img.shape[2]} channels")
    if img.dtype not in (np.uint16, np.int32, np.uint32, np.float32, np.float64):
        raise BopFormatError(str(path), f"depth image must be 16-bit (or float), got {img.dtype}")
    if depth_scale is None or not (np.isfinite(depth_scale) and depth_scale > 0):
        raise BopFormatError(str(path), f"depth_scale must be a positive number, got {depth_scale}")
    depth = img.astype(np.float32) * np.float32(depth_scale)
    if not np.all(np.isfinite(depth)):
        raise BopFormatError(str(path), "depth has NaN or infinite values")
    return depth


def read_mask(path: str | os.PathLike) -> np.ndarray:
    """(H,W) bool: pixels > 127 of an 8-bit 0/255 mask (first channel if several)."""
    import cv2

    img = _read(path, cv2.IMREAD_UNCHANGED)
    if img.ndim == 3:
        img = img[:, :, 0]
    thresh = 127 if img.dtype == np.uint8 else 32767
    return img > thresh


def _encode(path: Path, img: np.ndarray, params=()) -> bytes:
    import cv2

    ext = path.suffix.lower()
    if ext not in (".png", ".jpg", ".jpeg", ".tif", ".tiff"):
        raise InputError(str(path), f"unsupported image extension '{ext}' (use .png or .jpg)")
    ok, buf = cv2.imencode(ext, img, list(params))
    if not ok:
        raise InputError(str(path), "cannot encode image")
    return buf.tobytes()


def write_rgb(path: str | os.PathLike, rgb: np.ndarray, jpg_quality: int = 95) -> None:
    """Write (H,W,3) RGB (uint8, or float in [0,1]) or (H,W) gray as PNG/JPG by the file extension."""
    import cv2

    path = Path(path)
    img = np.asarray(rgb)
    if img.dtype != np.uint8:
        img = np.clip(np.rint(img.astype(np.float64) * 255.0), 0, 255).astype(np.uint8)
    if img.ndim == 3:
        img = np.ascontiguousarray(img[:, :, 2::-1])  # RGB -> BGR for OpenCV
    params = (cv2.IMWRITE_JPEG_QUALITY, int(jpg_quality)) if path.suffix.lower() in (".jpg", ".jpeg") else ()
    write_bytes_atomic(path, _encode(path, img, params), fsync=False)


def write_depth(path: str | os.PathLike, depth_mm: np.ndarray, depth_scale: float = 1.0) -> None:
    """Write (H,W) depth in mm as a 16-bit PNG holding round(depth / depth_scale)."""
    path = Path(path)
    d = np.asarray(depth_mm, dtype=np.float64)
    if d.ndim != 2:
        raise InputError(str(path), f"depth must be (H,W), got shape {d.shape}")
    if not np.all(np.isfinite(d)) or d.min(initial=0) < 0:
        raise InputError(str(path), "depth must be finite and >= 0")
    raw = np.rint(d / float(depth_scale))
    if raw.max(initial=0) > 65535:
        raise InputError(str(path), f"depth {d.max():.1f} mm does not fit 16 bits at depth_scale {depth_scale}")
    write_bytes_atomic(path, _encode(path, raw.astype(np.uint16)), fsync=False)


def write_mask(path: str | os.PathLike, mask: np.ndarray) -> None:
    """Write a (H,W) bool mask as an 8-bit 0/255 PNG."""
    path = Path(path)
    m = np.asarray(mask)
    if m.ndim != 2:
        raise InputError(str(path), f"mask must be (H,W), got shape {m.shape}")
    write_bytes_atomic(path, _encode(path, (m.astype(bool) * 255).astype(np.uint8)), fsync=False)

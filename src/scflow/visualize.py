"""Pictures of refinement results: object contours on the image, and a strip of per-iteration renders.

All drawing is on uint8 (H,W,3) RGB numpy images; rendering goes through any `Renderer` that already
holds the meshes (e.g. `Refiner.renderer` after a refinement).
"""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

RED = (230, 40, 40)
GREEN = (40, 220, 60)
WHITE = (255, 255, 255)


def mask_contour(mask: np.ndarray, thickness: int = 2) -> np.ndarray:
    """(H,W) bool silhouette -> (H,W) bool pixels on its outer and inner boundaries, `thickness` px wide."""
    import cv2

    m = np.ascontiguousarray(np.asarray(mask, dtype=np.uint8))
    out = np.zeros_like(m)
    if m.any():
        contours, _ = cv2.findContours(m, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(out, contours, -1, 1, int(thickness))
    return out.astype(bool)


def draw_contours(
    image: np.ndarray, masks: Sequence[np.ndarray], colors: Sequence[tuple[int, int, int]], thickness: int = 2
) -> np.ndarray:
    """Copy of image (H,W,3) uint8 with the contour of each (H,W) bool mask drawn in its colour (later on top)."""
    out = np.array(image, dtype=np.uint8, copy=True, order="C")
    for m, c in zip(masks, colors):
        out[mask_contour(m, thickness)] = np.asarray(c, dtype=np.uint8)
    return out


def render_masks(
    renderer, obj_ids: Sequence[int], poses: Tensor, K: Tensor, hw: tuple[int, int], chunk: int = 8
) -> np.ndarray:
    """Silhouettes (B,H,W) bool of obj_ids at poses (B,4,4) with K (B,3,3) at image size hw, chunked."""
    poses = torch.as_tensor(poses, dtype=torch.float32)
    K = torch.as_tensor(K, dtype=torch.float32)
    out = []
    for i in range(0, len(obj_ids), chunk):
        r = renderer.render(list(obj_ids[i : i + chunk]), poses[i : i + chunk], K[i : i + chunk], tuple(hw), xyz=False)
        out.append(r.mask.cpu().numpy())
    return np.concatenate(out) if out else np.zeros((0,) + tuple(hw), bool)


def _label(tile: np.ndarray, text: str) -> np.ndarray:
    import cv2

    tile = np.ascontiguousarray(tile)
    scale = max(0.3, tile.shape[0] / 256.0)
    cv2.putText(tile, text, (3, int(14 * scale) + 2), cv2.FONT_HERSHEY_SIMPLEX, 0.45 * scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(tile, text, (3, int(14 * scale) + 2), cv2.FONT_HERSHEY_SIMPLEX, 0.45 * scale, WHITE, 1, cv2.LINE_AA)
    return tile


def iteration_strip(
    renderer,
    image: np.ndarray,
    K: np.ndarray,
    obj_id: int,
    points: Tensor,
    T_init: Tensor,
    iter_poses: Sequence[Tensor],
    tile: int = 128,
    scale: float = 1.4,
    max_tiles: int = 9,
) -> np.ndarray:
    """One row (tile, tile*n, 3) uint8 like the paper's qualitative figures, all in the crop around the
    initial pose: the real crop with the initial contour (red), then for iterations k the render at pose k
    blended over the real crop with its contour (green), the last one labelled with its iteration.

    image (H,W,3) uint8, K (3,3), points (P,3) model mm, T_init (4,4), iter_poses: (4,4) per iteration
    (subsampled evenly to at most max_tiles - 1 tiles)."""
    from scflow.crop import crop_images, crop_transform

    T0 = torch.as_tensor(T_init, dtype=torch.float32).reshape(1, 4, 4)
    Kt = torch.as_tensor(np.asarray(K), dtype=torch.float32).reshape(1, 3, 3)
    ct = crop_transform(torch.as_tensor(points, dtype=torch.float32)[None], T0, Kt, tile, scale=scale)
    img = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].float() / 255.0
    real = crop_images(img, ct.M, tile, pad=0.5)[0].permute(1, 2, 0).numpy()
    n = len(iter_poses)
    keep = sorted(set(np.linspace(0, n - 1, min(n, max_tiles - 1)).round().astype(int).tolist())) if n else []
    poses = torch.cat([T0] + [torch.as_tensor(iter_poses[k], dtype=torch.float32).reshape(1, 4, 4) for k in keep])
    r = renderer.render([int(obj_id)] * len(poses), poses, ct.K_crop.expand(len(poses), 3, 3), (tile, tile), xyz=False)
    rgb, mask = r.rgb.cpu().numpy(), r.mask.cpu().numpy()
    real8 = (real * 255).clip(0, 255).astype(np.uint8)
    tiles = [_label(draw_contours(real8, [mask[0]], [RED], 1), "input")]
    for j, k in enumerate(keep, start=1):
        m = mask[j][..., None]
        blend = np.where(m, 0.5 * real + 0.5 * rgb[j], real)
        t = draw_contours((blend * 255).clip(0, 255).astype(np.uint8), [mask[j]], [GREEN], 1)
        tiles.append(_label(t, f"it {k + 1}"))
    return np.concatenate(tiles, axis=1)


def compose_figure(image: np.ndarray, strips: Sequence[np.ndarray], pad: int = 4) -> np.ndarray:
    """Stack the image and the strips vertically on a white canvas as wide as the widest part."""
    parts = [np.asarray(image, dtype=np.uint8)] + [np.asarray(s, dtype=np.uint8) for s in strips]
    W = max(p.shape[1] for p in parts)
    H = sum(p.shape[0] for p in parts) + pad * (len(parts) - 1)
    canvas = np.full((H, W, 3), 255, dtype=np.uint8)
    y = 0
    for p in parts:
        canvas[y : y + p.shape[0], : p.shape[1]] = p
        y += p.shape[0] + pad
    return canvas


def refinement_figure(
    renderer,
    image: np.ndarray,
    K: np.ndarray,
    obj_ids: Sequence[int],
    T_init: Tensor,
    T_refined: Tensor,
    iter_poses: Sequence[Tensor] | None = None,
    points: Sequence[Tensor] | None = None,
    max_strips: int = 3,
    tile: int = 128,
    thickness: int = 2,
) -> np.ndarray:
    """The image with every instance's contour at the initial pose (red) and the refined pose (green),
    plus (when iter_poses (list of (N,4,4)) and points (N of (P,3)) are given) one iteration strip for
    each of the first max_strips instances. image (H,W,3) uint8, K (3,3), T_init/T_refined (N,4,4)."""
    H, W = image.shape[:2]
    N = len(obj_ids)
    T_init = torch.as_tensor(T_init, dtype=torch.float32).reshape(N, 4, 4)
    T_refined = torch.as_tensor(T_refined, dtype=torch.float32).reshape(N, 4, 4)
    Kt = torch.as_tensor(np.asarray(K), dtype=torch.float32).reshape(1, 3, 3).expand(2 * N, 3, 3)
    masks = render_masks(renderer, list(obj_ids) * 2, torch.cat([T_init, T_refined]), Kt, (H, W))
    colors = [RED] * N + [GREEN] * N
    top = draw_contours(image, list(masks), colors, thickness)
    strips = []
    if iter_poses is not None and points is not None:
        for i in range(min(N, max_strips)):
            strips.append(
                iteration_strip(
                    renderer, image, K, obj_ids[i], points[i], T_init[i], [p[i] for p in iter_poses], tile=tile
                )
            )
    return compose_figure(top, strips)


def save_png(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write a uint8 RGB image as PNG, atomically."""
    from PIL import Image

    from scflow.io_utils import atomic_path

    with atomic_path(path) as tmp:
        Image.fromarray(np.asarray(image, dtype=np.uint8)).save(tmp, format="PNG")

"""Object-centred square crops (docs/method.md, "Input: crop and render"), shared by training and refinement.

A crop is an affine map M (B,3,3) from image pixel coordinates to crop pixel coordinates, both with pixel
centres at integers. The square box [x0, x1] x [y0, y1] (continuous image coordinates, i.e. pixel edges)
maps onto the crop's full extent [-0.5, S - 0.5]: u_crop = (u - x0) * S / side - 0.5. The pose is unchanged
by cropping; only the intrinsics change: K_crop = M @ K.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from scflow.geometry import pixel_grid, project, transform_points


@dataclass
class CropTransform:
    """M (B,3,3) image px -> crop px; K_crop (B,3,3) = M @ K; box (B,4) [x0,y0,x1,y1] image px; size S."""

    M: Tensor
    K_crop: Tensor
    box: Tensor
    size: int


def box_to_matrix(box: Tensor, size: int) -> Tensor:
    """Square box (B,4) [x0,y0,x1,y1] (continuous image coords) -> M (B,3,3) onto a size x size crop."""
    x0, y0, x1, y1 = box.unbind(-1)
    sx = size / (x1 - x0)
    sy = size / (y1 - y0)
    M = torch.zeros(box.shape[:-1] + (3, 3), dtype=box.dtype, device=box.device)
    M[..., 0, 0] = sx
    M[..., 1, 1] = sy
    M[..., 0, 2] = -x0 * sx - 0.5
    M[..., 1, 2] = -y0 * sy - 0.5
    M[..., 2, 2] = 1.0
    return M


def square_box(center: Tensor, side: Tensor) -> Tensor:
    """center (B,2) (u, v), side (B,) -> box (B,4) [x0,y0,x1,y1]."""
    h = side[..., None] / 2.0
    return torch.cat([center - h, center + h], -1)


def crop_transform(
    points: Tensor, T: Tensor, K: Tensor, out_size: int, scale: float | Tensor = 1.1, min_side: float = 2.0
) -> CropTransform:
    """points (B,N,3) model mm, T (B,4,4), K (B,3,3) -> CropTransform for an out_size x out_size crop.

    The tight box of the projected points, made square around its centre, side * scale (float or (B,)),
    side at least min_side px (an object that projects to a point still gives a finite M).
    """
    uv = project(transform_points(T, points), K)
    uv = torch.nan_to_num(uv, nan=0.0, posinf=1e8, neginf=-1e8)
    lo, hi = uv.amin(dim=-2), uv.amax(dim=-2)
    center = (lo + hi) / 2.0
    scale_t = torch.as_tensor(scale, dtype=uv.dtype, device=uv.device)
    side = (hi - lo).amax(-1) * scale_t
    side = side.clamp_min(min_side)
    box = square_box(center, side)
    M = box_to_matrix(box, out_size)
    return CropTransform(M=M, K_crop=M @ K, box=box, size=int(out_size))


def map_points(uv: Tensor, M: Tensor) -> Tensor:
    """uv (B,N,2) image px -> (B,N,2) crop px (homogeneous apply of M (B,3,3))."""
    p = uv @ M[..., :2, :2].transpose(-1, -2) + M[..., None, :2, 2]
    w = uv @ M[..., 2:3, :2].transpose(-1, -2) + M[..., None, 2:3, 2]
    return p / w


def unmap_points(uv_crop: Tensor, M: Tensor) -> Tensor:
    """uv_crop (B,N,2) crop px -> (B,N,2) image px (inverse of map_points)."""
    return map_points(uv_crop, torch.linalg.inv(M))


def crop_images(images: Tensor, M: Tensor, size: int, pad: float = 0.5, mode: str = "bilinear") -> Tensor:
    """images (B,C,H,W) (or (B,H,W)) -> (B,C,size,size) (or (B,size,size)): crop pixel (i, j) samples
    the image at unmap((j, i)).

    Out-of-image samples are `pad` (grey 0.5 ~ 128/255 for RGB in [0,1]); bilinear samples straddling the
    image border blend with pad. Use mode="nearest" for masks/depth (and pad=0 for depth). Bool and
    integer inputs are sampled with nearest, keep their dtype and are padded with 0.
    """
    if mode not in ("bilinear", "nearest"):
        raise ValueError(f"crop_images: mode {mode!r} not in ('bilinear', 'nearest')")
    squeeze = images.dim() == 3
    x = images[:, None] if squeeze else images
    B, C, H, W = x.shape
    if M.shape[0] != B and B == 1:
        x = x.expand(M.shape[0], -1, -1, -1)
        B = M.shape[0]
    in_dtype = x.dtype
    is_float = x.is_floating_point()
    work = M.dtype if M.is_floating_point() else torch.float32
    if not is_float:
        mode, pad = "nearest", 0.0
    x = x.to(work)
    g = pixel_grid(size, size, M.device, work).reshape(1, size * size, 2).expand(B, -1, -1)
    src = unmap_points(g, M.to(work)).reshape(B, size, size, 2)
    wh = torch.tensor([W, H], dtype=work, device=M.device)
    grid = (src + 0.5) / wh * 2.0 - 1.0
    out = F.grid_sample(x, grid, mode=mode, padding_mode="zeros", align_corners=False)
    if pad != 0.0:
        # Coverage: the fraction of each sample that came from inside the image.
        ones = torch.ones_like(x[:, :1])
        cov = F.grid_sample(ones, grid, mode=mode, padding_mode="zeros", align_corners=False)
        out = out + pad * (1.0 - cov)
    if not is_float:
        out = out.round().to(in_dtype) if in_dtype != torch.bool else out > 0.5
    elif out.dtype != in_dtype:
        out = out.to(in_dtype)
    return out[:, 0] if squeeze else out

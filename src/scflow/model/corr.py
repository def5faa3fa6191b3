"""All-pairs correlation volume (RAFT), built once per forward pass, and its windowed bilinear lookup.

Pixel convention as everywhere in scflow: pixel centres at integer coordinates. Pooled level l pixel j
covers level-0 pixels [2^l j, 2^l (j+1)), so a level-0 coordinate x sits at (x + 0.5) / 2^l - 0.5 there.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor


def all_pairs_correlation(f1: Tensor, f2: Tensor) -> Tensor:
    """f1, f2 (B,C,h,w) -> corr (B*h*w, 1, h, w): <f1(p), f2(q)> / sqrt(C) for every source pixel p."""
    B, C, h, w = f1.shape
    corr = f1.flatten(2).transpose(1, 2) @ f2.flatten(2)  # (B, h*w, h*w): one batched matmul
    return (corr / math.sqrt(C)).reshape(B * h * w, 1, h, w)


def correlation_pyramid(corr: Tensor, levels: int) -> list[Tensor]:
    """corr (B*h*w,1,h,w) -> [corr, pool2(corr), ...] (levels entries), pooling the target dims only."""
    pyr = [corr]
    for _ in range(levels - 1):
        pyr.append(F.avg_pool2d(pyr[-1], 2, stride=2))
    return pyr


def _window(radius: int, device, dtype) -> Tensor:
    """(2r+1, 2r+1, 2) offsets (dx, dy), row-major over dy then dx."""
    d = torch.arange(-radius, radius + 1, device=device, dtype=dtype)
    dy, dx = torch.meshgrid(d, d, indexing="ij")
    return torch.stack([dx, dy], -1)


def lookup_correlation(pyramid: list[Tensor], coords: Tensor, radius: int) -> Tensor:
    """Sample a (2r+1)^2 window around `coords` on every level.

    pyramid: from correlation_pyramid; coords (B,2,h,w) target positions (u, v) in level-0 pixels of f2
    -> (B, levels*(2r+1)^2, h, w). Out-of-volume samples are 0.
    """
    B, _, h, w = coords.shape
    n = B * h * w
    centre = coords.permute(0, 2, 3, 1).reshape(n, 1, 1, 2)
    win = _window(radius, coords.device, coords.dtype)
    out = []
    for lvl, corr in enumerate(pyramid):  # a loop over the (few) pyramid levels only
        Hl, Wl = corr.shape[-2:]
        scale = 2.0 / torch.tensor([Wl, Hl], device=coords.device, dtype=coords.dtype)
        # normalised grid of level-l pixel (x + 0.5) / 2^l - 0.5 + offset: ((.) + 0.5) * 2 / size - 1,
        # with the centre part on the small (n,1,1,2) tensor and one broadcast add for the window.
        c = (centre + 0.5) * (scale / 2**lvl) - 1.0
        grid = c + win * scale
        s = F.grid_sample(corr, grid.to(corr.dtype), mode="bilinear", padding_mode="zeros", align_corners=False)
        out.append(s.reshape(B, h, w, -1))
    return torch.cat(out, -1).permute(0, 3, 1, 2).contiguous()


class CorrBlock:
    """The correlation pyramid of one forward pass; call with coords (B,2,h,w) to look it up."""

    def __init__(self, f1: Tensor, f2: Tensor, levels: int, radius: int):
        self.radius = radius
        self.pyramid = correlation_pyramid(all_pairs_correlation(f1, f2), levels)

    @staticmethod
    def planes(levels: int, radius: int) -> int:
        """Channels of one lookup."""
        return levels * (2 * radius + 1) ** 2

    def __call__(self, coords: Tensor) -> Tensor:
        return lookup_correlation(self.pyramid, coords, self.radius)

"""Recurrent update block (RAFT basic): motion encoder, separable ConvGRU, flow head; plus the authors'
visibility-mask head and RAFT's optional convex-upsampling mask. All at 1/8 resolution."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class MotionEncoder(nn.Module):
    """(corr (B,P,h,w), flow (B,2,h,w)) -> motion features (B,out_dim,h,w); the last 2 channels are flow."""

    def __init__(self, corr_planes: int, dims: tuple, out_dim: int):
        super().__init__()
        c1, c2, f1, f2 = dims
        self.convc1 = nn.Conv2d(corr_planes, c1, 1)
        self.convc2 = nn.Conv2d(c1, c2, 3, padding=1)
        self.convf1 = nn.Conv2d(2, f1, 7, padding=3)
        self.convf2 = nn.Conv2d(f1, f2, 3, padding=1)
        self.conv = nn.Conv2d(c2 + f2, out_dim - 2, 3, padding=1)

    def forward(self, corr: Tensor, flow: Tensor) -> Tensor:
        c = F.relu(self.convc2(F.relu(self.convc1(corr))))
        f = F.relu(self.convf2(F.relu(self.convf1(flow))))
        return torch.cat([F.relu(self.conv(torch.cat([c, f], 1))), flow], 1)


class SepConvGRU(nn.Module):
    """ConvGRU applied twice: 1x5 (horizontal) then 5x1 (vertical) kernels. The update (z) and reset (r)
    gates of each pass share one convolution of 2*hidden outputs (the same maths as two, fewer calls)."""

    def __init__(self, hidden: int, inp: int):
        super().__init__()
        cin = hidden + inp
        self.zr1 = nn.Conv2d(cin, 2 * hidden, (1, 5), padding=(0, 2))
        self.q1 = nn.Conv2d(cin, hidden, (1, 5), padding=(0, 2))
        self.zr2 = nn.Conv2d(cin, 2 * hidden, (5, 1), padding=(2, 0))
        self.q2 = nn.Conv2d(cin, hidden, (5, 1), padding=(2, 0))

    @staticmethod
    def _step(h: Tensor, x: Tensor, czr: nn.Module, cq: nn.Module) -> Tensor:
        z, r = torch.sigmoid(czr(torch.cat([h, x], 1))).chunk(2, 1)
        q = torch.tanh(cq(torch.cat([r * h, x], 1)))
        return h + z * (q - h)  # (1 - z) h + z q

    def forward(self, h: Tensor, x: Tensor) -> Tensor:
        h = self._step(h, x, self.zr1, self.q1)
        return self._step(h, x, self.zr2, self.q2)


def _head(cin: int, mid: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, mid, 3, padding=1), nn.ReLU(), nn.Conv2d(mid, cout, 3, padding=1))


class UpdateBlock(nn.Module):
    """One recurrent step: (h, context, corr, flow) -> (h, delta flow, mask logits | None, up-mask | None)."""

    def __init__(
        self,
        corr_planes: int,
        hidden: int,
        context: int,
        motion_dims: tuple,
        motion_out: int,
        flow_head_dim: int,
        mask_head_dim: int | None,
        convex: bool,
    ):
        super().__init__()
        self.motion = MotionEncoder(corr_planes, motion_dims, motion_out)
        self.gru = SepConvGRU(hidden, context + motion_out)
        self.flow_head = _head(hidden, flow_head_dim, 2)
        self.mask_head = None if mask_head_dim is None else _head(hidden, mask_head_dim, 1)
        self.up_mask = None
        if convex:
            self.up_mask = nn.Sequential(nn.Conv2d(hidden, 256, 3, padding=1), nn.ReLU(), nn.Conv2d(256, 64 * 9, 1))

    def forward(self, h: Tensor, ctx: Tensor, corr: Tensor, flow: Tensor):
        h = self.gru(h, torch.cat([ctx, self.motion(corr, flow)], 1))
        delta = self.flow_head(h)
        mask = None if self.mask_head is None else self.mask_head(h)
        # RAFT scales the upsampling mask by 0.25 to balance its gradients.
        up = None if self.up_mask is None else 0.25 * self.up_mask(h)
        return h, delta, mask, up


def upsample_bilinear(x: Tensor, factor: int = 8, scale_values: bool = True) -> Tensor:
    """(B,C,h,w) -> (B,C,h*f,w*f), pixel-centre consistent (align_corners=False); flow values times f."""
    up = F.interpolate(x, scale_factor=factor, mode="bilinear", align_corners=False)
    return up * factor if scale_values else up


def upsample_convex(flow: Tensor, mask: Tensor, factor: int = 8) -> Tensor:
    """RAFT convex upsampling: flow (B,2,h,w), mask (B,9*f*f,h,w) -> (B,2,h*f,w*f) (values times f)."""
    B, _, h, w = flow.shape
    m = torch.softmax(mask.view(B, 1, 9, factor, factor, h, w), dim=2)
    nb = F.unfold(factor * flow, 3, padding=1).view(B, 2, 9, 1, 1, h, w)
    up = (m * nb).sum(2)  # (B,2,f,f,h,w)
    return up.permute(0, 1, 4, 2, 5, 3).reshape(B, 2, h * factor, w * factor)

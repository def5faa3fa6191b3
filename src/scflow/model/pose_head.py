"""Pose regressor: (GRU hidden state, residual flow, visibility mask) at 1/8 -> residual pose (6D rotation,
DeepIM-style translation update). Output layers start at the identity update, so an untrained head leaves
the pose unchanged; a per-class head keeps one output slot per object, gathered per sample."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from scflow.geometry import IDENTITY_6D


def _conv_out(s: int) -> int:
    """Spatial size after a 3x3, stride-2, padding-1 convolution."""
    return (s - 1) // 2 + 1


class _Trunk(nn.Module):
    """Three 3x3 stride-2 convs (GroupNorm, ReLU) then two FC layers (ReLU) -> (B, fc_dims[-1])."""

    def __init__(self, cin: int, conv_dim: int, fc_dims: tuple, spatial: int):
        super().__init__()
        groups = max(1, conv_dim // 16)
        layers = []
        for i in range(3):
            layers += [
                nn.Conv2d(cin if i == 0 else conv_dim, conv_dim, 3, stride=2, padding=1),
                nn.GroupNorm(groups, conv_dim),
                nn.ReLU(),
            ]
            spatial = _conv_out(spatial)
        self.convs = nn.Sequential(*layers)
        self.fc = nn.Sequential(
            nn.Linear(conv_dim * spatial * spatial, fc_dims[0]), nn.ReLU(), nn.Linear(fc_dims[0], fc_dims[1]), nn.ReLU()
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.fc(self.convs(x).flatten(1))


def _identity_linear(cin: int, slots: int, bias_row: tuple) -> nn.Linear:
    """Zero weights and a bias of `bias_row` per slot: every slot outputs the identity update at init."""
    lin = nn.Linear(cin, slots * len(bias_row))
    nn.init.zeros_(lin.weight)
    with torch.no_grad():
        lin.bias.copy_(torch.tensor(bias_row, dtype=lin.bias.dtype).repeat(slots))
    return lin


class PoseHead(nn.Module):
    """forward(h (B,hidden,h,w), flow (B,2,h,w), mask (B,1,h,w) | None, obj_index (B,) long)
    -> (rot6d (B,6), d (B,3)) for geometry.apply_pose_update."""

    def __init__(
        self,
        hidden: int,
        spatial: int,
        flow_dim: int,
        mask_dim: int | None,
        conv_dim: int,
        fc_dims: tuple,
        slots: int = 1,
        branches: str = "shared",
    ):
        super().__init__()
        self.slots = slots
        self.flow_enc = nn.Sequential(
            nn.Conv2d(2, flow_dim, 7, padding=3), nn.ReLU(), nn.Conv2d(flow_dim, flow_dim, 3, padding=1), nn.ReLU()
        )
        self.mask_enc = None
        if mask_dim is not None:
            self.mask_enc = nn.Sequential(
                nn.Conv2d(1, mask_dim, 3, padding=1), nn.ReLU(), nn.Conv2d(mask_dim, mask_dim, 3, padding=1), nn.ReLU()
            )
        cin = hidden + flow_dim + (mask_dim or 0)
        self.trunk = _Trunk(cin, conv_dim, fc_dims, spatial)
        # "separate": the paper's two networks of the same architecture; "shared": the authors' one trunk.
        self.trunk_t = _Trunk(cin, conv_dim, fc_dims, spatial) if branches == "separate" else None
        self.rot_out = _identity_linear(fc_dims[1], slots, IDENTITY_6D)
        self.trans_out = _identity_linear(fc_dims[1], slots, (0.0, 0.0, 0.0))

    def forward(self, h: Tensor, flow: Tensor, mask: Tensor | None, obj_index: Tensor) -> tuple[Tensor, Tensor]:
        feats = [h, self.flow_enc(flow)]
        if self.mask_enc is not None:
            feats.append(self.mask_enc(mask))
        x = torch.cat(feats, 1)
        z_r = self.trunk(x)
        z_t = z_r if self.trunk_t is None else self.trunk_t(x)
        rot = self.rot_out(z_r).view(-1, self.slots, 6)
        trans = self.trans_out(z_t).view(-1, self.slots, 3)
        # Per-sample slot: each sample uses the output of its own class (authors used sample 0's for all).
        idx = obj_index.to(device=h.device, dtype=torch.long).reshape(-1)
        if self.slots == 1:
            idx = torch.zeros_like(idx)
        ar = torch.arange(rot.shape[0], device=h.device)
        return rot[ar, idx], trans[ar, idx]

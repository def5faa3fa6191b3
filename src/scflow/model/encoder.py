"""RAFT "basic" encoders: 7x7 stride-2 stem, three residual stages (strides 1, 2, 2), 1x1 projection.

The same module serves as the shared feature encoder (InstanceNorm) and as the context encoder
(BatchNorm by default) of the rendered crop; output stride 8.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


def make_norm(kind: str, ch: int) -> nn.Module:
    """Normalisation layer by name: "instance" (no affine, as RAFT), "batch", "group" (ch/8 groups), "none"."""
    if kind == "instance":
        # Same maths as nn.InstanceNorm2d(ch) (no affine, no running stats), about 2x faster on CPU.
        return nn.GroupNorm(ch, ch, affine=False)
    if kind == "batch":
        return nn.BatchNorm2d(ch)
    if kind == "group":
        return nn.GroupNorm(max(1, ch // 8), ch)
    return nn.Identity()


class ResidualBlock(nn.Module):
    """Two 3x3 convs with norm + ReLU, 1x1 projection on the skip when the shape changes."""

    def __init__(self, cin: int, cout: int, norm: str, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride=stride, padding=1)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1)
        self.norm1, self.norm2 = make_norm(norm, cout), make_norm(norm, cout)
        self.down = None
        if stride != 1 or cin != cout:
            self.down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride=stride), make_norm(norm, cout))

    def forward(self, x: Tensor) -> Tensor:
        y = torch.relu(self.norm1(self.conv1(x)))
        y = torch.relu(self.norm2(self.conv2(y)))
        return torch.relu(y + (x if self.down is None else self.down(x)))


class BasicEncoder(nn.Module):
    """(B,3,S,S) image in [0,1] -> (B,out_dim,S/8,S/8)."""

    def __init__(self, out_dim: int, widths: tuple = (64, 96, 128), norm: str = "instance"):
        super().__init__()
        w0, w1, w2 = widths
        self.stem = nn.Sequential(nn.Conv2d(3, w0, 7, stride=2, padding=3), make_norm(norm, w0), nn.ReLU())
        self.layers = nn.Sequential(
            ResidualBlock(w0, w0, norm),
            ResidualBlock(w0, w0, norm),
            ResidualBlock(w0, w1, norm, stride=2),
            ResidualBlock(w1, w1, norm),
            ResidualBlock(w1, w2, norm, stride=2),
            ResidualBlock(w2, w2, norm),
        )
        self.proj = nn.Conv2d(w2, out_dim, 1)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
                nn.init.zeros_(m.bias)

    def forward(self, img: Tensor) -> Tensor:
        # RAFT normalises images to [-1, 1].
        return self.proj(self.layers(self.stem(2.0 * img - 1.0)))

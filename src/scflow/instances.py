"""Which instances can be refined at all: the checks every refiner runs before it crops (the network's
`scflow.refine.Refiner`, the baseline and the polish, `scflow.baseline`).

pipeline: BOP data -> **instance checks** -> crop -> render -> ...

An instance that fails a check passes through unchanged with a one-line reason (what `scflow refine` warns),
never a crop of nothing or a pose from noise.
"""

from __future__ import annotations

import torch
from torch import Tensor

# Below this many pixels of the projected box inside the image a crop holds no usable evidence.
MIN_VISIBLE_AREA_PX = 100.0
# Model points nearer than this (mm) to the camera plane make the projection (and the crop) meaningless.
MIN_DEPTH_MM = 1.0


def instance_problems(
    points: Tensor,
    T: Tensor,
    K: Tensor,
    hw: Tensor,
    min_area: float = MIN_VISIBLE_AREA_PX,
    min_depth: float = MIN_DEPTH_MM,
) -> list[str | None]:
    """Why each instance cannot be refined, or None: points (N,P,3) model mm, T (N,4,4), K (N,3,3),
    hw (N,2) image (H, W). Checks, in order: non-finite pose or K, a model point behind (or within
    `min_depth` of) the camera plane, a projected box outside the image, and fewer than `min_area` pixels
    of the projected box inside the image."""
    out: list[str | None] = []
    T, K, points = T.double(), K.double(), points.double()
    finite = torch.isfinite(T).flatten(1).all(1) & torch.isfinite(K).flatten(1).all(1)
    Ts = torch.where(finite[:, None, None], T, torch.eye(4, dtype=T.dtype).expand_as(T))
    Xc = points @ Ts[:, :3, :3].transpose(1, 2) + Ts[:, None, :3, 3]
    zmin = Xc[..., 2].min(dim=1).values
    z = Xc[..., 2].clamp_min(1e-9)
    Ks = torch.where(finite[:, None, None], K, torch.eye(3, dtype=K.dtype).expand_as(K))
    u = Ks[:, None, 0, 0] * Xc[..., 0] / z + Ks[:, None, 0, 2]
    v = Ks[:, None, 1, 1] * Xc[..., 1] / z + Ks[:, None, 1, 2]
    H, W = hw[:, 0].double(), hw[:, 1].double()
    # Box of pixel-centre coordinates covered; the image spans [-0.5, W-0.5] x [-0.5, H-0.5].
    x0 = u.min(1).values.clamp(min=-0.5)
    x1 = torch.minimum(u.max(1).values, W - 0.5)
    y0 = v.min(1).values.clamp(min=-0.5)
    y1 = torch.minimum(v.max(1).values, H - 0.5)
    area = (x1 - x0).clamp_min(0) * (y1 - y0).clamp_min(0)
    for i in range(T.shape[0]):
        if not bool(finite[i]):
            out.append("pose or intrinsics contain NaN/inf")
        elif float(zmin[i]) < min_depth:
            out.append(f"behind the camera (nearest model point at z = {float(zmin[i]):.1f} mm)")
        elif float(x1[i]) <= float(x0[i]) or float(y1[i]) <= float(y0[i]):
            out.append(
                f"projects outside the {int(W[i])}x{int(H[i])} image "
                f"(box u {float(u[i].min()):.0f}..{float(u[i].max()):.0f}, "
                f"v {float(v[i].min()):.0f}..{float(v[i].max()):.0f})"
            )
        elif float(area[i]) < min_area:
            out.append(f"covers only {float(area[i]):.0f} px of the image (< {min_area:.0f})")
        else:
            out.append(None)
    return out

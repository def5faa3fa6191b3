"""The PnP pose path (PFA-style): 2D-3D correspondences from a flow and the rendered depth at the reference
pose, solved with OpenCV RANSAC + EPnP. No gradients; a per-sample loop over the batch (OpenCV is per
problem), never over pixels."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch import Tensor

from scflow.geometry import pixel_grid


@dataclass
class PnPParams:
    """RANSAC-PnP settings (PFA): EPnP, 3 px, 100 iterations, <= 1000 random correspondences, >= 6."""

    reproj_px: float = 3.0
    iters: int = 100
    max_points: int = 1000
    min_points: int = 6
    seed: int = 0


def correspondences(flow: Tensor, X: Tensor, valid: Tensor) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """flow (B,2,H,W) render -> real, X (B,H,W,3) model points of the render, valid (B,H,W)
    -> per sample (points3d (n,3) float64, points2d (n,2) float64): X at (u,v) matches (u,v) + flow."""
    B, _, H, W = flow.shape
    uv = pixel_grid(H, W, flow.device, flow.dtype)[None] + flow.permute(0, 2, 3, 1)  # (B,H,W,2)
    p3, p2 = [], []
    for b in range(B):
        m = valid[b].bool()
        p3.append(X[b][m].detach().double().cpu().numpy())
        p2.append(uv[b][m].detach().double().cpu().numpy())
    return p3, p2


def solve_pnp_ransac(
    p3: np.ndarray, p2: np.ndarray, K: np.ndarray, params: PnPParams, rng: np.random.Generator
) -> np.ndarray | None:
    """(n,3) model mm, (n,2) px, K (3,3) -> pose (4,4) float64, or None when fewer than min_points
    correspondences (or inliers), or OpenCV fails or puts the object behind the camera."""
    n = len(p3)
    if n < params.min_points:
        return None
    if n > params.max_points:
        sel = rng.choice(n, params.max_points, replace=False)
        p3, p2 = p3[sel], p2[sel]
    try:
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            np.ascontiguousarray(p3),
            np.ascontiguousarray(p2),
            K.astype(np.float64),
            None,
            iterationsCount=params.iters,
            reprojectionError=params.reproj_px,
            flags=cv2.SOLVEPNP_EPNP,
        )
    except cv2.error:
        return None
    if not ok or inliers is None or len(inliers) < params.min_points:
        return None
    R, _ = cv2.Rodrigues(rvec)
    t = tvec.reshape(3)
    if not (np.isfinite(R).all() and np.isfinite(t).all()) or t[2] <= 0:
        return None
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


@torch.no_grad()
def pnp_poses(
    flow: Tensor, X: Tensor, valid: Tensor, K: Tensor, T_prev: Tensor, params: PnPParams | None = None
) -> tuple[Tensor, Tensor]:
    """Poses from flow correspondences: flow (B,2,H,W), X (B,H,W,3), valid (B,H,W), K (B,3,3),
    T_prev (B,4,4) -> (T (B,4,4) like T_prev, ok (B,) bool). Failed samples keep T_prev."""
    params = params or PnPParams()
    rng = np.random.default_rng(params.seed)
    p3, p2 = correspondences(flow, X, valid)
    Ks = K.detach().double().cpu().numpy()
    out = T_prev.detach().clone()
    ok = torch.zeros(len(p3), dtype=torch.bool)
    for b in range(len(p3)):
        T = solve_pnp_ransac(p3[b], p2[b], Ks[b], params, rng)
        if T is not None:
            out[b] = torch.from_numpy(T).to(out)
            ok[b] = True
    return out, ok


__all__ = ["PnPParams", "correspondences", "solve_pnp_ransac", "pnp_poses"]

"""A differentiable pose solver on the flow (config `pose="gn"`): a departure from the paper, named here.

The paper's pose regressor learns the flow -> pose mapping from data, and needs on the order of 10^5 crops
before it beats the initial pose (README, "How scflow differs"). This layer instead solves for the pose
whose reprojection of the rendered object points matches the flow, with a few weighted Gauss-Newton
(Levenberg-Marquardt) steps. It has no parameters, so it is right from the first step; gradients of the
pose loss flow through the solve into the flow (as in the BD-PnP layer of Lipson et al., "Coupled
Iterative Refinement for 6D Multi-Object Pose Estimation", CVPR 2022). Unlike RANSAC-PnP it is batched,
runs on any device, and never leaves torch.

Update parametrisation: rotation about the object origin in the camera frame, then a translation:
    Y' = Exp(w) (Y - t) + t + v,   i.e. R' = Exp(w) R,  t' = t + v,
so w (radians) is about the object, not the camera, and v is in mm.
"""

from __future__ import annotations

import torch
from torch import Tensor

from scflow.geometry import _skew, axis_angle_to_matrix, make_pose, project


def projection_jacobian(Y: Tensor, K: Tensor) -> Tensor:
    """d(project(Y, K))/dY: Y (B,N,3) camera frame, K (B,3,3) -> (B,N,2,3). Any K (skew included)."""
    p = Y @ K.transpose(-1, -2)  # (B,N,3)
    z = p[..., 2:3].clamp_min(1e-6)
    uv = p[..., :2] / z
    # d(p_i / p_2)/dY = (K_i - uv_i K_2) / p_2
    return (K[:, None, :2, :] - uv[..., :, None] * K[:, None, 2:3, :]) / z[..., None]


def pose_residual_jacobian(
    T: Tensor, X: Tensor, target: Tensor, K: Tensor, coeff: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """Residuals and Jacobian of correspondences that are linear combinations of projections.

    T (B,4,4); X (B,N,G,3) model points, G per correspondence; coeff (B,N,G) (None: all 1);
    target (B,N,2) px; K (B,3,3) -> (r (B,N,2) = sum_g coeff_g project(T X_g) - target,
    J (B,N,2,6) = dr/d(w, v) at 0, z (B,N,G) depths of T X). G = 1, coeff = 1: plain 2D-3D matches.
    """
    P = X @ T[:, None, :3, :3].transpose(-1, -2)  # R X: the point about the object origin
    Y = P + T[:, None, None, :3, 3]
    c = torch.ones_like(Y[..., 0]) if coeff is None else coeff
    r = (project(Y.flatten(1, 2), K).unflatten(1, Y.shape[1:3]) * c[..., None]).sum(2) - target
    dY = torch.cat([-_skew(P), torch.eye(3, dtype=X.dtype, device=X.device).expand(P.shape + (3,))], -1)
    Jp = projection_jacobian(Y.flatten(1, 2), K).unflatten(1, Y.shape[1:3])  # (B,N,G,2,3)
    J = ((Jp @ dY) * c[..., None, None]).sum(2)  # (B,N,2,6)
    return r, J, Y[..., 2]


def gauss_newton_pose(
    T: Tensor,
    X: Tensor,
    target: Tensor,
    weight: Tensor,
    K: Tensor,
    steps: int = 3,
    damping: float = 1e-3,
    huber_px: float = 4.0,
    min_points: int = 6,
    max_angle: float = 0.5,
    max_trans: float = 0.5,
    coeff: Tensor | None = None,
) -> Tensor:
    """Refine T so that the projections of X match target in the weighted least-squares sense.

    T (B,4,4) start pose; X (B,N,3) model points, or (B,N,G,3) with coeff (B,N,G) for correspondences
    that are combinations of G projections (see pose_residual_jacobian); target (B,N,2) pixel positions;
    weight (B,N) >= 0 (0 = unused); K (B,3,3). Returns (B,4,4), differentiable in target, weight and X.
    Each step: Huber-reweighted (IRLS, weights detached) normal equations, Jacobi-scaled, with
    Levenberg-Marquardt damping `damping` on the scaled diagonal. Samples with fewer than `min_points`
    weighted correspondences keep their pose. One step is bounded to `max_angle` radians and a translation
    of `max_trans` times the current depth, so a wild flow early in training cannot throw the pose behind
    the camera.
    """
    if X.dim() == 3:
        X = X[:, :, None]
    eye6 = torch.eye(6, dtype=X.dtype, device=X.device)
    enough = (weight > 0).sum(1) >= min_points  # (B,)
    for _ in range(steps):
        r, J, z = pose_residual_jacobian(T, X, target, K, coeff)
        w = weight * (z > 1e-3).all(-1).to(weight.dtype)
        if huber_px > 0:
            rn = torch.linalg.vector_norm(r.detach(), dim=-1)
            w = w * (huber_px / rn.clamp_min(huber_px))
        Jw = J * w[..., None, None]
        H = torch.einsum("bnki,bnkj->bij", Jw, J)  # (B,6,6)
        g = torch.einsum("bnki,bnk->bi", Jw, r)  # (B,6)
        s = torch.rsqrt(torch.diagonal(H, dim1=-2, dim2=-1).clamp_min(1e-12))  # Jacobi scaling
        Hs = H * s[:, :, None] * s[:, None, :] + damping * eye6
        xi = -torch.linalg.solve(Hs, (g * s)[..., None])[..., 0] * s
        xi = torch.where(enough[:, None], xi, torch.zeros_like(xi))
        T = _apply_step(T, xi, max_angle, max_trans)
    return T


def _apply_step(T: Tensor, xi: Tensor, max_angle: float, max_trans: float) -> Tensor:
    """T (B,4,4), xi (B,6) = (w, v) -> (Exp(w) R, t + v), with |w| and |v| bounded (see gauss_newton_pose)."""
    w, v = xi[:, :3], xi[:, 3:]
    t = T[:, :3, 3]
    wn = torch.linalg.vector_norm(w, dim=-1, keepdim=True)
    w = w * (max_angle / wn.clamp_min(max_angle))
    vmax = max_trans * t[:, 2:3].abs().detach()
    vn = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    v = v * (vmax / torch.maximum(vn, vmax).clamp_min(1e-12))
    return make_pose(axis_angle_to_matrix(w) @ T[:, :3, :3], t + v)


def cell_correspondences(Xc: Tensor, vc: Tensor, uv: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The 1/8 cells as correspondences with exactly the meaning of scflow.model.scflow.low_res_pose_flow.

    Xc (B,h*w*4,3), vc (B,h*w*4), uv (h*w*4,2) from cell_centre_points -> (X (B,h*w,4,3),
    coeff (B,h*w,4) = valid/4, base (B,h*w,2) = sum_g coeff_g uv_g). Cell n matches a flow when
    sum_g coeff_g (project(T X_g) - uv_g) = 8 flow_n, i.e. low_res_pose_flow(T) == flow there, so the
    solver's fixed point is the pose whose pose-induced flow (the next lookup) is the network's flow.
    Fixed through the GRU loop: made once, with the targets of each iteration from cell_targets.
    """
    B = Xc.shape[0]
    coeff = vc.reshape(B, -1, 4) / 4.0
    return Xc.reshape(B, -1, 4, 3), coeff, (coeff[..., None] * uv.reshape(1, -1, 4, 2)).sum(2)


def cell_targets(base: Tensor, flow_low: Tensor) -> Tensor:
    """Targets (B,h*w,2) of cell_correspondences for a 1/8 flow (B,2,h,w) in 1/8 px."""
    return base + 8.0 * flow_low.permute(0, 2, 3, 1).reshape(base.shape)

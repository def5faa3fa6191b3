"""The differentiable Gauss-Newton pose layer (pose="gn"): Jacobians against autograd, exact recovery of a
known pose from exact correspondences, robustness, gradients, and its wiring into SCFlow."""

import math

import torch

from scflow.config import get_preset
from scflow.geometry import (
    axis_angle_to_matrix,
    depth_to_object_points,
    geodesic_angle,
    make_pose,
    project,
    transform_points,
)
from scflow.model import SCFlow
from scflow.model.gauss_newton import (
    cell_correspondences,
    cell_targets,
    gauss_newton_pose,
    pose_residual_jacobian,
    projection_jacobian,
)
from scflow.model.scflow import cell_centre_points, low_res_pose_flow


def _K(B, f=600.0, c=64.0, dtype=torch.float64):
    return torch.tensor([[f, 0.0, c], [0.0, f * 1.02, c - 3.0], [0.0, 0.0, 1.0]], dtype=dtype).repeat(B, 1, 1)


def _problem(B=3, N=300, seed=0, dtype=torch.float64, rot_deg=15.0):
    """Points of a 100 mm object at ~700 mm, a true pose and a start pose off by the paper's noise scale."""
    g = torch.Generator().manual_seed(seed)
    X = (torch.rand(B, N, 3, generator=g, dtype=dtype) - 0.5) * 100.0
    R = axis_angle_to_matrix(torch.randn(B, 3, generator=g, dtype=dtype))
    t = torch.tensor([10.0, -20.0, 700.0], dtype=dtype) + torch.randn(B, 3, generator=g, dtype=dtype) * 5
    T_true = make_pose(R, t)
    dR = axis_angle_to_matrix(torch.randn(B, 3, generator=g, dtype=dtype) * math.radians(rot_deg))
    dt = torch.randn(B, 3, generator=g, dtype=dtype) * torch.tensor([15.0, 15.0, 50.0], dtype=dtype)
    T0 = make_pose(dR @ R, t + dt)
    K = _K(B, dtype=dtype)
    return X, T_true, T0, K, project(transform_points(T_true, X), K)


def test_projection_jacobian_matches_autograd():
    K = _K(1)
    K[0, 0, 1] = 2.5  # a skewed K too
    Y = torch.tensor([[[30.0, -12.0, 650.0], [-40.0, 25.0, 720.0]]], dtype=torch.float64)
    J = projection_jacobian(Y, K)
    for n in range(2):
        ref = torch.autograd.functional.jacobian(lambda y: project(y[None, None], K)[0, 0], Y[0, n])
        assert torch.allclose(J[0, n], ref, atol=1e-12)


def test_pose_jacobian_matches_finite_differences():
    X, T_true, T0, K, target = _problem(B=1, N=5)
    r0, J, _ = pose_residual_jacobian(T0, X, target, K)
    eps = 1e-6
    for i in range(6):
        xi = torch.zeros(6, dtype=torch.float64)
        xi[i] = eps
        R = axis_angle_to_matrix(xi[None, :3]) @ T0[:, :3, :3]
        T = make_pose(R, T0[:, :3, 3] + xi[None, 3:])
        r1, _, _ = pose_residual_jacobian(T, X, target, K)
        assert torch.allclose((r1 - r0) / eps, J[..., i], atol=1e-4, rtol=1e-5)


def test_recovers_the_true_pose_from_exact_correspondences():
    X, T_true, T0, K, target = _problem(B=4)
    T = gauss_newton_pose(T0, X, target, torch.ones(X.shape[:2], dtype=X.dtype), K, steps=12, damping=1e-6)
    assert float((T[:, :3, 3] - T_true[:, :3, 3]).norm(dim=-1).max()) < 1e-3  # mm
    assert float(geodesic_angle(T[:, :3, :3], T_true[:, :3, :3]).max()) < 1e-6  # rad
    assert torch.allclose(T[:, :3, :3].transpose(1, 2) @ T[:, :3, :3], torch.eye(3, dtype=X.dtype), atol=1e-12)


def test_three_steps_are_enough_in_float32():
    X, T_true, T0, K, target = _problem(B=4, dtype=torch.float32)
    T = gauss_newton_pose(T0, X, target, torch.ones(X.shape[:2]), K, steps=3)
    assert float((T[:, :3, 3] - T_true[:, :3, 3]).norm(dim=-1).max()) < 0.5
    assert float(geodesic_angle(T[:, :3, :3], T_true[:, :3, :3]).max()) < math.radians(0.1)


def test_zero_weight_points_and_huber_resist_outliers():
    X, T_true, T0, K, target = _problem(B=2)
    bad = torch.zeros(X.shape[:2], dtype=torch.bool)
    bad[:, ::5] = True  # 20% gross outliers, 30-60 px off
    noisy = target + bad[..., None] * (30.0 + 30.0 * torch.rand(target.shape, dtype=X.dtype))
    w = torch.ones(X.shape[:2], dtype=X.dtype)
    T_w = gauss_newton_pose(T0, X, noisy, w * ~bad, K, steps=10)  # weights exclude them: exact
    assert float((T_w[:, :3, 3] - T_true[:, :3, 3]).norm(dim=-1).max()) < 1e-2
    T_h = gauss_newton_pose(T0, X, noisy, w, K, steps=10, huber_px=2.0)
    T_l2 = gauss_newton_pose(T0, X, noisy, w, K, steps=10, huber_px=0.0)
    err = lambda T: float((T[:, :3, 3] - T_true[:, :3, 3]).norm(dim=-1).mean())  # noqa: E731
    assert err(T_h) < 0.5 * err(T_l2)


def test_too_few_points_and_wild_targets_keep_the_pose_finite():
    X, T_true, T0, K, target = _problem(B=2, N=20)
    w = torch.zeros(2, 20, dtype=X.dtype)
    w[0, :5] = 1.0  # sample 0: 5 points < 6
    w[1] = 1.0
    wild = target.clone()
    wild[1] = 1e6 * torch.randn_like(wild[1])  # sample 1: nonsense targets
    T = gauss_newton_pose(T0, X, wild, w, K, steps=3)
    assert torch.equal(T[0], T0[0])
    assert torch.isfinite(T).all() and float(T[1, 2, 3]) > 0  # bounded steps: still in front of the camera


def test_gradients_reach_targets_and_weights():
    X, T_true, T0, K, target = _problem(B=1, N=12)
    tgt = (target + torch.randn_like(target)).requires_grad_(True)
    w = torch.rand(1, 12, dtype=X.dtype).add(0.5).requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda a, b: gauss_newton_pose(T0, X, a, b, K, steps=2, huber_px=0.0), (tgt, w), atol=1e-5
    )


def test_flow_targets_order_matches_cell_centre_points():
    """GN on the exact low-resolution pose-induced flow lands on that pose (cell order, x8, partial cells)."""
    S = 64
    B = 2
    K = torch.tensor([[3.0 * S, 0, S / 2 - 0.5], [0, 3.0 * S, S / 2 - 0.5], [0, 0, 1]]).repeat(B, 1, 1)
    v, u = torch.meshgrid(torch.arange(S, dtype=torch.float32), torch.arange(S, dtype=torch.float32), indexing="ij")
    depth = (600.0 + 0.2 * (u - 30) + 0.1 * (v - 30)) * (((u - 31) ** 2 + (v - 33) ** 2) < 22**2)
    depth = depth[None].repeat(B, 1, 1)
    T0 = make_pose(
        axis_angle_to_matrix(torch.tensor([[0.3, -0.2, 0.1]])).repeat(B, 1, 1),
        torch.tensor([0.0, 0.0, 600.0]).repeat(B, 1),
    )
    X = depth_to_object_points(depth, K, T0)
    Xc, vc, uv = cell_centre_points(X, depth > 0)
    T_t = make_pose(
        axis_angle_to_matrix(torch.tensor([[0.03, 0.05, -0.02]])) @ T0[:, :3, :3],
        T0[:, :3, 3] + torch.tensor([3.0, -2.0, 15.0]),
    )
    flow = low_res_pose_flow(Xc, vc, uv, K, T_t, S // 8)
    Xg, coeff, base = cell_correspondences(Xc, vc, uv)
    T = gauss_newton_pose(T0, Xg, cell_targets(base, flow), coeff.sum(2), K, steps=5, coeff=coeff)
    # The near-planar disc is badly conditioned in out-of-plane rotation, yet the fixed point is exact.
    assert float((T[:, :3, 3] - T_t[:, :3, 3]).norm(dim=-1).max()) < 0.05
    assert float(geodesic_angle(T[:, :3, :3], T_t[:, :3, :3]).max()) < math.radians(0.05)
    assert torch.allclose(low_res_pose_flow(Xc, vc, uv, K, T, S // 8), flow, atol=1e-3)


def test_gn_variant_in_the_model_learns_through_the_flow():
    cfg = get_preset("tiny", pose="gn")[0]
    net = SCFlow(cfg).train()
    assert net.pose_head is None
    S, B = cfg.crop_size, 2
    K = torch.tensor([[3.0 * S, 0, S / 2 - 0.5], [0, 3.0 * S, S / 2 - 0.5], [0, 0, 1]]).repeat(B, 1, 1)
    v, u = torch.meshgrid(torch.arange(S, dtype=torch.float32), torch.arange(S, dtype=torch.float32), indexing="ij")
    depth = (600.0 * (((u - 31) ** 2 + (v - 33) ** 2) < 22**2))[None].repeat(B, 1, 1)
    T0 = make_pose(torch.eye(3).repeat(B, 1, 1), torch.tensor([0.0, 0.0, 600.0]).repeat(B, 1))
    real, render = torch.rand(B, 3, S, S), torch.rand(B, 3, S, S)
    out = net(real, render, depth, K, T0, torch.zeros(B, dtype=torch.long))
    assert len(out["poses"]) == cfg.iters and all(torch.isfinite(T).all() for T in out["poses"])
    T_gt = T0.clone()
    T_gt[:, :3, 3] += torch.tensor([5.0, 0.0, 0.0])
    loss = (out["poses"][-1][:, :3, 3] - T_gt[:, :3, 3]).norm(dim=-1).mean()
    loss.backward()
    for part in ("update.flow_head", "update.mask_head", "fnet"):  # flow, visibility weights, encoder
        grads = [p.grad for n, p in net.named_parameters() if n.startswith(part)]
        assert any(gr is not None and float(gr.abs().sum()) > 0 for gr in grads), part

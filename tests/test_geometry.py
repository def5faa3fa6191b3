"""Closed-form checks of scflow.geometry (poses, rotations, projection, flows, pose update, perturbation)."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from scflow import geometry as G

DTYPES = [torch.float32, torch.float64]


def _rand_R(n, seed=0, dtype=torch.float64):
    return torch.as_tensor(Rotation.random(n, random_state=seed).as_matrix(), dtype=dtype)


def _K(dtype=torch.float64, B=1, fx=500.0, fy=520.0, cx=31.5, cy=24.0):
    K = torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]], dtype=dtype)
    return K.expand(B, 3, 3).clone()


def _orth_err(R):
    eye = torch.eye(3, dtype=R.dtype)
    return (R.transpose(-1, -2) @ R - eye).abs().amax().item(), (torch.linalg.det(R) - 1).abs().amax().item()


# ------------------------------------------------------------------------------------------------ poses
def test_pose_inverse_compose_transform():
    R, t = _rand_R(5), torch.randn(5, 3, dtype=torch.float64) * 100
    T = G.make_pose(R, t)
    assert torch.allclose(
        G.pose_compose(T, G.pose_inverse(T)), torch.eye(4, dtype=torch.float64).expand(5, 4, 4), atol=1e-12
    )
    X = torch.randn(5, 7, 3, dtype=torch.float64)
    ref = torch.einsum("bij,bnj->bni", R, X) + t[:, None]
    assert torch.allclose(G.transform_points(T, X), ref, atol=1e-12)
    assert torch.allclose(G.transform_points(G.pose_inverse(T), ref), X, atol=1e-10)


# -------------------------------------------------------------------------------------------- rotations
@pytest.mark.parametrize("dtype", DTYPES)
def test_rot6d_round_trip_and_reference(dtype):
    R = _rand_R(50, dtype=dtype)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    assert torch.allclose(G.rot6d_to_matrix(G.matrix_to_rot6d(R)), R, atol=tol)
    assert torch.equal(G.matrix_to_rot6d(R)[:, :3], R[:, :, 0])
    # Generic inputs against an independent numpy Gram-Schmidt.
    x = torch.randn(50, 6, dtype=dtype, generator=torch.Generator().manual_seed(1)) * 3
    a1, a2 = x[:, :3].double().numpy(), x[:, 3:].double().numpy()
    b1 = a1 / np.linalg.norm(a1, axis=1, keepdims=True)
    b2 = a2 - (b1 * a2).sum(1, keepdims=True) * b1
    b2 /= np.linalg.norm(b2, axis=1, keepdims=True)
    ref = np.stack([b1, b2, np.cross(b1, b2)], -1)
    assert np.allclose(G.rot6d_to_matrix(x).double().numpy(), ref, atol=10 * tol)
    ident = torch.tensor([G.IDENTITY_6D], dtype=dtype)
    assert torch.allclose(G.rot6d_to_matrix(ident), torch.eye(3, dtype=dtype)[None])


@pytest.mark.parametrize("dtype", DTYPES)
def test_rot6d_degenerate_inputs_finite(dtype):
    big = 1e30 if dtype == torch.float32 else 1e300
    x = torch.tensor(
        [
            [0, 0, 0, 0, 0, 0],  # all zero
            [1, 2, 3, 2, 4, 6],  # parallel columns
            [1, 2, 3, -1, -2, -3],  # anti-parallel
            [0, 0, 0, 0, 1, 0],  # zero first column
            [1, 0, 0, 0, 0, 0],  # zero second column
            [big, big, -big, big, 0, big],  # huge (squares overflow)
            [1e-30, 0, 0, 0, 1e-30, 0],  # tiny
            [1, 1e-9, 0, 1, 0, 0],  # nearly parallel
            [float("nan"), 1, 0, 0, 1, 0],  # NaN
        ],
        dtype=dtype,
        requires_grad=True,
    )
    R = G.rot6d_to_matrix(x)
    assert torch.isfinite(R).all()
    orth, det = _orth_err(R.detach())
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    assert orth < tol and det < tol
    # Where the first column is usable, it is preserved as the first axis.
    assert torch.allclose(R[1, :, 0].detach(), torch.tensor([1, 2, 3], dtype=dtype) / math.sqrt(14), atol=tol)
    assert torch.allclose(R[5, :, 0].detach(), torch.tensor([1, 1, -1], dtype=dtype) / math.sqrt(3), atol=tol)
    assert torch.allclose(R[6].detach(), torch.eye(3, dtype=dtype), atol=tol)
    R.sum().backward()
    assert torch.isfinite(x.grad).all()


def test_rot6d_gradcheck():
    x = torch.randn(4, 6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(G.rot6d_to_matrix, (x,))


@pytest.mark.parametrize("dtype", DTYPES)
def test_axis_angle_round_trip_including_0_and_pi(dtype):
    axes = torch.nn.functional.normalize(torch.randn(6, 3, dtype=torch.float64), dim=-1)
    angles = torch.tensor([0.0, 1e-7, 1e-3, 1.0, 3.0, math.pi - 1e-5], dtype=torch.float64)
    v = axes * angles[:, None]
    R = G.axis_angle_to_matrix(v.to(dtype))
    ref = torch.as_tensor(Rotation.from_rotvec(v.numpy()).as_matrix(), dtype=dtype)
    tol = 2e-6 if dtype == torch.float32 else 1e-12
    assert torch.allclose(R, ref, atol=tol)
    back = G.matrix_to_axis_angle(ref)
    # Near pi the rotation vector is only defined up to sign; compare via the rotation.
    assert torch.allclose(G.axis_angle_to_matrix(back), ref, atol=10 * tol)
    assert torch.allclose(back[:5].double(), v[:5], atol=10 * tol if dtype == torch.float32 else 1e-9)
    # exactly pi about z
    Rz = torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=dtype))[None]
    aa = G.matrix_to_axis_angle(Rz)
    assert torch.allclose(aa.abs(), torch.tensor([[0, 0, math.pi]], dtype=dtype), atol=1e-6)


def test_matrix_to_axis_angle_random_vs_scipy_and_grad():
    R = _rand_R(200, seed=3)
    aa = G.matrix_to_axis_angle(R)
    ref = torch.as_tensor(Rotation.from_matrix(R.numpy()).as_rotvec())
    assert torch.allclose(aa, ref, atol=1e-9)
    v = torch.tensor([[1e-9, 0, 0], [0.3, -0.2, 0.1]], dtype=torch.float64, requires_grad=True)
    G.matrix_to_axis_angle(G.axis_angle_to_matrix(v)).sum().backward()
    assert torch.isfinite(v.grad).all()


@pytest.mark.parametrize("order", ["xyz", "zyx", "XYZ", "ZXY"])
def test_euler_matches_scipy(order):
    ang = torch.randn(10, 3, dtype=torch.float64)
    ref = Rotation.from_euler(order, ang.numpy()).as_matrix()
    assert np.allclose(G.euler_to_matrix(ang, order).numpy(), ref, atol=1e-12)
    with pytest.raises(ValueError):
        G.euler_to_matrix(ang, "xYz")


@pytest.mark.parametrize("dtype", DTYPES)
def test_geodesic_angle_near_0_and_pi(dtype):
    angles = torch.tensor([0.0, 1e-4, 1e-2, 1.0, 2.5, math.pi - 1e-3, math.pi], dtype=torch.float64)
    axes = torch.nn.functional.normalize(torch.randn(7, 3, dtype=torch.float64), dim=-1)
    R1 = _rand_R(7, seed=5)
    R2 = G.axis_angle_to_matrix(axes * angles[:, None]) @ R1
    got = G.geodesic_angle(R2.to(dtype), R1.to(dtype))
    tol = 3e-6 if dtype == torch.float32 else 1e-10
    assert torch.allclose(got.double(), angles, atol=tol)
    # acos form agrees away from the ends
    R = R2 @ R1.transpose(-1, -2)
    acos = torch.acos(((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1))
    assert torch.allclose(got.double()[2:5], acos[2:5], atol=1e-5)
    # finite gradients at identity and at pi
    Rg = R2.to(dtype).clone().requires_grad_(True)
    G.geodesic_angle(Rg, R1.to(dtype)).sum().backward()
    assert torch.isfinite(Rg.grad).all()


def test_random_rotation_uniform_and_reproducible():
    g = torch.Generator().manual_seed(0)
    R = G.random_rotation(20000, g, dtype=torch.float64)
    orth, det = _orth_err(R)
    assert orth < 1e-12 and det < 1e-12
    assert R.mean(0).abs().max() < 0.02  # Haar measure: E[R] = 0
    ang = G.geodesic_angle(R, torch.eye(3, dtype=torch.float64).expand_as(R))
    frac = (ang < math.pi / 2).double().mean().item()
    assert abs(frac - (math.pi / 2 - 1) / math.pi) < 0.01  # CDF (theta - sin theta)/pi
    R2 = G.random_rotation(3, torch.Generator().manual_seed(7))
    R3 = G.random_rotation(3, torch.Generator().manual_seed(7))
    assert torch.equal(R2, R3) and R2.dtype == torch.float32


# ------------------------------------------------------------------------------------------- projection
def test_project_backproject_pixel_grid():
    K = _K(B=2)
    X = torch.randn(2, 9, 3, dtype=torch.float64) * 50 + torch.tensor([0, 0, 600.0], dtype=torch.float64)
    uv = G.project(X, K)
    assert torch.allclose(uv[..., 0], 500 * X[..., 0] / X[..., 2] + 31.5)
    assert torch.allclose(uv[..., 1], 520 * X[..., 1] / X[..., 2] + 24.0)
    assert torch.allclose(G.backproject(uv, X[..., 2], K), X, atol=1e-9)
    g = G.pixel_grid(3, 4, dtype=torch.float64)
    assert g.shape == (3, 4, 2) and g[2, 3].tolist() == [3.0, 2.0] and g[0, 1].tolist() == [1.0, 0.0]
    assert torch.isfinite(G.project(torch.zeros(1, 1, 3), _K(torch.float32))).all()


def _plane_depth(H, W, K, T, n=(0.0, 0.0, 1.0), d=0.0):
    """Analytic depth of the model plane n.X = d seen at pose T (B,4,4) by K (B,3,3) -> (B,H,W)."""
    n = torch.tensor(n, dtype=K.dtype)
    R, t = T[:, :3, :3], T[:, :3, 3]
    nc = R @ n  # (B,3)
    dc = d + (nc * t).sum(-1)
    uv = G.pixel_grid(H, W, dtype=K.dtype).reshape(1, -1, 2).expand(T.shape[0], -1, -1)
    rays = torch.cat([uv, torch.ones_like(uv[..., :1])], -1) @ torch.linalg.inv(K).transpose(-1, -2)
    z = dc[:, None] / (rays @ nc[..., None])[..., 0]
    return z.reshape(-1, H, W)


@pytest.mark.parametrize("dtype", DTYPES)
def test_identity_pose_gives_zero_flow_and_object_points(dtype):
    H, W = 24, 32
    K = _K(dtype, B=2)
    T = G.make_pose(_rand_R(2, dtype=dtype), torch.tensor([[10, -5, 700.0], [0, 3, 500]], dtype=dtype))
    depth = _plane_depth(H, W, K.double(), T.double(), n=(0.2, 0.1, 1.0), d=5.0).to(dtype)
    depth[:, :4] = 0  # background rows
    X = G.depth_to_object_points(depth, K, T)
    assert (X[:, :4] == 0).all()
    plane = X[:, 4:] @ torch.tensor([0.2, 0.1, 1.0], dtype=dtype)
    assert torch.allclose(plane, torch.full_like(plane, 5.0), atol=1e-3 if dtype == torch.float32 else 1e-9)
    flow, valid = G.flow_between_poses(depth, K, T, T)
    assert flow.shape == (2, 2, H, W) and flow.dtype == dtype
    assert flow.abs().max() < (2e-3 if dtype == torch.float32 else 1e-9)
    assert torch.equal(valid, depth > 0)


def test_z_translation_gives_radial_flow():
    H, W, z0, z1 = 24, 32, 500.0, 800.0
    K = _K()
    T0 = G.make_pose(torch.eye(3, dtype=torch.float64)[None], torch.tensor([[0, 0, z0]], dtype=torch.float64))
    T1 = G.make_pose(torch.eye(3, dtype=torch.float64)[None], torch.tensor([[0, 0, z1]], dtype=torch.float64))
    depth = torch.full((1, H, W), z0, dtype=torch.float64)
    flow, valid = G.flow_between_poses(depth, K, T0, T1)
    g = G.pixel_grid(H, W, dtype=torch.float64)
    c = torch.tensor([31.5, 24.0], dtype=torch.float64)
    expected = (g - c) * z0 / z1 + c - g
    assert valid.all()
    assert torch.allclose(flow[0].permute(1, 2, 0), expected, atol=1e-9)


def test_flow_composition_through_intermediate_render():
    H, W = 40, 48
    K = _K(fx=300, fy=300, cx=23.5, cy=19.5)
    n, d = (0.3, -0.2, 1.0), 0.0
    # a tilted plane that faces the camera: its normal maps to +z in the camera frame
    Rn = torch.as_tensor(Rotation.align_vectors([[0, 0, 1]], [n])[0].as_matrix())[None]
    T0 = G.make_pose(Rn, torch.tensor([[0, 0, 600.0]], dtype=torch.float64))

    def small(v):
        return G.axis_angle_to_matrix(torch.tensor([v], dtype=torch.float64))

    T1 = G.make_pose(small([0.03, -0.02, 0.05]) @ Rn, torch.tensor([[5, -4, 620.0]], dtype=torch.float64))
    T2 = G.make_pose(small([-0.02, 0.04, -0.03]) @ Rn, torch.tensor([[-6, 3, 580.0]], dtype=torch.float64))
    d0, d1 = _plane_depth(H, W, K, T0, n, d), _plane_depth(H, W, K, T1, n, d)
    f01, v01 = G.flow_between_poses(d0, K, T0, T1)
    f12, v12 = G.flow_between_poses(d1, K, T1, T2)
    f02, v02 = G.flow_between_poses(d0, K, T0, T2)
    assert v01.all() and v12.all() and v02.all()
    tgt = G.pixel_grid(H, W, dtype=torch.float64) + f01[0].permute(1, 2, 0)
    grid = ((tgt + 0.5) / torch.tensor([W, H], dtype=torch.float64) * 2 - 1)[None]
    f12_at = torch.nn.functional.grid_sample(f12, grid, mode="bilinear", align_corners=False)
    inside = (tgt[..., 0] >= 0) & (tgt[..., 0] <= W - 1) & (tgt[..., 1] >= 0) & (tgt[..., 1] <= H - 1)
    assert inside.float().mean() > 0.7
    err = (f01 + f12_at - f02)[0].permute(1, 2, 0)[inside].norm(dim=-1)
    assert err.max() < 5e-3, err.max()


def test_gt_flow_drops_occluded_targets():
    H, W, z = 20, 30, 500.0
    K = _K(fx=500, fy=500, cx=14.5, cy=9.5)
    eye = torch.eye(3, dtype=torch.float64)[None]
    T0 = G.make_pose(eye, torch.tensor([[0, 0, z]], dtype=torch.float64))
    Tg = G.make_pose(eye, torch.tensor([[5 * z / 500, 0, z]], dtype=torch.float64))  # exactly +5 px
    depth = torch.full((1, H, W), z, dtype=torch.float64)
    depth[:, :3] = 0  # background
    visib = torch.ones(1, H, W, dtype=torch.bool)
    visib[:, :, 12:16] = False  # occluder columns
    flow, valid = G.gt_flow(depth, K, T0, Tg, visib)
    u = torch.arange(W)
    tgt_ok = (u + 5 < W) & ~((u + 5 >= 12) & (u + 5 < 16))
    expected = (depth > 0) & tgt_ok[None, None, :]
    assert torch.equal(valid, expected)
    assert torch.allclose(flow[:, 0][valid], torch.full_like(flow[:, 0][valid], 5.0), atol=1e-9)
    assert (flow[:, :, ~valid[0]] == 0).all()
    # source pixels inside the occluder whose target is visible are kept
    assert valid[0, 10, 12] and not valid[0, 10, 8]
    # soft mask: a target half-covered (0.5 < 0.9) is dropped; max_flow filters everything at 4 px
    Tg2 = G.make_pose(eye, torch.tensor([[5.5 * z / 500, 0, z]], dtype=torch.float64))
    _, valid2 = G.gt_flow(depth, K, T0, Tg2, visib.double())
    assert not valid2[0, 10, 6] and valid2[0, 10, 2] and not valid2[0, 10, 10]
    _, valid3 = G.gt_flow(depth, K, T0, Tg, visib, max_flow=4.0)
    assert not valid3.any()


# ----------------------------------------------------------------------------------------- pose update
def test_translation_update_closed_form_and_inverse():
    t_prev = torch.tensor([[30.0, -20.0, 600.0], [0, 0, 1000]], dtype=torch.float64)
    d = torch.tensor([[0.0, 0.0, math.log(2.0)], [1.0, -2.0, 0.0]], dtype=torch.float64)
    t = G.apply_translation_update(t_prev, d)
    assert torch.allclose(t[0], torch.tensor([15.0, -10.0, 300.0], dtype=torch.float64))  # same ray, half z
    assert torch.allclose(t[1], torch.tensor([100.0, -200.0, 1000.0], dtype=torch.float64))
    t_gt = torch.randn(50, 3, dtype=torch.float64) * 40 + torch.tensor([0, 0, 700.0], dtype=torch.float64)
    tp = torch.randn(50, 3, dtype=torch.float64) * 40 + torch.tensor([0, 0, 700.0], dtype=torch.float64)
    dd = G.translation_update_target(tp, t_gt)
    assert torch.allclose(G.apply_translation_update(tp, dd), t_gt, atol=1e-9)
    assert torch.allclose(
        G.translation_update_target(tp, G.apply_translation_update(tp, d[:1].expand(50, 3))),
        d[:1].expand(50, 3),
        atol=1e-12,
    )
    # detach_z: x, y get no gradient through z
    dg = torch.zeros(1, 3, dtype=torch.float64, requires_grad=True)
    G.apply_translation_update(t_prev[:1], dg)[0, 0].backward()
    assert dg.grad[0, 2] == 0 and dg.grad[0, 0] == pytest.approx(60.0)
    dg2 = torch.zeros(1, 3, dtype=torch.float64, requires_grad=True)
    G.apply_translation_update(t_prev[:1], dg2, detach_z=False)[0, 0].backward()
    assert dg2.grad[0, 2] == pytest.approx(-30.0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_apply_pose_update(dtype):
    T = G.make_pose(_rand_R(3, dtype=dtype), torch.tensor([[10, 20, 500.0]] * 3, dtype=dtype))
    ident = torch.tensor([G.IDENTITY_6D] * 3, dtype=dtype)
    assert torch.allclose(G.apply_pose_update(T, ident, torch.zeros(3, 3, dtype=dtype)), T, atol=1e-5)
    dR = _rand_R(3, seed=4, dtype=dtype)
    out = G.apply_pose_update(T, G.matrix_to_rot6d(dR), torch.zeros(3, 3, dtype=dtype))
    assert torch.allclose(out[:, :3, :3], dR @ T[:, :3, :3], atol=1e-5)
    # differentiable w.r.t. both outputs of the network
    r6 = ident.clone().requires_grad_(True)
    dd = torch.zeros(3, 3, dtype=dtype, requires_grad=True)
    G.apply_pose_update(T, r6, dd, detach_z=False).sum().backward()
    assert r6.grad.abs().sum() > 0 and dd.grad.abs().sum() > 0


# ---------------------------------------------------------------------------------------- perturbation
def test_perturb_pose_distribution_limits_and_reproducibility():
    B = 4000
    R = _rand_R(B, seed=11, dtype=torch.float32)
    T = G.make_pose(R, torch.tensor([0, 0, 800.0]).expand(B, 3))
    P = G.perturb_pose(T, generator=torch.Generator().manual_seed(0))
    assert P.dtype == torch.float32
    ang = G.geodesic_angle(P[:, :3, :3].double(), R.double())
    dt = (P[:, :3, 3] - T[:, :3, 3]).double()
    assert ang.max() <= math.radians(45) + 1e-5 and dt.norm(dim=-1).max() <= 200 + 1e-3
    assert abs(dt[:, 0].std().item() - 15) < 1.0 and abs(dt[:, 2].std().item() - 50) < 3.0
    # three N(0, 15 deg) angles: mean total angle about 15 deg * E[chi_3] = 15 * 1.596 (slightly truncated)
    assert abs(math.degrees(ang.mean().item()) - 15 * 1.596) < 1.5
    P2 = G.perturb_pose(T[:5], generator=torch.Generator().manual_seed(0))
    assert torch.equal(P2, G.perturb_pose(T[:5], generator=torch.Generator().manual_seed(0)))


def test_perturb_pose_add_rejection():
    B, N = 300, 200
    g = torch.Generator().manual_seed(2)
    pts = torch.randn(B, N, 3, generator=g, dtype=torch.float64) * 20
    diam = torch.full((B,), 30.0, dtype=torch.float64)
    T = G.make_pose(_rand_R(B, seed=1), torch.tensor([0, 0, 700.0], dtype=torch.float64).expand(B, 3))
    P = G.perturb_pose(T, generator=g, points=pts, diameter=diam)
    add = (G.transform_points(P, pts) - G.transform_points(T, pts)).norm(dim=-1).mean(-1)
    assert add.max() <= 30.0 + 1e-9
    free = G.perturb_pose(T, generator=torch.Generator().manual_seed(2))
    add_free = (G.transform_points(free, pts) - G.transform_points(T, pts)).norm(dim=-1).mean(-1)
    assert (add_free > 30).float().mean() > 0.2  # the constraint actually rejected something


def test_add_pose_noise_exact_magnitudes():
    T = G.make_pose(_rand_R(20, seed=2), torch.tensor([5, 5, 600.0], dtype=torch.float64).expand(20, 3))
    P = G.add_pose_noise(T, rot_deg=20.0, trans_mm=30.0, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(
        G.geodesic_angle(P[:, :3, :3], T[:, :3, :3]),
        torch.full((20,), math.radians(20), dtype=torch.float64),
        atol=1e-9,
    )
    assert torch.allclose((P[:, :3, 3] - T[:, :3, 3]).norm(dim=-1), torch.full((20,), 30.0, dtype=torch.float64))


def test_flow_norm_closed_form_and_gradient():
    flow = torch.zeros(2, 2, 3, 4, dtype=torch.float64)
    flow[0, 0, 1, 2], flow[0, 1, 1, 2] = 3.0, -4.0  # a 3-4-5 triangle
    flow[1, 0, 0, 0] = -1e-3
    n = G.flow_norm(flow)
    assert n.shape == (2, 3, 4)
    assert n[0, 1, 2].item() == 5.0 and n[1, 0, 0].item() == pytest.approx(1e-3)
    assert n.sum().item() == pytest.approx(5.0 + 1e-3)
    x = torch.randn(3, 2, 5, 6, dtype=torch.float64, requires_grad=True)
    torch.testing.assert_close(G.flow_norm(x), torch.linalg.vector_norm(x, dim=1))
    assert torch.autograd.gradcheck(G.flow_norm, (x,))

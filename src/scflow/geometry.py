"""Pose, rotation and projection maths: pure torch, batched, float32/float64-safe, any device, no I/O.

Conventions (docs/architecture.md): millimetres; poses map model -> camera (x_c = R x_m + t) as (B,4,4);
OpenCV camera; pixel centres at integer coordinates; flow channel 0 = du, 1 = dv, target minus source.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

IDENTITY_6D = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)


def _eps(t: Tensor) -> float:
    return 10.0 * torch.finfo(t.dtype).eps if t.is_floating_point() else 1e-6


# ----------------------------------------------------------------------------------------------- poses
def make_pose(R: Tensor, t: Tensor) -> Tensor:
    """R (B,3,3), t (B,3) -> T (B,4,4)."""
    T = torch.zeros(R.shape[:-2] + (4, 4), dtype=R.dtype, device=R.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def pose_inverse(T: Tensor) -> Tensor:
    """T (B,4,4) -> T^-1 (B,4,4), using the rigid structure (R^T, -R^T t)."""
    Rt = T[..., :3, :3].transpose(-1, -2)
    return make_pose(Rt, -(Rt @ T[..., :3, 3:4])[..., 0])


def pose_compose(A: Tensor, B: Tensor) -> Tensor:
    """A (B,4,4) @ B (B,4,4): apply B first, then A."""
    return A @ B


def _rows_times(X: Tensor, M: Tensor) -> Tensor:
    """X (...,N,3), M (...,3,3) -> X M^T (...,N,3), computed as (M X^T)^T: the same product, but CPU batched
    matmul is slow with an inner dimension of 3 and a long N (16 x 36,864 points: 26 ms against 8 ms)."""
    return (M @ X.transpose(-1, -2)).transpose(-1, -2)


def transform_points(T: Tensor, X: Tensor) -> Tensor:
    """T (B,4,4), X (B,N,3) -> R X + t (B,N,3)."""
    return _rows_times(X, T[..., :3, :3]) + T[..., None, :3, 3]


# ------------------------------------------------------------------------------------------- rotations
def _safe_normalize(v: Tensor, eps: float) -> tuple[Tensor, Tensor]:
    """v (...,3) -> (v/|v|, degenerate bool (...)). Degenerate rows divide by 1 (no NaN in grads)."""
    n = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    bad = n < eps
    return v / torch.where(bad, torch.ones_like(n), n), bad[..., 0]


def rot6d_to_matrix(x: Tensor) -> Tensor:
    """x (B,6) = [c0, c1] -> R (B,3,3) with columns b1, b2, b1 x b2 (Gram-Schmidt, Zhou et al. 2019).

    Always a finite rotation: each half is rescaled by its max-abs first (huge inputs do not overflow),
    a zero first column falls back to e_x, a second column parallel to (or zero) falls back to the basis
    axis least aligned with b1, and a second Gram-Schmidt pass keeps b2 orthogonal when nearly parallel.
    """
    x = torch.nan_to_num(x, nan=0.0)
    big = torch.finfo(x.dtype).max
    x = x.clamp(-big, big)
    eps = _eps(x)
    a1, a2 = x[..., :3], x[..., 3:]
    # The Gram-Schmidt result is invariant to positive rescaling of each column; this avoids overflow.
    s1 = a1.detach().abs().amax(-1, keepdim=True)
    s2 = a2.detach().abs().amax(-1, keepdim=True)
    a1 = a1 / torch.where(s1 > 0, s1, torch.ones_like(s1))
    a2 = a2 / torch.where(s2 > 0, s2, torch.ones_like(s2))

    b1, bad1 = _safe_normalize(a1, eps)
    ex = torch.zeros_like(b1)
    ex[..., 0] = 1.0
    b1 = torch.where(bad1[..., None], ex, b1)

    u2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2, bad2 = _safe_normalize(u2, eps)
    # Fallback: the basis axis least aligned with b1 is at least sqrt(2/3) away from parallel.
    idx = b1.detach().abs().argmin(-1, keepdim=True)
    e = torch.zeros_like(b1).scatter_(-1, idx, 1.0)
    fb, _ = _safe_normalize(e - (b1 * e).sum(-1, keepdim=True) * b1, eps)
    b2 = torch.where(bad2[..., None], fb, b2)
    # Second pass ("twice is enough") removes the residual b1 component of a nearly parallel a2.
    b2, _ = _safe_normalize(b2 - (b1 * b2).sum(-1, keepdim=True) * b1, eps)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def matrix_to_rot6d(R: Tensor) -> Tensor:
    """R (B,3,3) -> (B,6): the first two columns stacked as [c0, c1]."""
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def _skew(v: Tensor) -> Tensor:
    """v (B,3) -> [v]x (B,3,3)."""
    z = torch.zeros_like(v[..., 0])
    x, y, w = v.unbind(-1)
    return torch.stack([z, -w, y, w, z, -x, -y, x, z], dim=-1).reshape(v.shape[:-1] + (3, 3))


def axis_angle_to_matrix(v: Tensor) -> Tensor:
    """v (B,3) rotation vector (axis * angle, radians) -> R (B,3,3) (Rodrigues; Taylor series near 0)."""
    th2 = (v * v).sum(-1)
    small = th2 < 1e-8 if v.dtype == torch.float64 else th2 < 1e-4
    th2s = torch.where(small, torch.ones_like(th2), th2)
    th = th2s.sqrt()
    a = torch.where(small, 1.0 - th2 / 6.0 + th2 * th2 / 120.0, torch.sin(th) / th)
    b = torch.where(small, 0.5 - th2 / 24.0 + th2 * th2 / 720.0, (1.0 - torch.cos(th)) / th2s)
    K = _skew(v)
    eye = torch.eye(3, dtype=v.dtype, device=v.device).expand_as(K)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def matrix_to_quaternion(R: Tensor) -> Tensor:
    """R (B,3,3) -> unit quaternion (B,4) [w, x, y, z] with w >= 0 (best-conditioned of four formulas)."""
    m = R
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    # 4*q_i^2 for i = w, x, y, z; the largest is the safest to divide by.
    sq = torch.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    r = sq.clamp_min(1e-12).sqrt()  # 2*|q_i|
    d21, d02, d10 = m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]
    s21, s02, s10 = m[..., 2, 1] + m[..., 1, 2], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 0] + m[..., 0, 1]
    cand = torch.stack(
        [
            torch.stack([r[..., 0] ** 2, d21, d02, d10], -1) / (2 * r[..., 0, None]),
            torch.stack([d21, r[..., 1] ** 2, s10, s02], -1) / (2 * r[..., 1, None]),
            torch.stack([d02, s10, r[..., 2] ** 2, s21], -1) / (2 * r[..., 2, None]),
            torch.stack([d10, s02, s21, r[..., 3] ** 2], -1) / (2 * r[..., 3, None]),
        ],
        -2,
    )  # (B,4 candidates,4)
    best = sq.argmax(-1)
    q = torch.gather(cand, -2, best[..., None, None].expand(best.shape + (1, 4)))[..., 0, :]
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def quaternion_to_matrix(q: Tensor) -> Tensor:
    """q (B,4) [w, x, y, z] (normalised here) -> R (B,3,3)."""
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    R = torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        -1,
    )
    return R.reshape(q.shape[:-1] + (3, 3))


def matrix_to_axis_angle(R: Tensor) -> Tensor:
    """R (B,3,3) -> rotation vector (B,3), angle in [0, pi]; stable near 0 and pi (via the quaternion)."""
    q = matrix_to_quaternion(R)
    w, v = q[..., 0], q[..., 1:]
    s = torch.linalg.vector_norm(v, dim=-1)
    small = s < 1e-6
    ss = torch.where(small, torch.ones_like(s), s)
    ang = 2.0 * torch.atan2(s, w)
    # angle/s -> 2/w (1 - s^2/(3 w^2)) as s -> 0 (w ~ 1 there).
    ws = torch.where(small, w, torch.ones_like(w))  # keep the unused branch finite (w = 0 at pi)
    f = torch.where(small, 2.0 / ws - 2.0 * s * s / (3.0 * ws**3), ang / ss)
    return v * f[..., None]


def _axis_rot(a: Tensor, axis: str) -> Tensor:
    c, s = torch.cos(a), torch.sin(a)
    o, z = torch.ones_like(a), torch.zeros_like(a)
    rows = {"x": [o, z, z, z, c, -s, z, s, c], "y": [c, z, s, z, o, z, -s, z, c], "z": [c, -s, z, s, c, z, z, z, o]}[
        axis
    ]
    return torch.stack(rows, -1).reshape(a.shape + (3, 3))


def euler_to_matrix(angles: Tensor, order: str = "xyz") -> Tensor:
    """angles (B,3) radians -> R (B,3,3), same convention as scipy's Rotation.from_euler(order, angles).

    Lower-case order = extrinsic (fixed axes; "xyz" gives R = Rz @ Ry @ Rx), upper-case = intrinsic.
    """
    if len(order) != 3 or not (order.islower() or order.isupper()) or set(order.lower()) - set("xyz"):
        raise ValueError(f"euler order {order!r}: expected three of x/y/z, all lower or all upper case")
    mats = [_axis_rot(angles[..., i], ax) for i, ax in enumerate(order.lower())]
    if order.islower():
        return mats[2] @ mats[1] @ mats[0]
    return mats[0] @ mats[1] @ mats[2]


def geodesic_angle(R1: Tensor, R2: Tensor) -> Tensor:
    """(B,3,3), (B,3,3) -> angle of R1 R2^T (B,) radians in [0, pi].

    Equal to acos(clamp((tr(R1 R2^T) - 1) / 2)) but computed as atan2(sin, cos) with sin from the skew part,
    which keeps precision and finite gradients near 0 and pi (acos has an infinite slope at +-1).
    """
    R = R1 @ R2.transpose(-1, -2)
    c = (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0) / 2.0
    w = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    s2 = (w * w).sum(-1) / 4.0
    s = s2.clamp_min(torch.finfo(R.dtype).tiny).sqrt()
    return torch.atan2(s, c.clamp(-1.0, 1.0))


def random_rotation(n: int, generator: torch.Generator | None = None, device=None, dtype=torch.float32) -> Tensor:
    """n rotations uniform on SO(3) (normalised Gaussian quaternions) -> (n,3,3). Drawn on CPU."""
    q = torch.randn(n, 4, generator=generator, dtype=torch.float64)
    return quaternion_to_matrix(q).to(device=device, dtype=dtype)


# ------------------------------------------------------------------------------------------ projection
def _safe_z(z: Tensor) -> Tensor:
    eps = 1e-6
    return torch.where(z.abs() < eps, torch.full_like(z, eps), z)


def project(X: Tensor, K: Tensor) -> Tensor:
    """X (B,N,3) camera frame, K (B,3,3) -> uv (B,N,2). |z| < 1e-6 is replaced by 1e-6 (stays finite)."""
    p = _rows_times(X, K)
    return p[..., :2] / _safe_z(p[..., 2:3])


def backproject(uv: Tensor, z: Tensor, K: Tensor) -> Tensor:
    """uv (B,N,2), depth z (B,N), K (B,3,3) -> camera-frame points (B,N,3) with that z."""
    ones = torch.ones_like(uv[..., :1])
    rays = _rows_times(torch.cat([uv, ones], -1), torch.linalg.inv(K))
    return rays / rays[..., 2:3] * z[..., None]


def pixel_grid(H: int, W: int, device=None, dtype=torch.float32) -> Tensor:
    """(H,W,2) grid of pixel centres: [..., 0] = u = column, [..., 1] = v = row (integers)."""
    v, u = torch.meshgrid(
        torch.arange(H, device=device, dtype=dtype), torch.arange(W, device=device, dtype=dtype), indexing="ij"
    )
    return torch.stack([u, v], -1)


def depth_to_object_points(depth: Tensor, K: Tensor, T: Tensor) -> Tensor:
    """depth (B,H,W) mm, K (B,3,3), T (B,4,4) model->camera -> X (B,H,W,3) model frame, 0 where depth==0."""
    B, H, W = depth.shape
    uv = pixel_grid(H, W, depth.device, depth.dtype).reshape(1, H * W, 2).expand(B, -1, -1)
    Xc = backproject(uv, depth.reshape(B, H * W), K)
    Xm = transform_points(pose_inverse(T), Xc).reshape(B, H, W, 3)
    return torch.where((depth > 0)[..., None], Xm, torch.zeros_like(Xm))


def pose_induced_flow(X: Tensor, valid: Tensor, K: Tensor, T1: Tensor) -> Tensor:
    """X (B,H,W,3) model points per source pixel, valid (B,H,W), K (B,3,3), T1 (B,4,4) -> flow (B,2,H,W).

    flow = proj(X; K, T1) - (u, v), zero where not valid. Differentiable in T1.
    """
    B, H, W, _ = X.shape
    uv1 = project(transform_points(T1, X.reshape(B, H * W, 3)), K).reshape(B, H, W, 2)
    flow = uv1 - pixel_grid(H, W, X.device, X.dtype)
    flow = torch.where(valid[..., None].bool(), flow, torch.zeros_like(flow))
    return flow.permute(0, 3, 1, 2)


def flow_norm(flow: Tensor) -> Tensor:
    """flow (B,2,H,W) -> |flow| (B,H,W). hypot of the two channels: torch's vector_norm over a size-2 dim 1
    of a contiguous NCHW tensor is ~70x slower on CPU (16x2x192x192: 97 ms against 1.4 ms). For metrics and
    masks: its gradient at a zero flow is NaN (the losses are L1)."""
    return torch.hypot(flow[:, 0], flow[:, 1])


def flow_between_poses(depth0: Tensor, K: Tensor, T0: Tensor, T1: Tensor) -> tuple[Tensor, Tensor]:
    """depth0 (B,H,W) rendered at T0 -> (flow (B,2,H,W) to T1, valid (B,H,W) bool).

    valid = depth0 > 0 and the point is in front of the camera (z > 1e-3 mm) at T1.
    """
    B, H, W = depth0.shape
    X = depth_to_object_points(depth0, K, T0)
    z1 = transform_points(T1, X.reshape(B, H * W, 3))[..., 2].reshape(B, H, W)
    valid = (depth0 > 0) & (z1 > 1e-3)
    return pose_induced_flow(X, valid, K, T1), valid


def gt_flow(
    depth0: Tensor,
    K: Tensor,
    T0: Tensor,
    T_gt: Tensor,
    visib_mask: Tensor,
    max_flow: float = 400.0,
    visib_thresh: float = 0.9,
) -> tuple[Tensor, Tensor]:
    """Ground-truth flow from the render at T0 to the real image at T_gt, with occlusion filtering.

    depth0 (B,H,W) rendered at T0; visib_mask (B,H,W) real visible mask in the same crop (float or bool).
    Returns (flow (B,2,H,W), valid (B,H,W) bool); flow is zero where not valid. valid = rendered foreground
    AND visib_mask sampled bilinearly at the flow target >= visib_thresh (0 outside the image) AND
    |flow| <= max_flow.
    """
    B, H, W = depth0.shape
    if visib_mask.shape != depth0.shape:
        raise ValueError(f"gt_flow: visib_mask {tuple(visib_mask.shape)} != depth0 {tuple(depth0.shape)}")
    flow, valid = flow_between_poses(depth0, K, T0, T_gt)
    target = pixel_grid(H, W, depth0.device, depth0.dtype) + flow.permute(0, 2, 3, 1)  # (B,H,W,2)
    size = torch.tensor([W, H], device=depth0.device, dtype=depth0.dtype)
    grid = (target + 0.5) / size * 2.0 - 1.0
    vis = torch.nn.functional.grid_sample(
        visib_mask.to(depth0.dtype)[:, None], grid, mode="bilinear", padding_mode="zeros", align_corners=False
    )[:, 0]
    mag = flow_norm(flow)
    valid = valid & (vis >= visib_thresh) & (mag <= max_flow)
    flow = torch.where(valid[:, None], flow, torch.zeros_like(flow))
    return flow, valid


# ------------------------------------------------------------------------------------------ pose update
MAX_DZ = math.log(100.0)  # bound of one depth update |dz| (factor 100)
MAX_DXY = 100.0  # bound of one (dx, dy) update (offset 10 in the normalised image plane)
Z_MIN_MM, Z_MAX_MM = 1e-3, 1e9  # updated depths of poses in front of the camera stay in this range


def apply_translation_update(t_prev: Tensor, d: Tensor, detach_z: bool = True) -> Tensor:
    """t_prev (B,3), d (B,3) = (dx, dy, dz) -> t (B,3).

    z = z_prev / exp(dz); x = z (dx/10 + x_prev/z_prev); y = z (dy/10 + y_prev/z_prev): offsets in the
    normalised image plane, scale change in depth. z is detached in x, y when detach_z (authors' choice).
    """
    # Degenerate network outputs (NaN, huge) must not give an infinite/zero depth: bound one update to
    # a depth factor of 100 and an image-plane offset of 10 (far beyond any real refinement step).
    big = torch.finfo(d.dtype).max
    d = torch.nan_to_num(d, nan=0.0, posinf=big, neginf=-big)
    d = torch.cat([d[..., :2].clamp(-MAX_DXY, MAX_DXY), d[..., 2:3].clamp(-MAX_DZ, MAX_DZ)], -1)
    z_prev = t_prev[..., 2:3]
    z = z_prev * torch.exp(-d[..., 2:3])
    # Many bounded steps in one direction must not reach 0 or overflow either (in front of the camera).
    z = torch.where(z_prev > 0, z.clamp(Z_MIN_MM, Z_MAX_MM), z)
    zz = z.detach() if detach_z else z
    xy = zz * (d[..., :2] / 10.0 + t_prev[..., :2] / z_prev)
    return torch.cat([xy, z], -1)


def translation_update_target(t_prev: Tensor, t_gt: Tensor) -> Tensor:
    """The exact inverse of apply_translation_update: d (B,3) with apply(t_prev, d) == t_gt."""
    dz = torch.log(t_prev[..., 2:3] / t_gt[..., 2:3])
    dxy = 10.0 * (t_gt[..., :2] / t_gt[..., 2:3] - t_prev[..., :2] / t_prev[..., 2:3])
    return torch.cat([dxy, dz], -1)


def apply_pose_update(T_prev: Tensor, rot6d: Tensor, d: Tensor, detach_z: bool = True) -> Tensor:
    """T_prev (B,4,4), rot6d (B,6), d (B,3) -> (B,4,4): R = dR @ R_prev (camera frame), t as above."""
    R = rot6d_to_matrix(rot6d) @ T_prev[..., :3, :3]
    t = apply_translation_update(T_prev[..., :3, 3], d, detach_z=detach_z)
    return make_pose(R, t)


# ---------------------------------------------------------------------------------- pose perturbation
def _sample_noise(n: int, g, rot_std_deg, xy_std, z_std) -> tuple[Tensor, Tensor]:
    ang = torch.randn(n, 3, generator=g, dtype=torch.float64) * math.radians(rot_std_deg)
    dt = torch.randn(n, 3, generator=g, dtype=torch.float64) * torch.tensor(
        [xy_std, xy_std, z_std], dtype=torch.float64
    )
    return euler_to_matrix(ang, "xyz"), dt


def perturb_pose(
    T: Tensor,
    rot_std_deg: float = 15.0,
    xy_std: float = 15.0,
    z_std: float = 50.0,
    max_angle_deg: float = 45.0,
    max_t: float = 200.0,
    generator: torch.Generator | None = None,
    points: Tensor | None = None,
    diameter: Tensor | None = None,
    max_add: float = 1.0,
    max_tries: int = 100,
) -> Tensor:
    """Pseudo initial poses around T (B,4,4) as in SCFlow training -> (B,4,4).

    Three Euler angles ~ N(0, rot_std_deg) each, composed in the camera frame (R0 = dR @ R); t0 = t + dt,
    dt ~ N(0, (xy_std, xy_std, z_std)) mm. Items with total angle > max_angle_deg, |dt| > max_t, or (when
    points (B,N,3) model mm and diameter (B,) are given) ADD > max_add * diameter are resampled. Noise is
    drawn on CPU in float64 with `generator` (reproducible); an item still rejected after max_tries keeps
    the unperturbed pose (practically never with the defaults).
    """
    B = T.shape[0]
    Td = T.detach().to("cpu", torch.float64)
    dR = torch.eye(3, dtype=torch.float64).repeat(B, 1, 1)
    dt = torch.zeros(B, 3, dtype=torch.float64)
    todo = torch.ones(B, dtype=torch.bool)
    pts = None if points is None else points.detach().to("cpu", torch.float64)
    for _ in range(max_tries):
        idx = todo.nonzero()[:, 0]
        if idx.numel() == 0:
            break
        r, d = _sample_noise(idx.numel(), generator, rot_std_deg, xy_std, z_std)
        eye = torch.eye(3, dtype=torch.float64).expand_as(r)
        ok = (geodesic_angle(r, eye) <= math.radians(max_angle_deg)) & (d.norm(dim=-1) <= max_t)
        if pts is not None and diameter is not None:
            Tg = Td[idx]
            Tn = make_pose(r @ Tg[:, :3, :3], Tg[:, :3, 3] + d)
            add = (transform_points(Tn, pts[idx]) - transform_points(Tg, pts[idx])).norm(dim=-1).mean(-1)
            diam = torch.as_tensor(diameter, dtype=torch.float64).reshape(-1).expand(B)[idx]
            ok &= add <= max_add * diam
        dR[idx[ok]], dt[idx[ok]] = r[ok], d[ok]
        todo[idx[ok]] = False
    out = make_pose(dR @ Td[:, :3, :3], Td[:, :3, 3] + dt)
    return out.to(device=T.device, dtype=T.dtype)


def add_pose_noise(T: Tensor, rot_deg: float, trans_mm: float, generator: torch.Generator | None = None) -> Tensor:
    """Fixed-magnitude noise for robustness studies: T (B,4,4) -> (B,4,4) rotated by exactly rot_deg about
    a uniformly random camera-frame axis (about the model origin) and shifted by trans_mm in a random
    direction."""
    B = T.shape[0]
    axis = torch.randn(B, 3, generator=generator, dtype=torch.float64)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    dirn = torch.randn(B, 3, generator=generator, dtype=torch.float64)
    dirn = dirn / dirn.norm(dim=-1, keepdim=True)
    dR = axis_angle_to_matrix(axis * math.radians(rot_deg)).to(T.device, T.dtype)
    dt = (dirn * trans_mm).to(T.device, T.dtype)
    return make_pose(dR @ T[:, :3, :3], T[:, :3, 3] + dt)

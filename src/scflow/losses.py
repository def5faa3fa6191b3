"""SCFlow training losses: point-matching pose loss (ADD / ADD-S style), its disentangled variant, L1 flow
loss over valid pixels, visibility-mask L1 loss, and the gamma-weighted sequence loss over iterations.

Per-sample losses are averaged over the batch, so every object crop weighs the same whatever its size.
"""

from __future__ import annotations

import torch
from torch import Tensor

from scflow.config import TrainConfig
from scflow.geometry import transform_points


def _point_dist(a: Tensor, b: Tensor, norm: str) -> Tensor:
    """(B,N,3), (B,N,3) -> (B,N) per-point distance ("l2" Euclidean, "l1" sum of |dx|+|dy|+|dz|)."""
    d = a - b
    return d.abs().sum(-1) if norm == "l1" else torch.linalg.vector_norm(d, dim=-1)


def _nearest_dist(gt: Tensor, pred: Tensor, norm: str) -> Tensor:
    """For each gt point the distance to the nearest pred point: (B,N,3), (B,M,3) -> (B,N)."""
    # Centring both sets on the GT centroid keeps the pairwise distances precise in float32.
    c = gt.mean(1, keepdim=True)
    d = torch.cdist(gt - c, pred - c, p=1.0 if norm == "l1" else 2.0, compute_mode="donot_use_mm_for_euclid_dist")
    return d.min(-1).values


def point_match_distance(P_gt: Tensor, P_pred: Tensor, symmetric: Tensor | None = None, norm: str = "l2") -> Tensor:
    """Mean distance between transformed point sets (B,N,3) -> (B,).

    Non-symmetric samples: point i with point i (ADD). Symmetric samples (symmetric (B,) bool): each GT point
    with its nearest predicted point (ADD-S), computed only for those samples.
    """
    out = _point_dist(P_gt, P_pred, norm).mean(-1)
    if symmetric is not None:
        sym = symmetric.to(device=P_gt.device, dtype=torch.bool).reshape(-1)
        if bool(sym.any()):
            idx = sym.nonzero()[:, 0]
            s = _nearest_dist(P_gt[idx], P_pred[idx], norm).mean(-1)
            out = out.index_put((idx,), s)
    return out


def _normalise(loss: Tensor, diameter: Tensor | None) -> Tensor:
    if diameter is None:
        return loss
    return loss / torch.as_tensor(diameter, dtype=loss.dtype, device=loss.device).reshape(-1)


def pose_point_loss(
    T_pred: Tensor,
    T_gt: Tensor,
    points: Tensor,
    diameter: Tensor | None = None,
    symmetric: Tensor | None = None,
    norm: str = "l2",
) -> Tensor:
    """Point-matching pose loss (paper): T_pred, T_gt (B,4,4), points (B,N,3) model mm, diameter (B,) mm
    or None (no normalisation), symmetric (B,) bool -> (B,) mean point distance [/ diameter]."""
    loss = point_match_distance(transform_points(T_gt, points), transform_points(T_pred, points), symmetric, norm)
    return _normalise(loss, diameter)


def _with_t(T: Tensor, t: Tensor) -> Tensor:
    out = T.clone()
    out[:, :3, 3] = t
    return out


def disentangled_pose_loss(
    T_pred: Tensor,
    T_gt: Tensor,
    points: Tensor,
    diameter: Tensor | None = None,
    symmetric: Tensor | None = None,
    norm: str = "l1",
) -> Tensor:
    """Disentangled point loss (authors' choice) -> (B,): the sum of three point-matching terms, each
    replacing one part of the GT pose by the prediction:
    rotation (R_pred, t_gt; nearest-point matching for symmetric samples), image-plane centre
    (R_gt, z_gt * [x_pred/z_pred, y_pred/z_pred, 1], z_pred detached) and depth
    (R_gt, z_pred * [x_gt/z_gt, y_gt/z_gt, 1]), matching the (dx, dy, dz) parametrisation of
    geometry.apply_translation_update: the depth term's gradient reaches only z_pred, the centring term's
    only x_pred, y_pred."""
    t_p, t_g = T_pred[:, :3, 3], T_gt[:, :3, 3]
    z_p, z_g = t_p[:, 2:3], t_g[:, 2:3]
    ones = torch.ones_like(z_p)
    P_gt = transform_points(T_gt, points)
    T_rot = _with_t(T_pred, t_g)
    # The centring term divides by a detached z: otherwise the image-plane error leaks into dz with a sign
    # set by the xy error (the authors build this term from a z without gradient too).
    T_xy = _with_t(T_gt, z_g * torch.cat([t_p[:, :2] / z_p.detach(), ones], -1))
    T_z = _with_t(T_gt, z_p * torch.cat([t_g[:, :2] / z_g, ones], -1))
    loss = point_match_distance(P_gt, transform_points(T_rot, points), symmetric, norm)
    loss = loss + _point_dist(P_gt, transform_points(T_xy, points), norm).mean(-1)
    loss = loss + _point_dist(P_gt, transform_points(T_z, points), norm).mean(-1)
    return _normalise(loss, diameter)


def _masked_mean_per_sample(err: Tensor, region: Tensor, like: Tensor, weight: Tensor | None = None) -> Tensor:
    """err, region (B,H,W), weight (B,) or None -> mean over samples (with any region pixel) of the
    per-sample region mean, each sample's mean times its weight."""
    region = region.to(err.dtype)
    n = region.flatten(1).sum(1)
    per = (err * region).flatten(1).sum(1) / n.clamp_min(1.0)
    if weight is not None:
        per = per * weight.to(per.dtype)
    has = n > 0
    if not bool(has.any()):
        return like.sum() * 0.0  # keeps the graph connected when nothing is supervised
    return per[has].mean()


def size_weights(crop_px: Tensor, ref_px: float, max_weight: float) -> Tensor:
    """Per-sample loss weight by how small the object is in the image: crop_px (B,) the crop's side in
    image pixels -> (B,) ref_px / crop_px clamped to [1, max_weight]; ref_px = 0 -> all ones."""
    if ref_px <= 0:
        return torch.ones_like(crop_px)
    return (ref_px / crop_px.clamp_min(1e-6)).clamp(1.0, max_weight)


def flow_loss(flow_pred: Tensor, flow_gt: Tensor, valid: Tensor, weight: Tensor | None = None) -> Tensor:
    """L1 endpoint error |du| + |dv| over valid pixels: flow_pred, flow_gt (B,2,H,W), valid (B,H,W),
    weight (B,) or None -> scalar (per-sample mean over its valid pixels, times the sample's weight, then
    mean over samples that have any)."""
    err = (flow_pred - flow_gt).abs().sum(1)
    return _masked_mean_per_sample(err, valid.bool(), flow_pred, weight)


def visibility_target(render_mask: Tensor, valid: Tensor) -> Tensor:
    """GT visibility (B,H,W) float: rendered foreground AND valid (visible in the real image, from gt_flow)."""
    return (render_mask.bool() & valid.bool()).float()


def mask_loss(mask_pred: Tensor, target: Tensor, region: Tensor | None = None, weight: Tensor | None = None) -> Tensor:
    """L1 between the predicted visibility (B,1,H,W) in [0,1] and target (B,H,W), over `region` (B,H,W)
    (default: every pixel), weight (B,) or None -> scalar (per-sample mean times its weight, then batch mean)."""
    err = (mask_pred[:, 0] - target.to(mask_pred.dtype)).abs()
    if region is None:
        region = torch.ones_like(err, dtype=torch.bool)
    return _masked_mean_per_sample(err, region.bool(), mask_pred, weight)


def sequence_weights(n: int, gamma: float) -> list[float]:
    """gamma^(N-k) for k = 1..N (the last iteration weighs 1)."""
    return [gamma ** (n - k) for k in range(1, n + 1)]


def sequence_loss(
    outputs: dict,
    T_gt: Tensor,
    points: Tensor,
    diameter: Tensor,
    symmetric: Tensor | None,
    flow_gt: Tensor,
    flow_valid: Tensor,
    render_mask: Tensor,
    cfg: TrainConfig | None = None,
    sample_weight: Tensor | None = None,
) -> tuple[Tensor, dict]:
    """sum_k gamma^(N-k) (w_pose L_pose^k + w_flow L_flow^k + w_mask L_mask^k) over the N iterations.

    outputs: SCFlow.forward's dict (empty `poses` -> no pose term, e.g. PnP variants in training; empty
    `masks` -> no mask term). T_gt (B,4,4); points (B,N,3) model mm; diameter (B,) mm; symmetric (B,) bool;
    flow_gt (B,2,S,S), flow_valid (B,S,S) from geometry.gt_flow; render_mask (B,S,S) = depth0 > 0.
    The mask loss is taken over the rendered foreground (where the mask is used). sample_weight (B,) or
    None weighs each sample's pose, flow and mask terms (size_weights; None: every sample weighs 1).
    Returns (total, components): components hold detached scalars "pose", "flow", "mask" (gamma-weighted
    sums before the w_* weights), "pose_last", "flow_last", "mask_last" and "total".
    """
    cfg = cfg or TrainConfig()
    flows, poses, masks = outputs["flows"], outputs.get("poses", []), outputs.get("masks", [])
    n = len(flows)
    if poses and len(poses) != n or masks and len(masks) != n:
        raise ValueError(f"sequence_loss: {len(poses)} poses, {len(flows)} flows, {len(masks)} masks")
    diam = diameter if cfg.normalise_pose else None
    pose_fn = pose_point_loss if cfg.pose_loss == "points" else disentangled_pose_loss
    target = visibility_target(render_mask, flow_valid)
    zero = flows[0].sum() * 0.0
    total, acc = zero, {"pose": zero, "flow": zero, "mask": zero}
    last = {}
    for k, w in enumerate(sequence_weights(n, cfg.gamma)):
        lf = flow_loss(flows[k], flow_gt, flow_valid, sample_weight)
        lp = zero
        if poses:
            lp = pose_fn(poses[k], T_gt, points, diam, symmetric, cfg.pose_norm)
            lp = (lp if sample_weight is None else lp * sample_weight.to(lp.dtype)).mean()
        lm = mask_loss(masks[k], target, render_mask, sample_weight) if masks else zero
        total = total + w * (cfg.w_pose * lp + cfg.w_flow * lf + cfg.w_mask * lm)
        for name, v in (("pose", lp), ("flow", lf), ("mask", lm)):
            acc[name] = acc[name] + w * v
            last[name] = v
    comps = {k: v.detach() for k, v in acc.items()}
    comps.update({f"{k}_last": v.detach() for k, v in last.items()})
    comps["total"] = total.detach()
    return total, comps

"""The SCFlow network (Hai et al., CVPR 2023): recurrent flow with a shape-constraint lookup and a pose
regressor. `SCFlow.forward` follows the algorithm of docs/method.md step by step.

Resolutions: images and depth at S x S ("full"), features, correlation, GRU and flows inside the loop at
S/8 in 1/8-resolution pixels. Low-resolution pixel i sits at full-resolution coordinate 8 i + 3.5.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn

from scflow.config import ModelConfig
from scflow.errors import InputError
from scflow.geometry import (apply_pose_update, depth_to_object_points, pixel_grid, pose_induced_flow, project,
                             transform_points)
from scflow.model.corr import CorrBlock
from scflow.model.encoder import BasicEncoder
from scflow.model.gauss_newton import cell_correspondences, cell_targets, gauss_newton_pose
from scflow.model.pnp import PnPParams, pnp_poses
from scflow.model.pose_head import PoseHead
from scflow.model.update import UpdateBlock, upsample_bilinear, upsample_convex


def cell_centre_points(X: Tensor, valid: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The 2x2 full-resolution pixels around each 1/8 cell centre (8i + 3.5): X (B,S,S,3), valid (B,S,S)
    -> (Xc (B,h*w*4,3), valid (B,h*w*4) float, uv (h*w*4,2) their pixel coordinates), ordered (h,w,2x2)."""
    B, S = X.shape[0], X.shape[1]
    h = S // 8
    idx = (8 * torch.arange(h, device=X.device)[:, None] + torch.tensor([3, 4], device=X.device)).reshape(-1)
    Xc = X[:, idx][:, :, idx]  # (B, 2h, 2h, 3) rows/cols 8i+3, 8i+4
    vc = valid[:, idx][:, :, idx]
    # (B, h, 2, w, 2, .) -> (B, h, w, 2, 2, .) so that each cell's four pixels are adjacent
    Xc = Xc.reshape(B, h, 2, h, 2, 3).permute(0, 1, 3, 2, 4, 5).reshape(B, -1, 3)
    vc = vc.reshape(B, h, 2, h, 2).permute(0, 1, 3, 2, 4).reshape(B, -1)
    g = idx.to(X.dtype)
    uv = torch.stack(torch.meshgrid(g, g, indexing="xy"), -1)  # (2h, 2h, 2) = (u, v)
    uv = uv.reshape(h, 2, h, 2, 2).permute(0, 2, 1, 3, 4).reshape(-1, 2)
    return Xc, vc.to(X.dtype), uv


def low_res_pose_flow(Xc: Tensor, vc: Tensor, uv: Tensor, K: Tensor, T: Tensor, h: int) -> Tensor:
    """Pose-induced flow at 1/8 (B,2,h,h) in 1/8 pixels from cell_centre_points' output. Equals bilinear
    /8 downsampling of the full-resolution pose-induced flow (zero on background) at 1/16 of the cost."""
    B = Xc.shape[0]
    f = (project(transform_points(T, Xc), K) - uv) * vc[..., None]  # (B, h*h*4, 2)
    return (f.reshape(B, h, h, 4, 2).mean(3) / 8.0).permute(0, 3, 1, 2)


def _fp32_geometry(x: Tensor):
    """Pose geometry runs in float32 even under bf16/fp16 autocast: half-precision matmuls round a ~1 m
    translation by several mm and projections by pixels. A no-op without autocast."""
    return torch.autocast(x.device.type, enabled=False)


class SCFlow(nn.Module):
    """SCFlow(cfg). See forward."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        self.fnet = BasicEncoder(cfg.feat_dim, cfg.enc_widths, cfg.feature_norm)
        self.cnet = BasicEncoder(cfg.hidden_dim + cfg.context_dim, cfg.enc_widths, cfg.context_norm)
        self.update = UpdateBlock(CorrBlock.planes(cfg.corr_levels, cfg.corr_radius), cfg.hidden_dim,
                                  cfg.context_dim, cfg.motion_dims, cfg.motion_out_dim, cfg.flow_head_dim,
                                  cfg.mask_head_dim if cfg.mask_head else None, cfg.upsample == "convex")
        self.pose_head = None
        if cfg.pose == "regressor":
            self.pose_head = PoseHead(cfg.hidden_dim, cfg.crop_size // 8, cfg.pose_flow_dim,
                                      cfg.pose_mask_dim if cfg.mask_head else None, cfg.pose_conv_dim,
                                      cfg.pose_fc_dims, cfg.num_slots, cfg.pose_branches)
        self.pnp_params = PnPParams(cfg.pnp_reproj_px, cfg.pnp_iters, cfg.pnp_max_points, cfg.pnp_min_points)

    def _check(self, real: Tensor, render: Tensor, depth0: Tensor, K: Tensor, T0: Tensor, obj_index: Tensor):
        B, S = real.shape[0], self.cfg.crop_size
        want = {"real": (real, (B, 3, S, S)), "render": (render, (B, 3, S, S)), "depth0": (depth0, (B, S, S)),
                "K": (K, (B, 3, 3)), "T0": (T0, (B, 4, 4)), "obj_index": (obj_index, (B,))}
        for name, (x, shape) in want.items():
            if tuple(x.shape) != shape:
                raise InputError(f"SCFlow.forward {name}", f"shape {tuple(x.shape)}, expected {shape}")
        if not self.cfg.class_agnostic and obj_index.numel() and (
                int(obj_index.min()) < 0 or int(obj_index.max()) >= self.cfg.num_slots):
            raise InputError("SCFlow.forward obj_index", f"values must be in [0, {self.cfg.num_slots})")

    def _upsample(self, base_full: Tensor, delta: Tensor, up_mask: Tensor | None) -> Tensor:
        """Full-resolution flow = base (already full-res) + upsampled residual.

        Shape lookup: base = the exact full-resolution pose-induced flow, so a correct pose gives an exact
        flow (no x8 blur at the silhouette). Free lookup: base = the previous full-resolution flow; for
        bilinear this equals upsampling the accumulated 1/8 flow (RAFT); for convex it sums per-iteration
        upsamplings instead of re-upsampling the total with the last mask (a small deviation from RAFT).
        """
        up = upsample_bilinear(delta) if up_mask is None else upsample_convex(delta, up_mask)
        return base_full + up

    def forward(self, real: Tensor, render: Tensor, depth0: Tensor, K: Tensor, T0: Tensor,
                obj_index: Tensor, iters: int | None = None, run_pnp: bool | None = None,
                return_flows: bool | str = True) -> dict:
        """real, render (B,3,S,S) in [0,1]; depth0 (B,S,S) mm rendered at T0; K (B,3,3) crop intrinsics;
        T0 (B,4,4) the reference pose; obj_index (B,) long slot index (ModelConfig.object_index).

        Returns dict(poses: list of N (B,4,4), flows: list of N (B,2,S,S) render -> real,
        masks: list of N (B,1,S,S) visibility probabilities, empty without a mask head).
        With pose="pnp", PnP (no gradient) runs after every iteration when `run_pnp`; the default runs it
        at eval and, for lookup="shape", also in training, where the PnP pose only sets the next lookup
        centre (its pose-induced flow), exactly as at test time. Free lookup + PnP (PFA) trains without
        PnP; `poses` is then empty. Either way the PnP variants train on flow (+ mask) losses only: their
        poses carry no gradient. pose="gn" solves each iteration's pose from the 1/8 flow and the mask
        (model/gauss_newton.py), differentiably: it trains on all losses like the regressor.
        return_flows=False skips the full-resolution flows and masks (both lists empty): faster inference;
        "last" computes them for the final iteration only (lists of length 1; what the Refiner's confidence
        needs). "last" saves work with the shape lookup only: the free lookup accumulates its
        full-resolution flow over the iterations.
        """
        cfg = self.cfg
        iters = cfg.iters if iters is None else int(iters)
        self._check(real, render, depth0, K, T0, obj_index)
        if return_flows not in (True, False, "last"):
            raise InputError("SCFlow.forward return_flows", f"must be True, False or 'last', got {return_flows!r}")
        B, S = real.shape[0], cfg.crop_size
        if run_pnp is None:
            run_pnp = not self.training or cfg.lookup == "shape"
        use_pnp = cfg.pose == "pnp" and bool(run_pnp)
        # Shape-constraint lookup needs a pose at every iteration; without PnP (run_pnp=False) the PnP
        # variants have none and look up along their own flow, as RAFT/PFA train.
        shape_lookup = cfg.lookup == "shape" and (cfg.pose in ("regressor", "gn") or use_pnp)

        # 1. Features of both crops with one encoder call; context from the render only.
        f_render, f_real = self.fnet(torch.cat([render, real], 0)).chunk(2, 0)
        ctx = self.cnet(render)
        h = torch.tanh(ctx[:, :cfg.hidden_dim])
        c = torch.relu(ctx[:, cfg.hidden_dim:])
        # 2. All-pairs correlation pyramid, once.
        corr = CorrBlock(f_render, f_real, cfg.corr_levels, cfg.corr_radius)
        # 3. Object coordinates of the rendered foreground, once (model frame, fixed through the loop).
        K = K.to(real.dtype)
        T = T0.detach().to(real.dtype)
        fg = depth0 > 0
        with _fp32_geometry(real):
            X = depth_to_object_points(depth0.to(real.dtype), K, T)
        hs = S // 8
        Xc, vc, uvc = cell_centre_points(X, fg)
        only_last = return_flows == "last" and shape_lookup and not use_pnp
        if cfg.pose == "gn":  # the solver's correspondences are fixed through the loop; only targets change
            with _fp32_geometry(real):
                Xg, coeff, base = cell_correspondences(Xc.float(), vc.float(), uvc.float())
                w_cells = coeff.sum(2)

        def full_at(k: int) -> bool:  # full-resolution flow (and mask) wanted at iteration k
            return (k == iters - 1) if only_last else bool(return_flows) or use_pnp
        coords0 = pixel_grid(hs, hs, real.device, real.dtype).permute(2, 0, 1)[None]  # (1,2,h,w)
        # Pose-induced flow of the current pose: zero at T0 (X was back-projected from it).
        pif_full = real.new_zeros(B, 2, S, S)
        pif = real.new_zeros(B, 2, hs, hs)
        flow = real.new_zeros(B, 2, hs, hs)  # network flow F_k at 1/8
        flow_full = pif_full
        poses, flows, masks = [], [], []

        for k in range(iters):
            full = full_at(k)
            # 4. Lookup centre: pose-induced flow (shape) or the accumulated own flow (free). Detached.
            if shape_lookup:
                look, look_full = pif.detach(), pif_full.detach()
            else:
                look, look_full = flow.detach(), flow_full.detach()
            corr_feat = corr(coords0 + look)
            # 5. GRU update (hidden state NOT detached) -> residual flow, visibility mask.
            h, delta, mask_logit, up_mask = self.update(h, c, corr_feat, look)
            flow = look + delta                                    # intermediate flow F_k (1/8)
            if full:
                flow_full = self._upsample(look_full, delta, up_mask)  # (B,2,S,S)
                flows.append(flow_full)
            mask_low = None
            if mask_logit is not None:
                mask_low = torch.sigmoid(mask_logit)
                if full:
                    masks.append(torch.sigmoid(upsample_bilinear(mask_logit, scale_values=False)))
            # 6. Pose from the intermediate flow.
            if self.pose_head is not None:
                # The regressor sees the flow relative to the current pose (= delta for the shape lookup).
                resid = flow - pif.detach()
                # Authors: the pose loss also trains the mask branch through the head (detach_mask=False).
                m = None if mask_low is None else (mask_low.detach() if cfg.detach_mask else mask_low)
                rot6d, d = self.pose_head(h, resid, m, obj_index)
                with _fp32_geometry(real):
                    T = apply_pose_update(T.detach(), rot6d.float(), d.float(), detach_z=cfg.detach_z)
            elif cfg.pose == "gn":
                # The pose whose pose-induced flow best matches the network's flow (model/gauss_newton.py);
                # the pose loss reaches the flow and the visibility weights through the solve (with detached
                # weights the GN pose followed bad flow: held-out ADD +16% instead of -0.3% after 300 tiny steps).
                with _fp32_geometry(real):
                    w = w_cells if mask_low is None else w_cells * mask_low.float().reshape(B, -1)
                    T = gauss_newton_pose(T.detach().float(), Xg, cell_targets(base, flow.float()), w, K.float(),
                                          steps=cfg.gn_steps, huber_px=cfg.gn_huber_px,
                                          min_points=cfg.pnp_min_points, coeff=coeff).to(real.dtype)
            elif use_pnp:
                sel = fg
                if masks:  # prefer pixels the mask head calls visible, if enough of them
                    vis = fg & (masks[-1][:, 0] > 0.5)
                    enough = vis.flatten(1).sum(1) >= cfg.pnp_min_points
                    sel = torch.where(enough[:, None, None], vis, fg)
                T, _ = pnp_poses(flow_full.detach(), X, sel, K, T.detach(), self.pnp_params)
            else:
                continue
            poses.append(T)
            # 7. New pose-induced flow from X under the new (detached) pose, for the next lookup.
            with _fp32_geometry(real):
                pif = low_res_pose_flow(Xc, vc, uvc, K, T.detach(), hs)
                if k + 1 < iters and full_at(k + 1):
                    pif_full = pose_induced_flow(X, fg, K, T.detach())
        if not return_flows:
            flows, masks = [], []
        return {"poses": poses, "flows": flows, "masks": masks}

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
from scflow.geometry import depth_to_object_points, pixel_grid, pose_induced_flow, project, transform_points
from scflow.model.corr import CorrBlock
from scflow.model.encoder import BasicEncoder
from scflow.model.pose_head import PoseHead
from scflow.model.pose_step import Frame, Iterate, fp32_geometry, pose_step_for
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


class SCFlow(nn.Module):
    """SCFlow(cfg). See forward."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        self.fnet = BasicEncoder(cfg.feat_dim, cfg.enc_widths, cfg.feature_norm)
        self.cnet = BasicEncoder(cfg.hidden_dim + cfg.context_dim, cfg.context_enc_widths, cfg.context_norm)
        self.update = UpdateBlock(
            CorrBlock.planes(cfg.corr_levels, cfg.corr_radius),
            cfg.hidden_dim,
            cfg.context_dim,
            cfg.motion_dims,
            cfg.motion_out_dim,
            cfg.flow_head_dim,
            cfg.mask_head_dim if cfg.mask_head else None,
            cfg.upsample == "convex",
        )
        self.pose_head = None
        if cfg.pose == "regressor":
            self.pose_head = PoseHead(
                cfg.hidden_dim,
                cfg.crop_size // 8,
                cfg.pose_flow_dim,
                cfg.pose_mask_dim if cfg.mask_head else None,
                cfg.pose_conv_dim,
                cfg.pose_fc_dims,
                cfg.num_slots,
                cfg.pose_branches,
            )
        self.pose_step = pose_step_for(cfg, self.pose_head)  # step 6, chosen once (model/pose_step.py)

    def _check(self, real: Tensor, render: Tensor, depth0: Tensor, K: Tensor, T0: Tensor, obj_index: Tensor):
        B, S = real.shape[0], self.cfg.crop_size
        want = {
            "real": (real, (B, 3, S, S)),
            "render": (render, (B, 3, S, S)),
            "depth0": (depth0, (B, S, S)),
            "K": (K, (B, 3, 3)),
            "T0": (T0, (B, 4, 4)),
            "obj_index": (obj_index, (B,)),
        }
        for name, (x, shape) in want.items():
            if tuple(x.shape) != shape:
                raise InputError(f"SCFlow.forward {name}", f"shape {tuple(x.shape)}, expected {shape}")
        if (
            not self.cfg.class_agnostic
            and obj_index.numel()
            and (int(obj_index.min()) < 0 or int(obj_index.max()) >= self.cfg.num_slots)
        ):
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

    def forward(
        self,
        real: Tensor,
        render: Tensor,
        depth0: Tensor,
        K: Tensor,
        T0: Tensor,
        obj_index: Tensor,
        iters: int | None = None,
        run_pnp: bool | None = None,
        return_flows: bool | str = True,
    ) -> dict:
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
        B, S, hs = real.shape[0], cfg.crop_size, cfg.crop_size // 8
        step = self.pose_step
        if run_pnp is None:
            run_pnp = not self.training or cfg.lookup == "shape"
        if step.needs_full_flow and not run_pnp:
            step = None  # PnP variants trained without PnP have no pose: they look up along their own flow
        shape_lookup = cfg.lookup == "shape" and step is not None
        only_last = return_flows == "last" and shape_lookup and not (step and step.needs_full_flow)

        def full_at(k: int) -> bool:  # full-resolution flow (and mask) wanted at iteration k
            return (k == iters - 1) if only_last else bool(return_flows) or bool(step and step.needs_full_flow)

        # 1. Features of both crops with one encoder call; context from the render only.
        f_render, f_real = self.fnet(torch.cat([render, real], 0)).chunk(2, 0)
        h, c = self.context(render)
        # 2. All-pairs correlation pyramid, once.
        corr = self.correlation(f_render, f_real)
        # 3. Object coordinates of the rendered foreground, once (model frame, fixed through the loop).
        T = T0.detach().to(real.dtype)
        frame = self.geometry(depth0.to(real.dtype), K.to(real.dtype), T, obj_index)
        if step is not None:
            frame = step.start(frame)
        coords0 = pixel_grid(hs, hs, real.device, real.dtype).permute(2, 0, 1)[None]  # (1,2,h,w)
        # Pose-induced flow of the current pose: zero at T0 (X was back-projected from it).
        pif, pif_full = real.new_zeros(B, 2, hs, hs), real.new_zeros(B, 2, S, S)
        flow, flow_full = real.new_zeros(B, 2, hs, hs), pif_full  # network flow F_k at 1/8, full res
        poses, flows, masks = [], [], []
        for k in range(iters):
            # 4. Lookup centre: pose-induced flow (shape) or the accumulated own flow (free). Detached.
            look, look_full = (pif, pif_full) if shape_lookup else (flow, flow_full)
            look, look_full = look.detach(), look_full.detach()
            # 5. GRU update (hidden state NOT detached) -> residual flow, visibility mask.
            h, delta, mask_logit, up_mask = self.update(h, c, corr(coords0 + look), look)
            flow = look + delta  # intermediate flow F_k (1/8)
            mask_low = None if mask_logit is None else torch.sigmoid(mask_logit)
            it = Iterate(h, flow, pif, mask_low)
            if full_at(k):
                it.flow_full = flow_full = self._upsample(look_full, delta, up_mask)  # (B,2,S,S)
                flows.append(flow_full)
                if mask_logit is not None:
                    it.mask_full = torch.sigmoid(upsample_bilinear(mask_logit, scale_values=False))
                    masks.append(it.mask_full)
            if step is None:
                continue
            # 6. Pose from the intermediate flow (regressor, Gauss-Newton or PnP: model/pose_step.py).
            T = step(frame, it, T)
            poses.append(T)
            # 7. New pose-induced flow from X under the new (detached) pose, for the next lookup.
            pif, pif_full = self.pose_flow(
                frame, T.detach(), full=k + 1 < iters and full_at(k + 1), previous_full=pif_full
            )
        if not return_flows:
            flows, masks = [], []
        return {"poses": poses, "flows": flows, "masks": masks}

    def correlation(self, f_render: Tensor, f_real: Tensor) -> CorrBlock:
        """All-pairs correlation pyramid of the two feature maps (B,C,h,w); calling it looks up a window."""
        return CorrBlock(f_render, f_real, self.cfg.corr_levels, self.cfg.corr_radius)

    def context(self, render: Tensor) -> tuple[Tensor, Tensor]:
        """render (B,3,S,S) -> GRU initial state h = tanh, context c = relu halves (B,hidden|context,h,w)."""
        ctx = self.cnet(render)
        return torch.tanh(ctx[:, : self.cfg.hidden_dim]), torch.relu(ctx[:, self.cfg.hidden_dim :])

    def geometry(self, depth0: Tensor, K: Tensor, T: Tensor, obj_index: Tensor) -> Frame:
        """Back-projected object coordinates of the render at T and their 1/8 cell samples (model/pose_step.Frame)."""
        fg = depth0 > 0
        with fp32_geometry(depth0):
            X = depth_to_object_points(depth0, K, T)
        Xc, vc, uvc = cell_centre_points(X, fg)
        return Frame(X, fg, Xc, vc, uvc, K, obj_index)

    def pose_flow(self, frame: Frame, T: Tensor, full: bool, previous_full: Tensor) -> tuple[Tensor, Tensor]:
        """Pose-induced flow of pose T at 1/8 (B,2,h,w) and, when `full`, at full resolution (else the
        previous full-resolution one is kept: nothing downstream reads it)."""
        hs = self.cfg.crop_size // 8
        with fp32_geometry(T):
            pif = low_res_pose_flow(frame.Xc, frame.vc, frame.uvc, frame.K, T, hs)
            pif_full = pose_induced_flow(frame.X, frame.fg, frame.K, T) if full else previous_full
        return pif, pif_full

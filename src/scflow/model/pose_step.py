"""Step 6 of SCFlow.forward, one class per pose mode: the pose after an iteration, from that iteration's flow.

Each step is chosen once, when the network is built (`pose_step_for`), as RAFT chooses its update block,
and all share one signature:

    frame = step.start(frame)                      # once per forward (what the step precomputes)
    T = step(frame, it: Iterate, T: (B,4,4))       # after every iteration -> (B,4,4)

- RegressorStep (SCFlow, the paper): the pose head regresses a residual pose from the GRU state, the flow
  relative to the current pose and the visibility mask; trained end to end.
- GaussNewtonStep (ours, model/gauss_newton.py): the pose whose pose-induced flow best matches the network's
  1/8 flow, a few differentiable Gauss-Newton steps; trained on the same losses through the solve.
- PnPStep (PFA-style): RANSAC-PnP on the full-resolution flow; no gradient, so the network trains on the
  flow (+ mask) losses only.

`Frame` holds what is fixed through the loop (computed once per forward), `Iterate` one iteration's outputs.
The regressor's weights stay registered on SCFlow as `pose_head` (checkpoint keys); the step objects are
plain callables around it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import Tensor

from scflow.geometry import apply_pose_update
from scflow.model.gauss_newton import cell_correspondences, cell_targets, gauss_newton_pose
from scflow.model.pnp import PnPParams, pnp_poses


def fp32_geometry(x: Tensor):
    """Pose geometry runs in float32 even under bf16/fp16 autocast: half-precision matmuls round a ~1 m
    translation by several mm and projections by pixels. A no-op without autocast."""
    return torch.autocast(x.device.type, enabled=False)


@dataclass
class Frame:
    """Fixed through the loop. X (B,S,S,3) object coordinates of the rendered pixels (model frame), fg (B,S,S)
    rendered foreground, Xc/vc/uvc the 2x2 pixels around each 1/8 cell centre (model.scflow.cell_centre_points),
    K (B,3,3) crop intrinsics, obj_index (B,) pose-head slots."""

    X: Tensor
    fg: Tensor
    Xc: Tensor
    vc: Tensor
    uvc: Tensor
    K: Tensor
    obj_index: Tensor
    solver: tuple | None = None  # what a step precomputes once per forward (GaussNewtonStep.start)


@dataclass
class Iterate:
    """One iteration's outputs. h (B,hidden,h,w) GRU state; flow (B,2,h,w) intermediate flow at 1/8;
    pif (B,2,h,w) pose-induced flow of the current pose at 1/8 (detached); mask_low (B,1,h,w) visibility
    probability or None; flow_full (B,2,S,S) / mask_full (B,1,S,S) full resolution, None where not made."""

    h: Tensor
    flow: Tensor
    pif: Tensor
    mask_low: Tensor | None
    flow_full: Tensor | None = None
    mask_full: Tensor | None = None


class RegressorStep:
    """The paper's pose regressor (model/pose_head.py) and the translation update of geometry.py."""

    needs_full_flow = False

    def __init__(self, head, detach_mask: bool, detach_z: bool):
        self.head, self.detach_mask, self.detach_z = head, detach_mask, detach_z

    def start(self, frame: Frame) -> Frame:
        return frame

    def __call__(self, frame: Frame, it: Iterate, T: Tensor) -> Tensor:
        resid = it.flow - it.pif  # the flow relative to the current pose (= delta for the shape lookup)
        m = it.mask_low
        # Authors: the pose loss also trains the mask branch through the head (detach_mask=False).
        if m is not None and self.detach_mask:
            m = m.detach()
        rot6d, d = self.head(it.h, resid, m, frame.obj_index)
        with fp32_geometry(it.flow):
            return apply_pose_update(T.detach(), rot6d.float(), d.float(), detach_z=self.detach_z)


class GaussNewtonStep:
    """The pose whose pose-induced flow best matches the network's 1/8 flow (model/gauss_newton.py).

    The pose loss reaches the flow and the visibility weights through the solve (with detached weights the
    GN pose followed bad flow: held-out ADD +16% instead of -0.3% after 300 tiny steps)."""

    needs_full_flow = False

    def __init__(self, steps: int, huber_px: float, min_points: int):
        self.steps, self.huber_px, self.min_points = steps, huber_px, min_points

    def start(self, frame: Frame) -> Frame:
        # The solver's correspondences are fixed through the loop; only the targets change.
        with fp32_geometry(frame.Xc):
            Xg, coeff, base = cell_correspondences(frame.Xc.float(), frame.vc.float(), frame.uvc.float())
        return dataclasses.replace(frame, solver=(Xg, coeff, base, coeff.sum(2)))

    def __call__(self, frame: Frame, it: Iterate, T: Tensor) -> Tensor:
        Xg, coeff, base, w_cells = frame.solver
        B = T.shape[0]
        with fp32_geometry(it.flow):
            w = w_cells if it.mask_low is None else w_cells * it.mask_low.float().reshape(B, -1)
            T_new = gauss_newton_pose(
                T.detach().float(),
                Xg,
                cell_targets(base, it.flow.float()),
                w,
                frame.K.float(),
                steps=self.steps,
                huber_px=self.huber_px,
                min_points=self.min_points,
                coeff=coeff,
            )
        return T_new.to(T.dtype)


class PnPStep:
    """RANSAC-PnP (no gradient) on the full-resolution flow, on the pixels the mask head calls visible when
    there are enough of them, else on the whole rendered foreground."""

    needs_full_flow = True

    def __init__(self, params: PnPParams):
        self.params = params

    def start(self, frame: Frame) -> Frame:
        return frame

    def __call__(self, frame: Frame, it: Iterate, T: Tensor) -> Tensor:
        sel = frame.fg
        if it.mask_full is not None:
            vis = frame.fg & (it.mask_full[:, 0] > 0.5)
            enough = vis.flatten(1).sum(1) >= self.params.min_points
            sel = torch.where(enough[:, None, None], vis, frame.fg)
        T_new, _ = pnp_poses(it.flow_full.detach(), frame.X, sel, frame.K, T.detach(), self.params)
        return T_new


def pose_step_for(cfg, pose_head) -> RegressorStep | GaussNewtonStep | PnPStep:
    """The step of cfg.pose: "regressor" (needs the built pose_head), "gn" or "pnp"."""
    if cfg.pose == "regressor":
        return RegressorStep(pose_head, cfg.detach_mask, cfg.detach_z)
    if cfg.pose == "gn":
        return GaussNewtonStep(cfg.gn_steps, cfg.gn_huber_px, cfg.pnp_min_points)
    return PnPStep(PnPParams(cfg.pnp_reproj_px, cfg.pnp_iters, cfg.pnp_max_points, cfg.pnp_min_points))

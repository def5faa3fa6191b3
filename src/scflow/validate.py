"""Validation inside training: a fixed held-out set of crops, refined once under each evaluation protocol.

The two protocols (docs/method.md, "Evaluation protocols"): `detector` perturbs the GT with Euler angles
N(0, 5 deg) each, x, y N(0, 5 mm), z N(0, 20 mm), as a detector's poses are off (the paper's tables refine
PoseCNN); `paper` with the training jitter N(0, 15 deg) / 15 / 15 / 50 mm (robustness). The set is a pure
function of (dataset, split, seed, n): the same crops at every validation and in every run, so curves of
different recipes on the same set compare.

Per protocol: ADD(-S)-0.1d (share of crops whose final-iteration ADD, or ADD-S for symmetric objects, is
below 10% of the diameter), mean ADD(-S) in mm, and the flow end-point error (px, over gt_flow's valid
pixels) of the final flow, with the same three for the initial poses (zero flow).
"""

from __future__ import annotations

import dataclasses
from contextlib import nullcontext

import torch

from scflow.protocols import PROTOCOLS, protocol_noise  # noqa: F401  (defined once, re-exported here)


def add_s(T_pred: torch.Tensor, T_gt: torch.Tensor, points: torch.Tensor, symmetric: torch.Tensor) -> torch.Tensor:
    """ADD (ADD-S for symmetric samples) in mm: (B,4,4), (B,4,4), (B,N,3), (B,) bool -> (B,)."""
    from scflow.geometry import transform_points
    from scflow.losses import point_match_distance

    pts = points.float()
    return point_match_distance(
        transform_points(T_gt.float(), pts), transform_points(T_pred.float(), pts), symmetric, "l2"
    )


class HeldOut:
    """The fixed validation crops of one split, per protocol (built once, CPU tensors)."""

    def __init__(
        self,
        data: str,
        split: str,
        objects,
        crop_size: int,
        train_cfg,
        n: int = 256,
        seed: int = 20231,
        batch_size: int = 32,
        min_visib: float = 0.2,
        protocols: tuple[str, ...] = ("detector", "paper"),
    ):
        from scflow.data import CropDataset, build_index, heldout_batches, open_sources
        from scflow.errors import InputError

        _, sources = open_sources([data], split)
        index = build_index(sources, objects.obj_ids, min_visib)
        if len(index) == 0:
            raise InputError(f"{data}/{split}", "no GT instance of the run's objects to validate on")
        self.where = f"{data}/{split}"
        self.batches: dict[str, list[dict]] = {}
        for name in protocols:
            rot, xy, z = protocol_noise(name)
            tc = dataclasses.replace(train_cfg, rot_std_deg=rot, xy_std=xy, z_std=z, p_detector_noise=0.0)
            ds = CropDataset(sources, index, objects, crop_size, tc, seed, augment=False)
            self.batches[name] = heldout_batches(ds, int(n), int(batch_size))

    @torch.no_grad()
    def evaluate(self, model, renderer, objects, mcfg, device) -> dict[str, float]:
        """{<protocol>_add01, <protocol>_add_mm, <protocol>_epe_px, and the *0 initial-pose twins}."""
        from scflow.geometry import flow_norm, gt_flow
        from scflow.train import forward_batch

        was = model.training
        model.eval()
        res: dict[str, float] = {}
        try:
            for name, batches in self.batches.items():
                e0, e1, d, f0, f1 = [], [], [], [], []
                for batch in batches:
                    out, _, depth0, b = forward_batch(model, batch, renderer, objects, mcfg, device, nullcontext)
                    sym = b["symmetric"]
                    e0.append(add_s(b["T0"], b["T_gt"], b["points"], sym))
                    T = out["poses"][-1] if out["poses"] else b["T0"]
                    e1.append(add_s(T, b["T_gt"], b["points"], sym))
                    d.append(b["diameter"].float())
                    flow, valid = gt_flow(
                        depth0.float(), b["K"].float(), b["T0"].float(), b["T_gt"].float(), b["visib"]
                    )
                    v = valid.float()
                    n = v.flatten(1).sum(1)
                    has = n > 0
                    f0.append((flow_norm(flow) * v).flatten(1).sum(1)[has] / n[has])
                    if out["flows"]:
                        err = flow_norm(out["flows"][-1].float() - flow) * v
                        f1.append(err.flatten(1).sum(1)[has] / n[has])
                e0, e1, d = torch.cat(e0), torch.cat(e1), torch.cat(d)
                res[f"{name}_add01_0"] = float((e0 < 0.1 * d).float().mean())
                res[f"{name}_add01"] = float((e1 < 0.1 * d).float().mean())
                res[f"{name}_add_mm_0"] = float(e0.mean())
                res[f"{name}_add_mm"] = float(e1.mean())
                res[f"{name}_epe_px_0"] = float(torch.cat(f0).mean())
                res[f"{name}_epe_px"] = float(torch.cat(f1).mean()) if f1 else float("nan")
        finally:
            model.train(was)
        return res


def is_better(new: dict, best: dict | None, protocol: str = "detector") -> bool:
    """Model selection: higher ADD(-S)-0.1d under `protocol`, ties broken by the lower mean ADD(-S)."""
    if best is None:
        return True
    a, b = new[f"{protocol}_add01"], best[f"{protocol}_add01"]
    if a != b:
        return a > b
    return new[f"{protocol}_add_mm"] < best[f"{protocol}_add_mm"]

"""Polish: learning-free DIS-flow + RANSAC-PnP rounds from the network's pose (the optional last stage).

pipeline: ... -> recurrent update with pose-induced lookup -> pose -> **polish** -> results CSV

Why a classical stage after the network (measured in `benchmarks/polish/`, shipped demo refiner):
- started at the GT pose, the network moves objects by a median 5.8 mm along the camera ray (90th percentile
  19 mm) on scflow's own images: its depth is as precise as its coarse (1/8 resolution) flow;
- on images another renderer made over photographs it is also biased towards the camera (-5 mm on average,
  -11 mm for the textured ball);
- OpenCV's DIS flow between the render at the network's pose and the image is computed at full crop resolution
  from the object's texture: on textured objects it brings those to a median 1.2-1.7 mm. From a detector's
  pose it often starts outside its basin (the baseline alone, three rounds, stays below the network); the
  network brings the pose into that basin and the polish refines it.
- On weakly textured objects the pattern DIS follows is mostly shading, and a render under a fixed light has
  it in the wrong place: each round renders the object under the light fitted to the image instead
  (`scflow.shading`), and with it a second round converges where it drifted before.
- Where another object stands in front, the flow there follows the occluder: the image's other instances,
  rendered at their current poses, mark those pixels, and the flow, the light fit and PnP leave them out
  (`scflow.baseline.occlusion_masks`). Objects no estimate covers still occlude unseen.
- Where the object is small in the image (projected box under 60 px), the 256 px crop magnifies it over 4x and
  DIS cannot resolve its scale: the polish's losses there are depth errors (median 0.14 d where it lost a pose
  the network had right, against 0.03 d for the network). Those instances keep the network's pose.

The rounds are `scflow.baseline.DisPnP` with `POLISH_PARAMS` on the Refiner's own renderer and crop points.
An instance whose PnP fails (too few matches or inliers, or a pose off the image) keeps its pose.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
from torch import Tensor

from scflow.baseline import DisPnP, Params
from scflow.checkpoint import inference_record
from scflow.errors import InputError

MODES = ("none", "dis")

# Two rounds under the light fitted to the image (scflow.shading), with a stricter forward-backward check than
# the baseline's 2 px. Chosen on the own data's val split, never a test split (benchmarks/polish/results.md):
# the 1 px check took one round from 0.658 to 0.702 ADD(-S)-0.1d at the same cost (larger crops, 320-448 px,
# gave 0.667-0.690 at 1.5-3x the cost); under the fixed light a second round drifted (0.651), under the fitted
# one it converges: one round 0.709, two 0.734, three 0.735 (ADD(-S)-0.05d 0.527 -> 0.614 at two). Leaving
# out what the image's other instances hide (10 mm margin): own val 0.734 -> 0.746 (paper protocol 0.582 ->
# 0.600), the foreign-like validation split 0.735 -> 0.775 (mean of two noise draws; 5 / 20 mm margins within
# noise: 0.746 / 0.750 own, 0.775 / 0.767 foreign-like). Instances whose projected box is under 60 px keep the
# network's pose (session 13, same network poses, detector protocol, share within 0.1 d: own val 0.772 -> 0.790,
# foreign-like 0.773 -> 0.787, a plateau from 55 to 65 px on both; the judge's BOP scores, own val one draw,
# 0.762 -> 0.784 and 0.794 -> 0.806, paper protocol 0.615 -> 0.634 and 0.557 -> 0.554).
POLISH_PARAMS = Params(iters=2, fb_px=1.0, fit_light=True, occlusion=True, min_box_px=60.0)


def check_mode(mode: str) -> str:
    """'none' | 'dis' -> itself; anything else raises InputError."""
    if mode not in MODES:
        raise InputError("polish", f"unknown polish {mode!r} (known: {', '.join(MODES)})")
    return mode


def default_mode(meta) -> str:
    """The polish a checkpoint recommends (meta.extra["inference"]["polish"], written at export from
    measured held-out accuracy), else 'none'."""
    mode = inference_record(meta).get("polish", "none")
    return mode if mode in MODES else "none"


class Polisher:
    """DIS + RANSAC-PnP rounds per instance, image by image, on a renderer that holds the meshes.

    renderer: a `scflow.render` renderer with every object added; points: obj_id -> (P,3) crop points (the
    Refiner's, so that the crop is the one the network saw); params: `scflow.baseline.Params` (default
    POLISH_PARAMS)."""

    def __init__(self, renderer, points, params=None):
        self.dis_pnp = DisPnP(params=params or POLISH_PARAMS, renderer=renderer, points=points)

    def __call__(
        self, images: list[Tensor], K: Tensor, obj_ids: list[int], poses: Tensor, image_index: Tensor, live: list[int]
    ) -> Tensor:
        """images: I (3,H,W) float tensors in [0,1]; K (I,3,3); obj_ids N; poses (N,4,4) float64 CPU;
        image_index (N,) long; live: the instances to polish -> (N,4,4) float64, the others unchanged."""
        out = poses.clone()
        threads = cv2.getNumThreads()
        cv2.setNumThreads(1)  # DIS per crop is small; OpenCV's pool only competes with torch's threads
        try:
            for im in sorted({int(image_index[i]) for i in live}):
                rows = [i for i in live if int(image_index[i]) == im]
                u8 = (images[im].permute(1, 2, 0).clamp(0, 1) * 255.0).round().to(torch.uint8).cpu().numpy()
                T, _, _ = self.dis_pnp.refine_image(
                    u8, K[im].cpu().numpy().astype(np.float64), [obj_ids[i] for i in rows], poses[rows].numpy()
                )
                out[rows] = torch.from_numpy(T)
        finally:
            cv2.setNumThreads(threads)
        return out

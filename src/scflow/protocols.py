"""The evaluation protocols: how the GT is perturbed into initial poses, in one place.

`detector` perturbs the GT with Euler angles N(0, 5 deg) each, x, y N(0, 5 mm), z N(0, 20 mm), about as far
off as a detector's poses are (the paper's tables refine PoseCNN); `paper` uses the paper's training jitter,
N(0, 15 deg) / 15 / 15 / 50 mm (a robustness test). Training validation (`validate.py`), `scflow demo`,
`scflow perturb` and the benchmarks all draw their initial poses from here, so their numbers compare.
"""

from __future__ import annotations

import numpy as np
import torch

# name -> (Euler-angle std in deg, each angle; x and y std in mm; z std in mm)
PROTOCOLS = {"detector": (5.0, 5.0, 20.0), "paper": (15.0, 15.0, 50.0)}


def protocol_noise(name: str) -> tuple[float, float, float]:
    """(rot std deg, xy std mm, z std mm) of an evaluation protocol; InputError for an unknown name."""
    from scflow.errors import InputError

    if not isinstance(name, str) or name not in PROTOCOLS:
        raise InputError("protocol", f"must be one of {sorted(PROTOCOLS)}, got {name!r}")
    return PROTOCOLS[name]


def perturbed_initial_poses(split, protocol: str = "detector", seed: int = 0, models_info=None) -> list:
    """One `PoseEstimate` (score 1, time -1) per GT instance of `split` (a `BopSplit`), in scene / image /
    GT order, the GT perturbed with the noise of `protocol` (`geometry.perturb_pose`, its default bounds);
    deterministic for a seed. With models_info the ADD <= 1 diameter rejection applies (points = the
    model's bounding-box corners, a cheap stand-in for the surface)."""
    from scflow.bop.results import PoseEstimate
    from scflow.geometry import make_pose, perturb_pose

    # Validate first: an old positional call (split, seed, info) fails here instead of drawing silently.
    rot, xy, z = protocol_noise(protocol)
    rows, Ts = [], []
    for s in split.scene_ids:
        for im in split.image_ids(s):
            for g in split.gt(s, im):
                rows.append((s, im, int(g.obj_id)))
                Ts.append(
                    make_pose(
                        torch.as_tensor(g.R, dtype=torch.float64)[None],
                        torch.as_tensor(g.t, dtype=torch.float64).reshape(1, 3),
                    )[0]
                )
    if not rows:
        return []
    T = torch.stack(Ts)
    points = diam = None
    if models_info:
        corners = []
        for _, _, o in rows:
            mi = models_info[o]
            lo, size = np.asarray(mi.min, dtype=np.float64), np.asarray(mi.size, dtype=np.float64)
            c = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=np.float64)
            corners.append(lo + c * size)
        points = torch.as_tensor(np.stack(corners))
        diam = torch.tensor([float(models_info[o].diameter) for _, _, o in rows], dtype=torch.float64)
    g = torch.Generator().manual_seed(int(seed))
    T0 = perturb_pose(T, rot_std_deg=rot, xy_std=xy, z_std=z, generator=g, points=points, diameter=diam).numpy()
    return [
        PoseEstimate(s, im, o, 1.0, T0[i, :3, :3].copy(), T0[i, :3, 3].copy(), -1.0)
        for i, (s, im, o) in enumerate(rows)
    ]

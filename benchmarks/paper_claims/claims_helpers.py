"""Helpers of run.py (imported as claims_helpers) with no stage bookkeeping: provenance, target selection and
the paper's initial-pose noise."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
PAPER_NOISE = {"rot_deg": 15.0, "xy_mm": 15.0, "z_mm": 50.0}


# ------------------------------------------------------------------------------------------ provenance
def git_commit(start: Path = HERE) -> str | None:
    """HEAD commit, read from the .git folder like `git rev-parse HEAD` (no git process is started);
    None when not in a checkout or unreadable."""
    for d in [start, *start.parents]:
        g = d / ".git"
        try:
            if g.is_file():  # worktree / submodule: "gitdir: PATH"
                g = (d / g.read_text().split(":", 1)[1].strip()).resolve()
            if not g.is_dir():
                continue
            head = (g / "HEAD").read_text().strip()
            if not head.startswith("ref:"):
                return head  # detached HEAD
            ref = head.split(None, 1)[1]
            common = g / "commondir"
            bases = [g] + ([(g / common.read_text().strip()).resolve()] if common.is_file() else [])
            for base in bases:
                if (base / ref).is_file():
                    return (base / ref).read_text().strip()
                packed = base / "packed-refs"
                if packed.is_file():
                    for line in packed.read_text().splitlines():
                        if line.endswith(" " + ref):
                            return line.split()[0]
        except OSError:
            return None
        return None
    return None


# The results.json "hardware" fields (schema scflow.paper_claims/1).
HARDWARE_KEYS = ("cpu", "cpu_count", "torch_threads", "gpu", "cuda", "platform", "python")


def hardware() -> dict:
    from scflow.hardware import describe

    d = describe()
    return {k: d[k] for k in HARDWARE_KEYS}


# ------------------------------------------------------------------------------------------ initial poses
def select_targets(split, max_targets: int | None, seed: int) -> list:
    """The split's targets, or a seeded random subset of whole targets with <= max_targets instances."""
    targets = split.targets()
    if max_targets is None or sum(t.inst_count for t in targets) <= max_targets:
        return targets
    order = np.random.default_rng(seed).permutation(len(targets))
    keep, n = [], 0
    for i in order:
        if n + targets[i].inst_count <= max_targets:
            keep.append(int(i))
            n += targets[i].inst_count
    return [targets[i] for i in sorted(keep)]


def gt_base(split, targets) -> list:
    """One PoseEstimate at the GT pose of each valid target instance (the inst_count most visible)."""
    from scflow.bop.results import PoseEstimate

    out = []
    for t in targets:
        gts = split.gt(t.scene_id, t.im_id)
        info = split.gt_info(t.scene_id, t.im_id)
        ids = [g for g, x in enumerate(gts) if x.obj_id == t.obj_id]
        ids = sorted(ids, key=lambda g: float(info[g].get("visib_fract", 1.0)), reverse=True)[: t.inst_count]
        for g in ids:
            out.append(
                PoseEstimate(
                    t.scene_id,
                    t.im_id,
                    t.obj_id,
                    1.0,
                    np.asarray(gts[g].R, np.float64),
                    np.asarray(gts[g].t, np.float64).reshape(3),
                    -1.0,
                )
            )
    return out


def noisy(base: list, scale: float, seed: int) -> list:
    """base poses + the paper's noise times `scale`: Euler angles N(0, 15 s deg), x,y N(0, 15 s mm), z
    N(0, 50 s mm), untruncated. The same seed at every scale: the same draws, scaled."""
    from scflow.geometry import make_pose, perturb_pose

    if not base:
        return []
    T = make_pose(torch.tensor(np.stack([e.R for e in base])), torch.tensor(np.stack([e.t for e in base])))
    g = torch.Generator().manual_seed(int(seed))
    Tn = perturb_pose(
        T.double(),
        PAPER_NOISE["rot_deg"] * scale,
        PAPER_NOISE["xy_mm"] * scale,
        PAPER_NOISE["z_mm"] * scale,
        max_angle_deg=360.0,
        max_t=float("inf"),
        generator=g,
    ).numpy()
    return [dataclasses.replace(e, R=Tn[i, :3, :3].copy(), t=Tn[i, :3, 3].copy()) for i, e in enumerate(base)]

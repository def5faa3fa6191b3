"""BOP19 localisation scoring: targets, valid GTs, top-k estimates, greedy matching, recalls and AR.

Each rule follows the BOP toolkit (docs/bop.md gives the file each comes from):
- targets from test_targets_bop19.json: (scene, image, object, inst_count); a later duplicate of the
  same (scene, image, object) replaces an earlier one (the toolkit builds a dict);
- valid GTs of an image: the `inst_count` most visible instances of each target object (stable sort by
  visib_fract, descending), `eval_calc_scores.py` with visib_gt_min = -1;
- evaluated estimates: the top-`inst_count` by score (stable, descending) per object per image;
- matching (`pose_matching.match_poses`): estimates in descending score each take the not-yet-matched
  valid GT of the same object with the lowest error, if every error element is < its threshold (strict);
- recall (`score.calc_localization_scores`): matched valid GTs / valid GTs, over all images;
- AR_err = mean of the recalls over the thresholds (x taus for VSD); AR = mean(AR_VSD, AR_MSSD, AR_MSPD).

Pure numpy; no I/O. Errors arrive already normalised (divided by the diameter for ad/mssd, times
640 / image width for mspd), as `eval_calc_scores.py` does before thresholding.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable, Mapping, Sequence

import numpy as np

# Thresholds exactly as eval_bop19_pose.py builds them (np.arange values used as they come).
VSD_TAUS: list[float] = [float(x) for x in np.arange(0.05, 0.51, 0.05)]
VSD_THRESHOLDS: list[float] = [float(x) for x in np.arange(0.05, 0.51, 0.05)]
MSSD_THRESHOLDS: list[float] = [float(x) for x in np.arange(0.05, 0.51, 0.05)]
MSPD_THRESHOLDS: list[float] = [float(x) for x in np.arange(5, 51, 5)]
VSD_DELTA_MM = 15.0  # 5 mm for ITODD
ADD_THRESHOLDS: dict[str, float] = {"0.05d": 0.05, "0.1d": 0.1, "0.2d": 0.2, "0.5d": 0.5}
MAX_SYM_DISC_STEP = 0.01


@dataclass
class TargetGroup:
    """One (scene, image, object) target with the errors of its evaluated estimates.

    gt_ids (G,): indices in the image's scene_gt list of the GT instances of this object (ascending);
    gt_valid (G,) bool; est_ids (E,): indices of the evaluated estimates in the caller's list, in
    descending score; scores (E,); errors: name -> (E, G, k) float64 normalised errors (k elements)."""

    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int
    gt_ids: list[int]
    gt_valid: np.ndarray
    est_ids: list[int] = field(default_factory=list)
    scores: np.ndarray = field(default_factory=lambda: np.zeros(0))
    errors: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def n_valid(self) -> int:
        return int(np.count_nonzero(self.gt_valid))


def organize_targets(targets: Iterable) -> dict[tuple[int, int], dict[int, int]]:
    """Targets (objects with scene_id, im_id, obj_id, inst_count, or dicts) -> {(scene, im): {obj: inst_count}}
    in first-appearance order; a repeated (scene, im, obj) keeps the last inst_count, as the toolkit."""
    out: dict[tuple[int, int], dict[int, int]] = {}
    for t in targets:
        get = t.get if isinstance(t, Mapping) else lambda k, _t=t: getattr(_t, k)
        out.setdefault((int(get("scene_id")), int(get("im_id"))), {})[int(get("obj_id"))] = int(get("inst_count"))
    return out


def valid_gt_mask(
    gt_obj_ids: Sequence[int], visib_fracts: Sequence[float] | None, inst_counts: Mapping[int, int]
) -> list[bool]:
    """Valid GTs of one image: the `inst_counts[obj]` most visible instances of each target object.

    Stable descending sort by visib_fract (ties keep gt_id order). `visib_fracts` may be None only when
    every inst_count covers all instances of its object (no choice to make)."""
    n = len(gt_obj_ids)
    if visib_fracts is None:
        counts = {o: sum(1 for g in gt_obj_ids if g == o) for o in inst_counts}
        if any(inst_counts[o] < counts[o] for o in inst_counts):
            raise ValueError("visib_fract is needed to choose the valid GT instances")
        visib_fracts = [1.0] * n
    order = sorted(range(n), key=lambda g: visib_fracts[g], reverse=True)
    to_add = dict(inst_counts)
    valid = [False] * n
    for g in order:
        o = gt_obj_ids[g]
        if o in to_add and to_add[o] > 0:
            valid[g] = True
            to_add[o] -= 1
    return valid


def top_estimates(scores: Sequence[float], n_top: int) -> list[int]:
    """Indices of the `n_top` highest scores, descending, ties in input order (Python's stable sort)."""
    order = sorted(range(len(scores)), key=lambda i: scores[i], reverse=True)
    return order[: max(0, int(n_top))]


def match_group(errors: np.ndarray, thresholds: Sequence[float], gt_valid: Sequence[bool]) -> np.ndarray:
    """Greedy matching of one image/object (`pose_matching.match_poses`).

    errors (E, G, k) with estimates already in descending score; thresholds (k,); gt_valid (G,).
    Returns (G,) int: the local estimate index matched to each GT, -1 if none."""
    E, G = errors.shape[0], errors.shape[1]
    matched = np.full(G, -1, dtype=np.int64)
    ths = [float(t) for t in thresholds]
    k = len(ths)
    err = errors.tolist()
    for e in range(E):
        best_gt = -1
        best = ths
        row = err[e]
        for g in range(G):
            if not gt_valid[g] or matched[g] >= 0:
                continue
            cur = row[g]
            if all(cur[i] < best[i] for i in range(k)):
                best_gt = g
                best = cur
        if best_gt >= 0:
            matched[best_gt] = e
    return matched


@dataclass
class Score:
    """Matched valid GTs (`tp`) and valid GTs (`n`) overall and per object, for one error setting."""

    tp: int
    n: int
    obj_tp: dict[int, int]
    obj_n: dict[int, int]

    @property
    def recall(self) -> float:
        return 0.0 if self.n == 0 else self.tp / float(self.n)

    def obj_recall(self, obj_id: int) -> float:
        n = self.obj_n.get(obj_id, 0)
        return 0.0 if n == 0 else self.obj_tp.get(obj_id, 0) / float(n)


def score(groups: Sequence[TargetGroup], key: str, thresholds: Sequence[float], elems: slice | None = None) -> Score:
    """Greedy-match every group on error `key` (its elements `elems`) with `thresholds` and count."""
    tp = n = 0
    obj_tp: dict[int, int] = {}
    obj_n: dict[int, int] = {}
    for g in groups:
        nv = g.n_valid
        n += nv
        obj_n[g.obj_id] = obj_n.get(g.obj_id, 0) + nv
        obj_tp.setdefault(g.obj_id, 0)
        if not g.est_ids or nv == 0:
            continue
        err = g.errors[key]
        if elems is not None:
            err = err[:, :, elems]
        m = match_group(err, thresholds, g.gt_valid)
        hits = int(np.count_nonzero((m >= 0) & g.gt_valid))
        tp += hits
        obj_tp[g.obj_id] += hits
    return Score(tp, n, obj_tp, obj_n)


def matched_estimates(group: TargetGroup, key: str, thresholds: Sequence[float]) -> np.ndarray:
    """(G,) local estimate index matched to each GT of `group` (or -1) for one error setting."""
    if not group.est_ids:
        return np.full(len(group.gt_ids), -1, dtype=np.int64)
    return match_group(group.errors[key], thresholds, group.gt_valid)


def pair_targets(group: TargetGroup, key: str, threshold: float, rank: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One estimate per target for the per-target error rows (ERRORS.csv, re/te medians, AUC).

    The BOP matching is per error function and threshold, so the rows need a single pairing of their own:
    1. the BOP greedy matching (`match_group`) on error `key` at `threshold` (scflow: ADD(-S) at 0.1 d):
       a target it matches takes the estimate it assigns;
    2. the estimates that matching left unused, in descending score, each take the not-yet-paired valid
       GT with the lowest `rank` error (E, G) (scflow: raw ADD(-S) in mm, no threshold, no pre-check;
       ties: lowest gt index), the toolkit's greedy rule with an infinite threshold.
    Each estimate goes to at most one target and only to a GT of its own object and image; a valid GT
    left when the estimates run out gets -1 (unmatched); an invalid GT always gets -1.
    Returns (pair (G,) local estimate index or -1, hit (G,) bool: paired in step 1)."""
    G = len(group.gt_ids)
    m = matched_estimates(group, key, [threshold])
    pair = m.copy()
    used = {int(e) for e in m if e >= 0}
    rank = np.nan_to_num(np.asarray(rank, dtype=np.float64), nan=np.inf)
    for e in range(len(group.est_ids)):
        if e in used:
            continue
        free = [g for g in range(G) if group.gt_valid[g] and pair[g] < 0]
        if not free:
            break
        g = min(free, key=lambda j: (rank[e, j], j))
        pair[g] = e
    return pair, m >= 0


@dataclass
class AverageRecalls:
    """BOP19 average recalls, overall (over all targets) and per object (mean of the per-object recalls).
    ar_vsd is None when VSD was not computed; `ar` is then None too."""

    ar_vsd: float | None
    ar_mssd: float
    ar_mspd: float
    obj_ar_vsd: dict[int, float] | None
    obj_ar_mssd: dict[int, float]
    obj_ar_mspd: dict[int, float]

    @property
    def ar(self) -> float | None:
        if self.ar_vsd is None:
            return None
        return float(np.mean([self.ar_vsd, self.ar_mssd, self.ar_mspd]))

    def obj_ar(self, obj_id: int) -> float | None:
        if self.obj_ar_vsd is None:
            return None
        return float(np.mean([self.obj_ar_vsd[obj_id], self.obj_ar_mssd[obj_id], self.obj_ar_mspd[obj_id]]))


def _average(scores: list[Score], obj_ids: list[int]) -> tuple[float, dict[int, float]]:
    overall = float(np.mean([s.recall for s in scores]))
    per_obj = {o: float(np.mean([s.obj_recall(o) for s in scores])) for o in obj_ids}
    return overall, per_obj


def average_recalls(groups: Sequence[TargetGroup], with_vsd: bool = True) -> AverageRecalls:
    """AR_MSSD, AR_MSPD (10 thresholds each) and AR_VSD (10 taus x 10 thresholds, taus outer) as
    eval_bop19_pose.py. Groups must carry errors 'mssd', 'mspd' (k=1) and, with_vsd, 'vsd' (k=10)."""
    obj_ids = sorted({g.obj_id for g in groups})
    mssd, obj_mssd = _average([score(groups, "mssd", [th]) for th in MSSD_THRESHOLDS], obj_ids)
    mspd, obj_mspd = _average([score(groups, "mspd", [th]) for th in MSPD_THRESHOLDS], obj_ids)
    vsd = obj_vsd = None
    if with_vsd:
        scores = [score(groups, "vsd", [th], slice(i, i + 1)) for i in range(len(VSD_TAUS)) for th in VSD_THRESHOLDS]
        vsd, obj_vsd = _average(scores, obj_ids)
    return AverageRecalls(vsd, mssd, mspd, obj_vsd, obj_mssd, obj_mspd)

"""Pose error functions with the BOP toolkit's definitions (`bop_toolkit_lib/pose_error.py`), in numpy.

Units: mm, degrees, pixels. Poses map model -> camera: x_c = R x_m + t. `pts` are the model VERTICES
(N,3) float64 (no surface sampling, as the toolkit). All functions take one estimate and one GT pose;
the symmetry-aware errors are vectorised over the symmetry set (one GEMM per chunk of symmetries), which
makes MSSD/MSPD with 315 discretised continuous symmetries a few ms on 1,000 vertices.

Symmetry sets come from `scflow.bop.models.symmetry_transformations` (list of {"R" (3,3), "t" (3,1)});
`stack_symmetries` turns them into arrays once per object.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

# (symmetries x vertices) per block: keeps the (3, s, N) float64 work arrays in cache.
_CHUNK_VALUES = 65_536


@dataclass
class SymmetrySet:
    """Stacked symmetry transforms: R (S,3,3) float64, t (S,3) float64 mm. Index 0 is the identity when
    built from the toolkit's list (the identity is always first there)."""

    R: np.ndarray
    t: np.ndarray

    def __len__(self) -> int:
        return int(self.R.shape[0])


def stack_symmetries(syms: Sequence[dict] | SymmetrySet | None) -> SymmetrySet:
    """List of {"R" (3,3), "t" (3,1)} (toolkit format) -> SymmetrySet; None -> identity only."""
    if isinstance(syms, SymmetrySet):
        return syms
    if not syms:
        return SymmetrySet(np.eye(3)[None], np.zeros((1, 3)))
    R = np.stack([np.asarray(s["R"], np.float64).reshape(3, 3) for s in syms])
    t = np.stack([np.asarray(s["t"], np.float64).reshape(3) for s in syms])
    return SymmetrySet(R, t)


def _f64(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


def transform_points(pts: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """pts (N,3), R (3,3), t (3,) or (3,1) -> (N,3) = (R pts^T + t)^T, as `misc.transform_pts_Rt`."""
    return (_f64(R).dot(_f64(pts).T) + _f64(t).reshape(3, 1)).T


def project_points(pts: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """pts (N,3) -> (N,2) pixels, as `misc.project_pts` (P = K [R|t], divide by the third row)."""
    P = _f64(K).dot(np.hstack((_f64(R), _f64(t).reshape(3, 1))))
    pts = _f64(pts)
    ph = P.dot(np.hstack((pts, np.ones((pts.shape[0], 1)))).T)
    ph /= ph[2, :]
    return ph[:2, :].T


# ---------------------------------------------------------------------------------------------- simple errors
def re(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Rotation error in degrees: arccos((tr(R_est R_gt^-1) - 1) / 2), cosine clamped to [-1, 1]."""
    c = float(0.5 * (np.trace(_f64(R_est).dot(np.linalg.inv(_f64(R_gt)))) - 1.0))
    c = min(1.0, max(-1.0, c))
    return 180.0 * math.acos(c) / np.pi


def te(t_est: np.ndarray, t_gt: np.ndarray) -> float:
    """Translation error in mm: ||t_gt - t_est||."""
    return float(np.linalg.norm(_f64(t_gt).reshape(3) - _f64(t_est).reshape(3)))


def add(R_est, t_est, R_gt, t_gt, pts) -> float:
    """ADD (mm): mean over vertices of ||(R_e x + t_e) - (R_g x + t_g)||."""
    d = transform_points(pts, R_est, t_est) - transform_points(pts, R_gt, t_gt)
    return float(np.linalg.norm(d, axis=1).mean())


def adi(R_est, t_est, R_gt, t_gt, pts) -> float:
    """ADD-S / ADI (mm): mean over GT-pose vertices of the distance to the nearest ESTIMATED-pose vertex
    (KD-tree built on the estimated-pose vertices, as `pose_error.adi`)."""
    from scipy.spatial import cKDTree

    pe = transform_points(pts, R_est, t_est)
    pg = transform_points(pts, R_gt, t_gt)
    dists, _ = cKDTree(pe).query(pg, k=1)
    return float(dists.mean())


adds = adi


def add_s(R_est, t_est, R_gt, t_gt, pts, symmetric: bool) -> float:
    """ADD(-S) (the toolkit's error type `ad`): ADI for symmetric objects, ADD otherwise."""
    return adi(R_est, t_est, R_gt, t_gt, pts) if symmetric else add(R_est, t_est, R_gt, t_gt, pts)


def proj(R_est, t_est, R_gt, t_gt, K, pts) -> float:
    """2D projection error (px): mean over vertices of the distance between the two projections."""
    d = project_points(pts, K, R_est, t_est) - project_points(pts, K, R_gt, t_gt)
    return float(np.linalg.norm(d, axis=1).mean())


# ----------------------------------------------------------------------------------- symmetry-aware errors
def _sym_gt_matrices(R_gt, t_gt, syms: SymmetrySet) -> np.ndarray:
    """(S,3,4): [R_gt R_s | R_gt t_s + t_gt] for every symmetry s (the GT pose composed with s)."""
    R_gt = _f64(R_gt)
    Rs = np.matmul(R_gt[None], syms.R)
    ts = syms.t @ R_gt.T + _f64(t_gt).reshape(1, 3)
    return np.concatenate([Rs, ts[:, :, None]], axis=2)


def probe_indices(pts: np.ndarray, k: int = 64) -> np.ndarray:
    """(k,) indices of a farthest-point sample of `pts` (N,3), starting at the vertex farthest from the
    centroid. Used to bound the per-symmetry maxima from below (see `_min_of_max`)."""
    pts = _f64(pts)
    n = pts.shape[0]
    if n <= k:
        return np.arange(n)
    idx = [int(np.argmax(((pts - pts.mean(0)) ** 2).sum(1)))]
    d = ((pts - pts[idx[0]]) ** 2).sum(1)
    for _ in range(k - 1):
        i = int(np.argmax(d))
        idx.append(i)
        d = np.minimum(d, ((pts - pts[i]) ** 2).sum(1))
    return np.array(sorted(set(idx)))


def _min_of_max(sq, S: int, N: int, probe: np.ndarray | None) -> float:
    """min over symmetries s of max over vertices n of sq(s_idx, n_idx) -> (s, n) squared distances.

    Exact branch and bound: the max over a vertex subset (`probe`) is a lower bound L_s of the full max
    M_s; symmetries are visited by increasing L_s and the full max is computed only while L_s < best,
    since any other s has M_s >= L_s >= best. Falls back to all symmetries in cache-sized chunks."""
    every = slice(None)
    step = max(1, _CHUNK_VALUES // max(1, N))
    if probe is None or S <= 8 or probe.size >= N:
        return min(float(sq(slice(a, min(S, a + step)), every).max(axis=1).min()) for a in range(0, S, step))
    lower = np.concatenate([sq(slice(a, min(S, a + step)), probe).max(axis=1) for a in range(0, S, step)])
    order = np.argsort(lower, kind="stable")
    best = math.inf
    i = 0
    batch = 8
    while i < S and lower[order[i]] < best:
        cand = order[i : i + batch]
        cand = np.sort(cand[lower[cand] < best])
        best = min(best, float(sq(cand, every).max(axis=1).min()))
        i += batch
    return best


def _mssd_sq(R_est, t_est, R_gt, t_gt, pts, syms: SymmetrySet):
    """Closure sq(s_idx, n_idx) -> (s, n) squared 3D distances for MSSD. The difference of the two rigid
    maps is affine, D_s = [R_e|t_e] - [R_g R_s | R_g t_s + t_g], so one (3s,4) @ (4,n) product gives all
    residual vectors of a block of symmetries."""
    pts = _f64(pts)
    Xh = np.vstack((pts.T, np.ones((1, pts.shape[0]))))
    D = np.hstack((_f64(R_est), _f64(t_est).reshape(3, 1)))[None] - _sym_gt_matrices(R_gt, t_gt, syms)

    def sq(si, ni):
        Ds = D[si]
        X = Xh[:, ni]
        s = Ds.shape[0]
        V = (Ds.transpose(1, 0, 2).reshape(3 * s, 4) @ X).reshape(3, s, X.shape[1])
        d2 = V[0] * V[0]
        d2 += V[1] * V[1]
        d2 += V[2] * V[2]
        return d2

    return sq


def mssd(R_est, t_est, R_gt, t_gt, pts, syms, probe: np.ndarray | None = None) -> float:
    """MSSD (mm): min over symmetries S of max over vertices of ||(R_e x + t_e) - (R_g R_S x + R_g t_S + t_g)||.

    `probe` (indices from `probe_indices`) enables the exact branch and bound over symmetries. sqrt is
    applied after the min/max (monotonic, so identical to taking them over norms)."""
    syms = stack_symmetries(syms)
    n = _f64(pts).shape[0]
    return math.sqrt(_min_of_max(_mssd_sq(R_est, t_est, R_gt, t_gt, pts, syms), len(syms), n, probe))


def mspd(R_est, t_est, R_gt, t_gt, K, pts, syms, probe: np.ndarray | None = None) -> float:
    """MSPD (px): min over symmetries of max over vertices of the 2D distance between the projections of
    the estimated pose and of the symmetry-composed GT pose (as `pose_error.mspd`)."""
    syms = stack_symmetries(syms)
    pts = _f64(pts)
    K = _f64(K)
    N = pts.shape[0]
    Xh = np.vstack((pts.T, np.ones((1, N))))
    pe = project_points(pts, K, R_est, t_est)  # (N,2)
    ue, ve = pe[:, 0], pe[:, 1]
    G = np.matmul(K[None], _sym_gt_matrices(R_gt, t_gt, syms))  # (S,3,4) = K [R|t]

    def sq(si, ni):
        Gs = G[si]
        X = Xh[:, ni]
        s = Gs.shape[0]
        P = (Gs.transpose(1, 0, 2).reshape(3 * s, 4) @ X).reshape(3, s, X.shape[1])
        du = P[0] / P[2]
        du -= ue[ni]
        dv = P[1] / P[2]
        dv -= ve[ni]
        du *= du
        dv *= dv
        du += dv
        return du

    return math.sqrt(_min_of_max(sq, len(syms), N, probe))


# ------------------------------------------------------------------------------------------------- pre-checks
def spheres_overlap(t_est, t_gt, diameter: float) -> bool:
    """Bounding spheres (radius d/2) overlap: ||t_e - t_g|| < d. The toolkit sets AD/ADD/ADI/MSSD to inf
    otherwise (eval_calc_errors.py)."""
    return bool(np.linalg.norm(_f64(t_est).reshape(3) - _f64(t_gt).reshape(3)) < diameter)


def overlapping_sphere_projections(radius: float, p1, p2) -> bool:
    """`misc.overlapping_sphere_projections`: approximate overlap of the image projections of two spheres
    of `radius` centred at p1, p2 (3,). False when a centre has z == 0. VSD is [1.0]*len(taus) otherwise."""
    p1 = _f64(p1).reshape(3)
    p2 = _f64(p2).reshape(3)
    if p1[2] == 0 or p2[2] == 0:
        return False
    proj_dist = np.linalg.norm((p1 / p1[2])[:2] - (p2 / p2[2])[:2])
    return bool(proj_dist < radius * (1.0 / p1[2] + 1.0 / p2[2]))


# -------------------------------------------------------------------------------------------------------- VSD
def depth_to_dist(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H,W) depth mm -> (H,W) float64 distance from the camera centre, as `misc.depth_im_to_dist_im_fast`
    (pixel centres at integer coordinates; 0 stays 0)."""
    H, W = depth.shape
    K = _f64(K)
    xs, ys = np.meshgrid(np.arange(W), np.arange(H))
    pre_x = (xs - K[0, 2]) / np.float64(K[0, 0])
    pre_y = (ys - K[1, 2]) / np.float64(K[1, 1])
    return np.sqrt(np.multiply(pre_x, depth) ** 2 + np.multiply(pre_y, depth) ** 2 + depth.astype(np.float64) ** 2)


def visib_mask(d_test: np.ndarray, d_model: np.ndarray, delta: float) -> np.ndarray:
    """BOP19 visibility (`visibility._estimate_visib_mask`, mode bop19), float32 difference:
    (d_model - d_test <= delta or d_test == 0) and d_model > 0."""
    d_diff = d_model.astype(np.float32) - d_test.astype(np.float32)
    return np.logical_and(np.logical_or(d_diff <= delta, d_test == 0), d_model > 0)


def vsd_from_dist(
    dist_test,
    dist_est,
    dist_gt,
    delta: float,
    taus: Sequence[float],
    diameter: float,
    normalized_by_diameter: bool = True,
    cost_type: str = "step",
) -> list[float]:
    """VSD (one value per tau) from distance images (H,W), exactly `pose_error.vsd` after rendering."""
    visib_gt = visib_mask(dist_test, dist_gt, delta)
    visib_est = np.logical_or(visib_mask(dist_test, dist_est, delta), np.logical_and(visib_gt, dist_est > 0))
    inter = np.logical_and(visib_gt, visib_est)
    union = np.logical_or(visib_gt, visib_est)
    union_count = union.sum()
    comp_count = union_count - inter.sum()
    dists = np.abs(dist_gt[inter] - dist_est[inter])
    if normalized_by_diameter:
        dists /= diameter
    if union_count == 0:
        return [1.0] * len(taus)
    out = []
    for tau in taus:
        if cost_type == "step":
            costs = dists >= tau
        elif cost_type == "tlinear":
            costs = dists / tau
            costs[costs > 1.0] = 1.0
        else:
            raise ValueError(f"unknown VSD cost type {cost_type!r}")
        out.append(float((np.sum(costs) + comp_count) / float(union_count)))
    return out


def vsd(
    depth_test,
    depth_est,
    depth_gt,
    K,
    delta: float,
    taus: Sequence[float],
    diameter: float,
    normalized_by_diameter: bool = True,
    cost_type: str = "step",
) -> list[float]:
    """VSD from depth images (H,W) mm: the test depth and the depths rendered at the estimated and GT
    poses (full image, same K). Converts each to a distance image first, as the toolkit."""
    return vsd_from_dist(
        depth_to_dist(depth_test, K),
        depth_to_dist(depth_est, K),
        depth_to_dist(depth_gt, K),
        delta,
        taus,
        diameter,
        normalized_by_diameter,
        cost_type,
    )

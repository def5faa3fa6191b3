"""RANSAC-PnP from dense 2D-3D matches, as the baseline and the polish use it (`scflow.baseline`).

One instance at a time: (n,3) model points in mm matched to (n,2) full-image pixels, the full K (3,3), the
current pose as the extrinsic guess. cv2.solvePnPRansac (SOLVEPNP_ITERATIVE) on at most max_points of the
matches. Why the subsample is seeded from the matches themselves: with one random stream shared by all
instances, an instance's result depended on how many instances were refined before it (the same poses run
through `scflow.refine` and through `baseline.refine_estimates` differed by 0.01-0.03 ADD(-S)-0.1d); seeded
per instance, the same input gives the same pose on every path. OpenCV seeds its own RANSAC with a fixed
value per call. (`scflow.model.pnp` is the network's PnP pose path: EPnP from no guess, on its coarse flow.)
"""

from __future__ import annotations

import zlib

import cv2
import numpy as np


def ransac_pnp(
    p3: np.ndarray,
    p2: np.ndarray,
    K: np.ndarray,
    T: np.ndarray,
    reproj_px: float = 3.0,
    iters: int = 100,
    max_points: int = 2000,
    min_points: int = 20,
    draws: int = 1,
    refit_all: bool = False,
    seed: int = 0,
) -> tuple[np.ndarray | None, int]:
    """RANSAC-PnP started at T (4,4) on p3 (n,3) mm / p2 (n,2) px with K (3,3) -> (new pose (4,4) float64
    or None, inlier count). None for fewer than min_points matches or inliers, an OpenCV failure, a
    non-finite pose or one behind the camera.

    Above max_points, RANSAC runs on `draws` random subsamples (generator seeded from seed and the matches);
    with refit_all each draw's pose is refined (LM) on every match within reproj_px of it. The draw with
    most inliers is kept."""
    n = len(p3)
    if n < min_points:
        return None, 0
    K = np.asarray(K, np.float64)
    rvec0, _ = cv2.Rodrigues(np.ascontiguousarray(T[:3, :3], dtype=np.float64))
    tvec0 = np.ascontiguousarray(T[:3, 3], dtype=np.float64).reshape(3, 1)
    sub = n > max_points
    key = zlib.crc32(np.ascontiguousarray(p2, np.float64).tobytes()) if sub else 0
    best = None
    for d in range(max(1, draws) if sub else 1):
        s3, s2 = p3, p2
        if sub:
            sel = np.random.default_rng([seed, key, d]).choice(n, max_points, replace=False)
            s3, s2 = p3[sel], p2[sel]
        sol = _ransac(s3, s2, K, rvec0, tvec0, reproj_px, iters)
        if sol is not None and refit_all:
            sol = _refit(p3, p2, K, sol[0], sol[1], reproj_px, min_points)
        if sol is not None and (best is None or sol[2] > best[2]):
            best = sol
    if best is None:
        return None, 0
    rvec, tvec, n_in = best
    if n_in < min_points:
        return None, n_in
    R, _ = cv2.Rodrigues(rvec)
    t = tvec.reshape(3)
    if not (np.isfinite(R).all() and np.isfinite(t).all()) or t[2] <= 0:
        return None, n_in
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R, t
    return out, n_in


def _ransac(p3, p2, K, rvec0, tvec0, reproj_px: float, iters: int):
    """One OpenCV RANSAC-PnP from (rvec0, tvec0) -> (rvec, tvec, inliers) or None."""
    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            np.ascontiguousarray(p3),
            np.ascontiguousarray(p2),
            K,
            None,
            rvec0.copy(),
            tvec0.copy(),
            useExtrinsicGuess=True,
            iterationsCount=iters,
            reprojectionError=reproj_px,
            confidence=0.99,
            flags=cv2.SOLVEPNP_ITERATIVE,
        )
    except cv2.error:
        return None
    if not ok:
        return None
    return rvec, tvec, 0 if inl is None else len(inl)


def _refit(p3, p2, K, rvec, tvec, reproj_px: float, min_points: int):
    """LM refinement of (rvec, tvec) on every match within reproj_px of it -> (rvec, tvec, that inlier
    count), unchanged where too few are inliers; None where OpenCV fails or the pose is not finite."""
    if not (np.isfinite(rvec).all() and np.isfinite(tvec).all()):
        return None
    P = np.ascontiguousarray(p3, np.float64)
    proj, _ = cv2.projectPoints(P, rvec, tvec, K, None)
    inl = np.linalg.norm(proj.reshape(-1, 2) - p2, axis=1) < reproj_px
    if inl.sum() < max(min_points, 6):
        return rvec, tvec, int(inl.sum())
    try:
        rvec, tvec = cv2.solvePnPRefineLM(
            P[inl], np.ascontiguousarray(p2[inl], np.float64), K, None, rvec.copy(), tvec.copy()
        )
    except cv2.error:
        return None
    return rvec, tvec, int(inl.sum())

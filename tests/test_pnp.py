"""scflow.pnp.ransac_pnp against a known pose: synthetic matches with pixel noise and outliers."""

import cv2
import numpy as np

from scflow.pnp import ransac_pnp

K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])


def _case(seed: int, n: int = 6000, noise_px: float = 1.0, outliers: float = 0.3):
    """n points in an 80 mm cube at 500 mm, projected with K, 1 px Gaussian noise, 30% of them moved by up to
    30 px; the start pose 1.7 deg / 5 mm off -> (p3, p2, start (4,4), R, t)."""
    r = np.random.default_rng(seed)
    P = r.uniform(-40, 40, (n, 3))
    R, _ = cv2.Rodrigues(r.normal(0, 0.5, 3))
    t = np.array([10.0, -5.0, 500.0])
    uv = (P @ R.T + t) @ K.T
    uv = uv[:, :2] / uv[:, 2:] + r.normal(0, noise_px, (n, 2))
    bad = r.random(n) < outliers
    uv[bad] += r.uniform(-30, 30, (int(bad.sum()), 2))
    T0 = np.eye(4)
    T0[:3, :3] = cv2.Rodrigues(cv2.Rodrigues(R)[0] + r.normal(0, 0.03, (3, 1)))[0]
    T0[:3, 3] = t + r.normal(0, 5, 3)
    return P, uv, T0, R, t


def _errors(T, R, t) -> tuple[float, float]:
    cos = np.clip((np.trace(T[:3, :3].T @ R) - 1) / 2, -1, 1)
    return float(np.linalg.norm(T[:3, 3] - t)), float(np.degrees(np.arccos(cos)))


def test_recovers_the_pose_and_refit_on_all_matches_is_more_precise():
    # RANSAC on a 2000-match subsample: measured 0.09-0.74 mm, 0.03-0.32 deg over these 10 cases; LM on all
    # ~4200 inliers: 0.01-0.33 mm, 0.016-0.077 deg (about 1/sqrt(2) of the matches' noise, and no subsample).
    plain, refit = [], []
    for s in range(10):
        P, uv, T0, R, t = _case(s)
        Ta, na = ransac_pnp(P, uv, K, T0)
        Tb, nb = ransac_pnp(P, uv, K, T0, refit_all=True)
        assert 1100 < na < 1500  # of the 2000 drawn, ~70% are inliers
        assert 4000 < nb < 4400  # of all 6000
        plain.append(_errors(Ta, R, t))
        refit.append(_errors(Tb, R, t))
    plain, refit = np.array(plain), np.array(refit)
    assert plain[:, 0].max() < 1.5 and plain[:, 1].max() < 0.5
    assert refit[:, 0].max() < 0.6 and refit[:, 1].max() < 0.12
    assert np.median(refit[:, 1]) < 0.5 * np.median(plain[:, 1])


def test_an_instance_pose_depends_on_its_own_matches_only():
    # The subsample is seeded from the matches: refining another instance in between changes nothing.
    a, b = _case(0), _case(1)
    first, _ = ransac_pnp(a[0], a[1], K, a[2])
    ransac_pnp(b[0], b[1], K, b[2])
    again, _ = ransac_pnp(a[0], a[1], K, a[2])
    np.testing.assert_array_equal(first, again)
    other_seed, _ = ransac_pnp(a[0], a[1], K, a[2], seed=1)
    assert not np.array_equal(first, other_seed)  # the seed still reaches the draw


def test_too_few_matches_or_inliers_give_none():
    P, uv, T0, _, _ = _case(2, n=15)
    assert ransac_pnp(P, uv, K, T0) == (None, 0)  # below min_points (20)
    P, uv, T0, _, _ = _case(3, n=200, outliers=1.0)  # every match moved: no consistent pose
    T, n_in = ransac_pnp(P, uv, K, T0, reproj_px=0.5)
    assert T is None and n_in < 20

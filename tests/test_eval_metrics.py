"""First-principles checks of scflow.eval.metrics (pose errors) and scflow.eval.bop19 (matching, recalls)."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from scflow.bop.models import symmetry_transformations
from scflow.eval import bop19, metrics as M

K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])


def _cylinder(n=1000, r=30.0, h=80.0, seed=0):
    rng = np.random.default_rng(seed)
    a = rng.uniform(0, 2 * np.pi, n)
    return np.stack([r * np.cos(a), r * np.sin(a), rng.uniform(-h / 2, h / 2, n)], 1)


def _cloud(n=500, seed=1):
    return np.random.default_rng(seed).normal(size=(n, 3)) * np.array([40.0, 25.0, 15.0])


def _pose(seed):
    R = Rotation.random(random_state=seed).as_matrix()
    return R, np.array([10.0, -20.0, 700.0]) + np.random.default_rng(seed).normal(size=3) * 20


# ----------------------------------------------------------------------------------------- simple errors
def test_identity_gives_zero_everywhere():
    pts = _cloud()
    R, t = _pose(3)
    syms = M.stack_symmetries(
        symmetry_transformations(
            {"diameter": 100.0, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
        )
    )
    assert M.add(R, t, R, t, pts) == 0.0
    assert M.adi(R, t, R, t, pts) == 0.0
    assert M.mssd(R, t, R, t, pts, syms) == 0.0
    assert M.mspd(R, t, R, t, K, pts, syms) == pytest.approx(0.0, abs=1e-9)
    assert M.re(R, R) == pytest.approx(0.0, abs=1e-5)  # acos near 1 is ill-conditioned
    assert M.te(t, t) == 0.0
    assert M.proj(R, t, R, t, K, pts) == 0.0


def test_pure_10mm_shift():
    pts = _cloud()
    R, t = _pose(4)
    shift = np.array([6.0, 0.0, 8.0])  # |shift| = 10
    assert M.add(R, t + shift, R, t, pts) == pytest.approx(10.0, abs=1e-9)
    assert M.te(t + shift, t) == pytest.approx(10.0, abs=1e-12)
    assert M.mssd(R, t + shift, R, t, pts, None) == pytest.approx(10.0, abs=1e-9)
    assert M.re(R, R) == pytest.approx(0.0, abs=1e-5)
    assert 0.0 < M.adi(R, t + shift, R, t, pts) <= 10.0 + 1e-9


def test_rotation_error_closed_form():
    R = Rotation.random(random_state=5).as_matrix()
    for deg in (1.0, 30.0, 90.0, 179.0):
        dR = Rotation.from_rotvec(np.deg2rad(deg) * np.array([1.0, 2.0, -1.0]) / math.sqrt(6)).as_matrix()
        assert M.re(dR @ R, R) == pytest.approx(deg, abs=1e-6)


def test_adi_matches_brute_force_and_is_below_add():
    pts = _cloud(300)
    R, t = _pose(6)
    Re = Rotation.from_rotvec([0.1, -0.2, 0.05]).as_matrix() @ R
    te_ = t + np.array([3.0, -2.0, 5.0])
    pe, pg = pts @ Re.T + te_, pts @ R.T + t
    brute = np.sqrt(((pg[:, None] - pe[None]) ** 2).sum(-1)).min(1).mean()
    assert M.adi(Re, te_, R, t, pts) == pytest.approx(brute, rel=1e-12)
    assert M.adi(Re, te_, R, t, pts) < M.add(Re, te_, R, t, pts)
    assert M.add_s(Re, te_, R, t, pts, symmetric=True) == M.adi(Re, te_, R, t, pts)
    assert M.add_s(Re, te_, R, t, pts, symmetric=False) == M.add(Re, te_, R, t, pts)


def test_proj_of_lateral_shift_at_constant_depth():
    # Points on the plane z = 0 (model) facing the camera: a lateral shift dx at depth Z moves every
    # projection by fx * dx / Z exactly.
    pts = np.c_[np.random.default_rng(0).uniform(-30, 30, (200, 2)), np.zeros(200)]
    R, t = np.eye(3), np.array([0.0, 0.0, 600.0])
    assert M.proj(R, t + [5.0, 0, 0], R, t, K, pts) == pytest.approx(K[0, 0] * 5.0 / 600.0, rel=1e-12)


# ----------------------------------------------------------------------------------- symmetry-aware errors
def _naive_mssd(Re, te_, Rg, tg, pts, syms):  # the toolkit's loop, written out
    pe = pts @ Re.T + te_
    return min(np.linalg.norm(pe - (pts @ (Rg @ s["R"]).T + (Rg @ s["t"]).ravel() + tg), axis=1).max() for s in syms)


def _naive_mspd(Re, te_, Rg, tg, pts, syms):
    def prj(R, t):
        p = (pts @ R.T + t) @ K.T
        return p[:, :2] / p[:, 2:]

    pe = prj(Re, te_)
    return min(np.linalg.norm(pe - prj(Rg @ s["R"], (Rg @ s["t"]).ravel() + tg), axis=1).max() for s in syms)


def test_mssd_mspd_equal_the_toolkit_loop_with_discrete_and_continuous_symmetries():
    pts = _cylinder(400)
    flip = np.eye(4)
    flip[:3, :3] = Rotation.from_rotvec([np.pi, 0, 0]).as_matrix()
    flip[2, 3] = 4.0
    info = {
        "diameter": 100.0,
        "symmetries_discrete": [flip.ravel().tolist()],
        "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [1.0, 2.0, 0]}],
    }
    syms = symmetry_transformations(info)
    assert len(syms) == 2 * 315
    S = M.stack_symmetries(syms)
    for seed in range(3):
        Rg, tg = _pose(seed)
        Re = Rotation.from_rotvec(np.random.default_rng(seed).normal(size=3) * 0.3).as_matrix() @ Rg
        te_ = tg + np.random.default_rng(seed + 9).normal(size=3) * 5
        assert M.mssd(Re, te_, Rg, tg, pts, S) == pytest.approx(_naive_mssd(Re, te_, Rg, tg, pts, syms), rel=1e-12)
        assert M.mspd(Re, te_, Rg, tg, K, pts, S) == pytest.approx(_naive_mspd(Re, te_, Rg, tg, pts, syms), rel=1e-10)


def test_rotation_about_continuous_symmetry_axis():
    pts = _cylinder(1000, r=30.0)
    info = {"diameter": 100.0, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    S = M.stack_symmetries(symmetry_transformations(info))
    Rg, tg = _pose(7)
    step = 2 * np.pi / 315
    for angle, expect_zero in ((17 * step, True), (0.7, False)):
        Re = Rg @ Rotation.from_rotvec([0, 0, angle]).as_matrix()  # spin about the model's z axis
        assert M.add(Re, tg, Rg, tg, pts) > 5.0
        e = M.mssd(Re, tg, Rg, tg, pts, S)
        # At most half a discretisation step of arc: 2 r sin(step / 4).
        assert e <= 2 * 30.0 * math.sin(step / 4) + 1e-9
        if expect_zero:
            assert e < 1e-9
        assert M.mspd(Re, tg, Rg, tg, K, pts, S) < 1.0
    # Without the symmetry the same spin is a large error.
    assert M.mssd(Re, tg, Rg, tg, pts, None) > 10.0


def test_mssd_chunking_gives_the_same_result(monkeypatch):
    pts = _cylinder(300)
    S = M.stack_symmetries(
        symmetry_transformations({"diameter": 1, "symmetries_continuous": [{"axis": [0, 1, 0], "offset": [0, 0, 0]}]})
    )
    Rg, tg = _pose(2)
    Re, te_ = Rotation.from_rotvec([0.2, 0.1, 0]).as_matrix() @ Rg, tg + 3
    full = M.mssd(Re, te_, Rg, tg, pts, S), M.mspd(Re, te_, Rg, tg, K, pts, S)
    monkeypatch.setattr(M, "_CHUNK_VALUES", 1000)
    assert (M.mssd(Re, te_, Rg, tg, pts, S), M.mspd(Re, te_, Rg, tg, K, pts, S)) == full


def test_branch_and_bound_over_symmetries_is_exact():
    # The probe-bounded search must return the same minimum as the exhaustive one, for poses whose best
    # symmetry is anywhere in the set (spins about the axis) and for generic errors.
    pts = _cylinder(800, r=25.0, h=60.0, seed=3)
    info = {"diameter": 1, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    flip = np.eye(4)
    flip[:3, :3] = Rotation.from_rotvec([np.pi, 0, 0]).as_matrix()
    info2 = dict(info, symmetries_discrete=[flip.ravel().tolist()])
    probe = M.probe_indices(pts)
    assert 32 <= probe.size <= 64 and len(set(probe.tolist())) == probe.size
    rng = np.random.default_rng(0)
    for inf in (info, info2):
        S = M.stack_symmetries(symmetry_transformations(inf))
        for seed in range(6):
            Rg, tg = _pose(seed)
            Re = Rg @ Rotation.from_rotvec([0, 0, rng.uniform(0, 2 * np.pi)]).as_matrix()
            Re = Rotation.from_rotvec(rng.normal(size=3) * 0.05 * seed).as_matrix() @ Re
            te_ = tg + rng.normal(size=3) * seed
            assert M.mssd(Re, te_, Rg, tg, pts, S, probe) == M.mssd(Re, te_, Rg, tg, pts, S)
            assert M.mspd(Re, te_, Rg, tg, K, pts, S, probe) == M.mspd(Re, te_, Rg, tg, K, pts, S)


# -------------------------------------------------------------------------------------------- pre-checks
def test_pre_checks():
    assert M.spheres_overlap([0, 0, 500], [0, 0, 599.9], 100.0)
    assert not M.spheres_overlap([0, 0, 500], [0, 0, 600.0], 100.0)  # strict <
    # Centres projected 0.1 apart (normalised), threshold r (1/500 + 1/500) = 0.1 for r = 25.
    assert not M.overlapping_sphere_projections(25.0, [0, 0, 500], [50, 0, 500])
    assert M.overlapping_sphere_projections(25.0, [0, 0, 500], [49.9, 0, 500])
    assert not M.overlapping_sphere_projections(25.0, [0, 0, 0], [0, 0, 500])


# --------------------------------------------------------------------------------------------------- VSD
def _box_depth(H=48, W=64, z=500.0, box=(10, 30, 12, 50)):
    d = np.zeros((H, W), np.float32)
    d[box[0] : box[1], box[2] : box[3]] = z
    return d


def test_vsd_self_is_zero_at_every_tau():
    Kv = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
    d = _box_depth()
    assert M.vsd(d, d, d, Kv, 15.0, bop19.VSD_TAUS, 100.0) == [0.0] * 10


def test_vsd_closed_forms():
    Kv = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
    gt = _box_depth()
    n_gt = 20 * 38
    # Estimate shifted 10 mm back along each ray: inside delta, so visible; the distance difference
    # per pixel is 10 * f(pixel) with f = dist / depth >= 1, so the step cost flips at tau = 10 * f / d.
    est = np.where(gt > 0, gt + 10.0, 0).astype(np.float32)
    e = M.vsd(gt, est, gt, Kv, 15.0, [0.05, 0.2], 100.0)
    f = M.depth_to_dist(gt, Kv)[gt > 0] / 500.0
    assert e[0] == pytest.approx(np.mean(10 * f / 100.0 >= 0.05))
    assert e[1] == 0.0  # 10 mm * f < 20 mm everywhere in this small field of view
    # Estimate covering a disjoint region in front of nothing (missing test depth counts as visible):
    # union = both boxes, intersection empty -> error 1.
    est2 = _box_depth(box=(32, 46, 0, 10))
    assert M.vsd(gt, est2, gt, Kv, 15.0, [0.3], 100.0) == [1.0]
    # Half the GT box occluded 100 mm in front: GT visible part shrinks, est = GT -> still 0.
    test = gt.copy()
    test[10:20, 12:50] = 400.0
    assert M.vsd(test, gt, gt, Kv, 15.0, [0.05], 100.0) == [0.0]
    # Nothing rendered anywhere: the toolkit's 1.0 for an empty union.
    z = np.zeros_like(gt)
    assert M.vsd(gt, z, z, Kv, 15.0, [0.1, 0.2], 100.0) == [1.0, 1.0]
    assert n_gt == np.count_nonzero(gt)


def test_depth_to_dist_closed_form():
    Kv = np.array([[100.0, 0, 1.0], [0, 50.0, 0.0], [0, 0, 1]])
    d = np.full((1, 3), 200.0, np.float32)
    dist = M.depth_to_dist(d, Kv)
    # pixel u = 0, 1, 2 -> x/z = -0.01, 0, 0.01
    assert dist[0, 1] == 200.0
    assert dist[0, 0] == pytest.approx(200.0 * math.sqrt(1 + 0.01**2), rel=1e-12)


# ------------------------------------------------------------------------------------------------ bop19
def test_thresholds_are_the_toolkit_aranges():
    assert len(bop19.MSSD_THRESHOLDS) == len(bop19.MSPD_THRESHOLDS) == len(bop19.VSD_TAUS) == 10
    assert bop19.MSSD_THRESHOLDS[2] == 0.15000000000000002
    assert bop19.MSPD_THRESHOLDS == [5.0 * i for i in range(1, 11)]


def test_valid_gt_mask_most_visible_and_ties():
    obj = [1, 2, 1, 1, 2]
    vis = [0.2, 0.9, 0.8, 0.2, 0.05]
    # obj 1: the 2 most visible are gt 2 (0.8) and gt 0 (0.2, ties with gt 3 -> earlier gt id first).
    assert bop19.valid_gt_mask(obj, vis, {1: 2}) == [True, False, True, False, False]
    assert bop19.valid_gt_mask(obj, vis, {1: 1, 2: 5}) == [False, True, True, False, True]
    assert bop19.valid_gt_mask(obj, None, {1: 3}) == [True, False, True, True, False]
    with pytest.raises(ValueError):
        bop19.valid_gt_mask(obj, None, {1: 1})


def test_top_estimates_stable_descending():
    assert bop19.top_estimates([0.5, 0.9, 0.5, 0.1], 3) == [1, 0, 2]
    assert bop19.top_estimates([0.5, 0.9], 0) == []


def _group(errs, scores, valid=(True, True), obj=1):
    order = bop19.top_estimates(scores, len(scores))
    return bop19.TargetGroup(
        0,
        0,
        obj,
        2,
        [0, 1],
        np.array(valid),
        est_ids=order,
        scores=np.array(scores)[order],
        errors={"e": np.array(errs, np.float64)[order][:, :, None]},
    )


def test_greedy_matching_two_instances_swapped_scores():
    # est A: 0.08 to GT0, 0.04 to GT1; est B: 0.20 to GT0, 0.01 to GT1; threshold 0.1.
    errs = [[0.08, 0.04], [0.20, 0.01]]
    # A first: A takes GT1 (its lowest), B cannot take GT0 (0.2) -> 1 of 2.
    s = bop19.score([_group(errs, [0.9, 0.5])], "e", [0.1])
    assert (s.tp, s.n, s.recall) == (1, 2, 0.5)
    # B first: B takes GT1, A takes GT0 (0.08 < 0.1) -> 2 of 2.
    s = bop19.score([_group(errs, [0.5, 0.9])], "e", [0.1])
    assert (s.tp, s.n, s.recall) == (2, 2, 1.0)
    # Strict threshold: an error equal to it does not match.
    s = bop19.score([_group([[0.1, 0.5], [0.5, 0.5]], [0.9, 0.5])], "e", [0.1])
    assert s.tp == 0
    # An invalid GT is never matched and not counted.
    s = bop19.score([_group(errs, [0.5, 0.9], valid=(False, True))], "e", [0.1])
    assert (s.tp, s.n) == (1, 1)


def test_multi_element_thresholds_need_every_element_lower():
    g = bop19.TargetGroup(
        0,
        0,
        1,
        1,
        [0],
        np.array([True]),
        est_ids=[0],
        scores=np.array([1.0]),
        errors={"rete": np.array([[[4.0, 60.0]]])},
    )
    assert bop19.score([g], "rete", [5.0, 50.0]).tp == 0
    assert bop19.score([g], "rete", [5.0, 70.0]).tp == 1


def test_organize_targets_last_duplicate_wins():
    t = [
        {"scene_id": 1, "im_id": 2, "obj_id": 3, "inst_count": 1},
        {"scene_id": 1, "im_id": 2, "obj_id": 3, "inst_count": 2},
        {"scene_id": 1, "im_id": 5, "obj_id": 3, "inst_count": 1},
    ]
    assert bop19.organize_targets(t) == {(1, 2): {3: 2}, (1, 5): {3: 1}}


def test_average_recalls_mean_over_thresholds():
    # One target per group; mssd error 0.12 -> correct at thresholds 0.15..0.5 (8 of 10);
    # mspd 12 px -> correct at 15..50 (8 of 10); vsd 0.3 at every tau -> th 0.35..0.5 (4 of 10).
    def grp(obj, mssd, mspd, vsd):
        return bop19.TargetGroup(
            0,
            obj,
            obj,
            1,
            [0],
            np.array([True]),
            est_ids=[0],
            scores=np.array([1.0]),
            errors={"mssd": np.array([[[mssd]]]), "mspd": np.array([[[mspd]]]), "vsd": np.full((1, 1, 10), vsd)},
        )

    groups = [grp(1, 0.12, 12.0, 0.3), grp(2, 9.0, 100.0, 1.0)]
    ar = bop19.average_recalls(groups)
    assert ar.ar_mssd == pytest.approx(0.4) and ar.obj_ar_mssd == {1: pytest.approx(0.8), 2: 0.0}
    assert ar.ar_mspd == pytest.approx(0.4)
    assert ar.ar_vsd == pytest.approx(0.2)
    assert ar.ar == pytest.approx((0.4 + 0.4 + 0.2) / 3)
    assert bop19.average_recalls(groups, with_vsd=False).ar is None

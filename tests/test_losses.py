"""Losses against hand computations."""

import math

import pytest
import torch

from scflow.config import TrainConfig
from scflow.geometry import axis_angle_to_matrix, make_pose
from scflow.losses import (
    disentangled_pose_loss,
    flow_loss,
    mask_loss,
    point_match_distance,
    pose_point_loss,
    sequence_loss,
    sequence_weights,
    size_weights,
    visibility_target,
)


def _pose(R=None, t=(0.0, 0.0, 800.0), B=1):
    R = torch.eye(3).repeat(B, 1, 1) if R is None else R
    return make_pose(R, torch.tensor(t, dtype=torch.float32).repeat(B, 1))


def test_pure_shift_gives_shift_over_diameter():
    pts = torch.randn(1, 500, 3) * 30
    T_gt = _pose()
    T_pr = _pose(t=(10.0, 0.0, 800.0))
    loss = pose_point_loss(T_pr, T_gt, pts, torch.tensor([100.0]))
    assert loss.item() == pytest.approx(0.1, abs=1e-5)
    # L1 of a shift along one axis is the same; along (6, 8, 0) L2 = 10, L1 = 14.
    T_pr2 = _pose(t=(6.0, 8.0, 800.0))
    assert pose_point_loss(T_pr2, T_gt, pts, torch.tensor([100.0])).item() == pytest.approx(0.1, abs=1e-5)
    assert pose_point_loss(T_pr2, T_gt, pts, torch.tensor([100.0]), norm="l1").item() == pytest.approx(0.14, abs=1e-5)
    assert pose_point_loss(T_pr2, T_gt, pts, None).item() == pytest.approx(10.0, abs=1e-3)


def test_rotation_loss_matches_closed_form():
    # Rotation by a about z of points on a circle of radius r in the xy plane: |p - Rp| = 2 r sin(a/2).
    a, r = math.radians(30), 40.0
    phi = torch.linspace(0, 2 * math.pi, 361)[:-1]
    pts = torch.stack([r * torch.cos(phi), r * torch.sin(phi), torch.zeros_like(phi)], -1)[None]
    R = axis_angle_to_matrix(torch.tensor([[0.0, 0.0, a]]))
    loss = pose_point_loss(_pose(R), _pose(), pts, torch.tensor([2 * r]))
    assert loss.item() == pytest.approx(2 * r * math.sin(a / 2) / (2 * r), rel=1e-5)


def test_symmetric_flip_near_zero_with_matching_only():
    # A point set symmetric under a 180 deg rotation about z (every point has its flipped partner).
    g = torch.Generator().manual_seed(0)
    half = torch.randn(200, 3, generator=g) * torch.tensor([40.0, 20.0, 10.0])
    pts = torch.cat([half, half * torch.tensor([-1.0, -1.0, 1.0])])[None].repeat(2, 1, 1)
    R = axis_angle_to_matrix(torch.tensor([[0.0, 0.0, math.pi]])).repeat(2, 1, 1)
    T_gt, T_pr = _pose(B=2), _pose(R, B=2)
    diam = torch.tensor([100.0, 100.0])
    loss = pose_point_loss(T_pr, T_gt, pts, diam, symmetric=torch.tensor([True, False]))
    assert loss[0].item() < 1e-4
    assert loss[1].item() > 0.3  # unmatched: mean |p - Rp| = mean 2*|p_xy| is tens of mm
    plain = pose_point_loss(T_pr, T_gt, pts, diam)
    assert plain[1].item() == pytest.approx(loss[1].item())
    assert plain[0].item() == pytest.approx(loss[1].item())


def test_symmetric_matching_is_one_sided_nearest_neighbour():
    gt = torch.tensor([[[0.0, 0, 0], [10.0, 0, 0]]])
    # both predicted points near the first gt point: gt[0] -> 0, gt[1] -> nearest pred at x=1 -> 9
    pred_pts = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0]]])
    d = point_match_distance(gt, pred_pts, torch.tensor([True]))
    assert d.item() == pytest.approx((0.0 + 9.0) / 2)


def test_disentangled_terms_by_hand():
    pts = torch.randn(1, 300, 3) * 20
    T_gt = _pose(t=(0.0, 0.0, 1000.0))
    # Only depth differs: z 1000 -> 1100 along the same ray (x/z = y/z = 0): only the depth term is nonzero
    # and equals 100 mm; with points norm L1 that is still 100 (shift along z only).
    T_pr = _pose(t=(0.0, 0.0, 1100.0))
    assert disentangled_pose_loss(T_pr, T_gt, pts, None).item() == pytest.approx(100.0, rel=1e-5)
    # Pure image-plane shift at the GT depth: x 0 -> 20 at z 1000: the xy term is z_gt * 20/1000 = 20.
    T_pr = _pose(t=(20.0, 0.0, 1000.0))
    assert disentangled_pose_loss(T_pr, T_gt, pts, None).item() == pytest.approx(20.0, rel=1e-5)
    # Both: x 22, z 1100 -> xy term 1000 * 22/1100 = 20; z term: 100 along the GT ray (0,0,1): 100.
    T_pr = _pose(t=(22.0, 0.0, 1100.0))
    assert disentangled_pose_loss(T_pr, T_gt, pts, torch.tensor([10.0])).item() == pytest.approx(12.0, rel=1e-5)


def test_flow_loss_hand_mask():
    pred = torch.zeros(2, 2, 4, 4)
    gt = torch.zeros(2, 2, 4, 4)
    valid = torch.zeros(2, 4, 4, dtype=torch.bool)
    # sample 0: two valid pixels with errors |3|+|4| = 7 and |1| = 1 -> mean 4; an invalid pixel with a huge
    # error must not count. sample 1: one valid pixel with error 2.
    pred[0, 0, 0, 0], pred[0, 1, 0, 0] = 3.0, -4.0
    pred[0, 0, 1, 1] = 1.0
    pred[0, 0, 3, 3] = 1000.0
    valid[0, 0, 0] = valid[0, 1, 1] = True
    gt[1, 1, 2, 2] = 2.0
    valid[1, 2, 2] = True
    assert flow_loss(pred, gt, valid).item() == pytest.approx((4.0 + 2.0) / 2)
    # A sample without any valid pixel is left out of the mean, not counted as 0.
    valid[1] = False
    assert flow_loss(pred, gt, valid).item() == pytest.approx(4.0)
    valid[0] = False
    p = pred.clone().requires_grad_()
    out = flow_loss(p, gt, valid)
    out.backward()
    assert out.item() == 0.0 and p.grad.abs().sum() == 0


def test_mask_loss_and_target():
    render = torch.tensor([[[1, 1], [1, 0]]], dtype=torch.bool)
    valid = torch.tensor([[[1, 0], [1, 0]]], dtype=torch.bool)
    tgt = visibility_target(render, valid)
    assert tgt.tolist() == [[[1.0, 0.0], [1.0, 0.0]]]
    pred = torch.tensor([[[[0.75, 0.5], [1.0, 0.9]]]])
    # over the rendered foreground: |0.75-1| + |0.5-0| + |1-1| = 0.75 over 3 pixels
    assert mask_loss(pred, tgt, render).item() == pytest.approx(0.25)
    assert mask_loss(pred, tgt).item() == pytest.approx((0.25 + 0.5 + 0.0 + 0.9) / 4)


def test_sequence_weights_and_loss_by_hand():
    assert sequence_weights(3, 0.8) == pytest.approx([0.64, 0.8, 1.0])
    B, S = 1, 4
    pts = torch.randn(B, 50, 3) * 10
    T_gt = _pose()
    poses = [_pose(t=(d, 0.0, 800.0)) for d in (30.0, 20.0, 10.0)]  # pose losses 0.3, 0.2, 0.1 (diam 100)
    flow_gt = torch.zeros(B, 2, S, S)
    valid = torch.ones(B, S, S, dtype=torch.bool)
    flows = [torch.full((B, 2, S, S), v) for v in (1.5, 1.0, 0.5)]  # flow losses 3, 2, 1
    render = torch.ones(B, S, S, dtype=torch.bool)
    masks = [torch.full((B, 1, S, S), v) for v in (0.5, 0.75, 1.0)]  # mask losses 0.5, 0.25, 0
    cfg = TrainConfig(gamma=0.8, w_pose=10.0, w_flow=0.1, w_mask=10.0)
    total, comps = sequence_loss(
        {"poses": poses, "flows": flows, "masks": masks},
        T_gt,
        pts,
        torch.tensor([100.0]),
        None,
        flow_gt,
        valid,
        render,
        cfg,
    )
    w = [0.64, 0.8, 1.0]
    lp, lf, lm = [0.3, 0.2, 0.1], [3.0, 2.0, 1.0], [0.5, 0.25, 0.0]
    want = sum(w[k] * (10 * lp[k] + 0.1 * lf[k] + 10 * lm[k]) for k in range(3))
    assert total.item() == pytest.approx(want, rel=1e-5)
    assert comps["pose"].item() == pytest.approx(sum(w[k] * lp[k] for k in range(3)), rel=1e-5)
    assert comps["flow_last"].item() == pytest.approx(1.0)
    # Without poses (PnP variants in training) and masks only the flow term remains.
    total2, comps2 = sequence_loss(
        {"poses": [], "flows": flows, "masks": []}, T_gt, pts, torch.tensor([100.0]), None, flow_gt, valid, render, cfg
    )
    assert total2.item() == pytest.approx(sum(w[k] * 0.1 * lf[k] for k in range(3)), rel=1e-5)
    assert comps2["pose"].item() == 0.0


def test_size_weights_and_weighted_sequence_loss_by_hand():
    side = torch.tensor([240.0, 120.0, 60.0, 30.0])
    # ref 120 px, cap 3: 240 -> 1 (not below 1), 120 -> 1, 60 -> 2, 30 -> 4 capped at 3
    assert size_weights(side, 120.0, 3.0).tolist() == pytest.approx([1.0, 1.0, 2.0, 3.0])
    assert size_weights(side, 0.0, 3.0).tolist() == [1.0] * 4
    # Two samples: pose losses 0.1 and 0.3 (shift 10 and 30 mm, diameter 100), flow losses 1 and 3, weights
    # 1 and 2 -> per-term means (0.1 + 0.6) / 2 and (1 + 6) / 2.
    B, S = 2, 4
    pts = torch.randn(B, 50, 3) * 10
    T_gt = _pose(B=2)
    T_pred = make_pose(torch.eye(3).repeat(2, 1, 1), torch.tensor([[10.0, 0.0, 800.0], [30.0, 0.0, 800.0]]))
    flow = torch.zeros(B, 2, S, S)
    flow[0, 0], flow[1, 0] = 1.0, 3.0
    valid = torch.ones(B, S, S, dtype=torch.bool)
    cfg = TrainConfig(gamma=0.8, w_pose=10.0, w_flow=0.1, w_mask=0.0)
    args = (T_gt, pts, torch.tensor([100.0, 100.0]), None, torch.zeros(B, 2, S, S), valid, valid, cfg)
    out = {"poses": [T_pred], "flows": [flow], "masks": []}
    w = torch.tensor([1.0, 2.0])
    total, comps = sequence_loss(out, *args, sample_weight=w)
    assert comps["pose"].item() == pytest.approx(0.35, rel=1e-5)
    assert comps["flow"].item() == pytest.approx(3.5, rel=1e-5)
    assert total.item() == pytest.approx(10 * 0.35 + 0.1 * 3.5, rel=1e-5)
    # Unit weights are the unweighted loss.
    t1, _ = sequence_loss(out, *args, sample_weight=torch.ones(2))
    t0, _ = sequence_loss(out, *args)
    assert t1.item() == pytest.approx(t0.item(), rel=1e-6) == pytest.approx(10 * 0.2 + 0.1 * 2.0, rel=1e-5)


def test_size_weight_settings_are_validated():
    from scflow.errors import InputError

    with pytest.raises(InputError, match="small_ref_px"):
        TrainConfig(small_ref_px=-1.0)
    with pytest.raises(InputError, match="small_max_weight >= 1"):
        TrainConfig(small_ref_px=120.0, small_max_weight=0.5)


def test_sequence_loss_gradient_reaches_pose():
    pts = torch.randn(1, 50, 3) * 10
    t = torch.tensor([[5.0, 0.0, 800.0]], requires_grad=True)
    T = make_pose(torch.eye(3)[None], t)
    S = 4
    out = {"poses": [T], "flows": [torch.zeros(1, 2, S, S)], "masks": []}
    total, _ = sequence_loss(
        out,
        _pose(),
        pts,
        torch.tensor([100.0]),
        None,
        torch.zeros(1, 2, S, S),
        torch.ones(1, S, S, dtype=torch.bool),
        torch.ones(1, S, S, dtype=torch.bool),
    )
    total.backward()
    # d/dx of 10 * |x| / 100 at x = 5 is 0.1
    assert t.grad[0, 0].item() == pytest.approx(0.1, rel=1e-4)


def _through_update(d: torch.Tensor, T_prev: torch.Tensor) -> torch.Tensor:
    """The pose the network would produce from the translation update d = (dx, dy, dz), R unchanged."""
    from scflow.geometry import apply_translation_update

    t = apply_translation_update(T_prev[:, :3, 3], d, detach_z=True)
    return make_pose(T_prev[:, :3, :3], t)


def test_disentangled_gradients_through_the_update_match_closed_forms():
    # Through the network's (dx, dy, dz) parametrisation (x = z.detach() (dx/10 + x0/z0), z = z0 exp(-dz)),
    # with T0 = T_gt, the L1 disentangled loss is in closed form:
    #   centring: z_g (|dx/10| + |dy/10|)       -> dL/ddx = z_g/10 sign(dx), no dz dependence
    #   depth:    |z_g - z_p| (|rx| + |ry| + 1)  -> dL/ddz = sign(z_g - z_p) (|rx| + |ry| + 1) z_p,
    # r = t_g / z_g the GT ray. Before the fix the centring term divided by a z with gradient and pushed dz
    # with a sign set by the xy error; then dL/ddz differs from the depth term's alone.
    pts = torch.randn(1, 200, 3, generator=torch.Generator().manual_seed(3)) * 30
    tg = (30.0, -20.0, 900.0)
    T_gt = _pose(t=tg)
    for dx, dy, dz in ((0.2, -0.1, 0.05), (-0.3, 0.4, -0.08), (0.5, 0.1, 0.0001)):
        d = torch.tensor([[dx, dy, dz]], dtype=torch.float64, requires_grad=True)
        T = _through_update(d, T_gt.double())
        disentangled_pose_loss(T, T_gt.double(), pts.double(), None, norm="l1").sum().backward()
        z_p = tg[2] * math.exp(-dz)
        ray = abs(tg[0] / tg[2]) + abs(tg[1] / tg[2]) + 1.0
        assert d.grad[0, 0].item() == pytest.approx(tg[2] / 10 * math.copysign(1, dx), rel=1e-6)
        assert d.grad[0, 1].item() == pytest.approx(tg[2] / 10 * math.copysign(1, dy), rel=1e-6)
        assert d.grad[0, 2].item() == pytest.approx(math.copysign(1, tg[2] - z_p) * ray * z_p, rel=1e-6)


def test_disentangled_l1_by_hand():
    # L1 per point: a depth error of 30 mm along the ray (0,0,1) costs |dz| = 30 per point; an image-plane
    # error of (6, 8) mm at the GT depth costs |6| + |8| = 14 (L2 would give 10); a rotation of a about z of
    # points on a circle costs mean |dx| + |dy| = r * mean(|cos p - cos(p+a)| + |sin p - sin(p+a)|).
    pts = torch.randn(1, 100, 3) * 10
    T_gt = _pose(t=(0.0, 0.0, 1000.0))
    assert disentangled_pose_loss(_pose(t=(0.0, 0.0, 1030.0)), T_gt, pts, None, norm="l1").item() == pytest.approx(
        30.0, rel=1e-5
    )
    assert disentangled_pose_loss(_pose(t=(6.0, 8.0, 1000.0)), T_gt, pts, None, norm="l1").item() == pytest.approx(
        14.0, rel=1e-5
    )
    assert disentangled_pose_loss(_pose(t=(6.0, 8.0, 1000.0)), T_gt, pts, None, norm="l2").item() == pytest.approx(
        10.0, rel=1e-5
    )
    a, r = math.radians(20), 50.0
    phi = torch.linspace(0, 2 * math.pi, 721)[:-1]
    circle = torch.stack([r * torch.cos(phi), r * torch.sin(phi), torch.zeros_like(phi)], -1)[None]
    R = axis_angle_to_matrix(torch.tensor([[0.0, 0.0, a]]))
    want = r * ((torch.cos(phi) - torch.cos(phi + a)).abs() + (torch.sin(phi) - torch.sin(phi + a)).abs()).mean()
    got = disentangled_pose_loss(make_pose(R, T_gt[:, :3, 3]), T_gt, circle, torch.tensor([2 * r]), norm="l1")
    assert got.item() == pytest.approx(want.item() / (2 * r), rel=1e-4)

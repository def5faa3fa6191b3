"""SCFlow network: shapes, identity at init, gradients, detach points, lookups, PnP path, per-class head."""

import dataclasses
import math

import pytest
import torch

from scflow.config import count_parameters, get_preset
from scflow.geometry import axis_angle_to_matrix, depth_to_object_points, geodesic_angle, make_pose, pose_induced_flow
from scflow.losses import sequence_loss
from scflow.errors import InputError
from scflow.model import SCFlow
from scflow.model.corr import CorrBlock
from scflow.model.pnp import pnp_poses


def _sphere_depth(B, S, K, centre_z=600.0, radius=60.0):
    """Analytic depth (B,S,S) of a sphere centred on the optical axis (first ray hit), 0 elsewhere."""
    v, u = torch.meshgrid(torch.arange(S, dtype=torch.float64), torch.arange(S, dtype=torch.float64), indexing="ij")
    Kd = K[0].double()
    x = (u - Kd[0, 2]) / Kd[0, 0]
    y = (v - Kd[1, 2]) / Kd[1, 1]
    # |s (x, y, 1) - (0, 0, c)|^2 = r^2 -> a s^2 - 2 c s + c^2 - r^2 = 0, depth z = s.
    a = x * x + y * y + 1.0
    disc = centre_z**2 - a * (centre_z**2 - radius**2)
    z = torch.where(disc > 0, (centre_z - disc.clamp_min(0).sqrt()) / a, torch.zeros_like(a))
    return z.float()[None].repeat(B, 1, 1)


def _inputs(cfg, B=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    S = cfg.crop_size
    K = torch.tensor([[3.0 * S, 0, S / 2 - 0.5], [0, 3.0 * S, S / 2 - 0.5], [0, 0, 1]]).repeat(B, 1, 1)
    depth = _sphere_depth(B, S, K)
    R0 = axis_angle_to_matrix(torch.tensor([[0.3, -0.2, 0.1]])).repeat(B, 1, 1)
    T0 = make_pose(R0, torch.tensor([0.0, 0.0, 600.0]).repeat(B, 1))
    real = torch.rand(B, 3, S, S, generator=g)
    render = torch.rand(B, 3, S, S, generator=g) * (depth > 0)[:, None]
    return real, render, depth, K, T0, torch.zeros(B, dtype=torch.long)


def _tiny(**kw):
    return get_preset("tiny", **kw)[0]


@pytest.mark.parametrize("name", ["tiny", "cpu"])
def test_shapes_per_preset(name):
    cfg, _ = get_preset(name)
    net = SCFlow(cfg).eval()
    with torch.no_grad():
        out = net(*_inputs(cfg))
    S, N = cfg.crop_size, cfg.iters
    assert [tuple(p.shape) for p in out["poses"]] == [(2, 4, 4)] * N
    assert [tuple(f.shape) for f in out["flows"]] == [(2, 2, S, S)] * N
    assert [tuple(m.shape) for m in out["masks"]] == [(2, 1, S, S)] * N
    assert all(0 <= float(m.min()) and float(m.max()) <= 1 for m in out["masks"])


def test_paper_preset_shape_and_size():
    cfg, _ = get_preset("paper")
    net = SCFlow(cfg).eval()
    n = count_parameters(net)
    assert 7.0e6 < n < 9.0e6  # authors' model: about 8.2 M
    with torch.no_grad():
        out = net(*_inputs(cfg, B=1), iters=1)
    assert tuple(out["flows"][0].shape) == (1, 2, 256, 256) and tuple(out["poses"][0].shape) == (1, 4, 4)


def test_identity_pose_at_init():
    cfg = _tiny(context_norm="batch")
    net = SCFlow(cfg).eval()
    inp = _inputs(cfg)
    with torch.no_grad():
        out = net(*inp)
    T0 = inp[4]
    for T in out["poses"]:
        assert torch.allclose(T, T0, atol=1e-4)
    assert float(out["flows"][0].abs().max()) > 0  # the flow head itself is not zero-initialised


def _perturb_outputs(net, seed=0):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for lin in (net.pose_head.rot_out, net.pose_head.trans_out):
            lin.weight.copy_(torch.randn(lin.weight.shape, generator=g) * 0.05)


def _loss(net, inp, T_gt):
    real, render, depth, K, T0, idx = inp
    out = net(*inp)
    fg = depth > 0
    pts = depth_to_object_points(depth, K, T0)[:, fg[0]][:, ::7]  # (B,n,3) visible-surface points
    X = depth_to_object_points(depth, K, T0)
    flow_gt = pose_induced_flow(X, fg, K, T_gt)
    return out, sequence_loss(out, T_gt, pts, torch.full((len(T0),), 120.0), None, flow_gt, fg, fg)[0]


def test_gradients_reach_every_parameter():
    cfg = _tiny()
    # Seeded: the init draws from the global RNG, whose state otherwise depends on which tests ran before on
    # this xdist worker; some draws leave the pose head's mask encoder with no gradient at this one input.
    torch.manual_seed(0)
    net = SCFlow(cfg).train()
    inp = _inputs(cfg)
    T_gt = inp[4].clone()
    T_gt[:, :3, 3] += torch.tensor([4.0, -3.0, 20.0])
    # At init only the zero-initialised output layers of the pose head can learn from the pose loss ...
    _, loss = _loss(net, inp, T_gt)
    loss.backward()
    assert float(net.pose_head.rot_out.weight.grad.abs().sum()) > 0
    assert float(net.pose_head.trans_out.weight.grad.abs().sum()) > 0
    # ... and once they are nonzero every parameter gets a finite, nonzero gradient.
    net.zero_grad()
    _perturb_outputs(net)
    _, loss = _loss(net, inp, T_gt)
    loss.backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None or not float(p.grad.abs().sum()) > 0]
    assert not missing
    assert all(torch.isfinite(p.grad).all() for p in net.parameters())


def test_detach_points():
    cfg = _tiny()
    net = SCFlow(cfg).train()
    _perturb_outputs(net)
    hidden = []
    net.update.gru.register_forward_hook(lambda m, i, o: hidden.append(o))
    out = net(*_inputs(cfg))
    P1, P2 = out["poses"][0], out["poses"][1]
    target = P2[:, :3, :].sum()
    g_pose, g_mask, g_flow, g_h = torch.autograd.grad(
        target, [P1, out["masks"][0], out["flows"][0], hidden[0]], allow_unused=True, retain_graph=True
    )
    assert g_pose is None  # previous pose detached
    assert g_mask is None  # mask detached before the pose head
    assert g_flow is None  # input flow of the next iteration detached
    assert g_h is not None and float(g_h.abs().sum()) > 0  # GRU hidden state NOT detached


def test_free_and_shape_lookup_share_first_iteration_only():
    cfg_s = _tiny(lookup="shape")
    net_s = SCFlow(cfg_s).eval()
    net_f = SCFlow(dataclasses.replace(cfg_s, lookup="free")).eval()
    net_f.load_state_dict(net_s.state_dict())
    inp = _inputs(cfg_s)
    with torch.no_grad():
        out_s, out_f = net_s(*inp), net_f(*inp)
    # Identity pose at init: shape lookup stays at the zero pose-induced flow, free lookup follows the flow.
    assert torch.allclose(out_s["flows"][0], out_f["flows"][0], atol=1e-5)
    assert float((out_s["flows"][2] - out_f["flows"][2]).abs().max()) > 1e-3
    assert len(out_f["poses"]) == cfg_s.iters


def test_pnp_recovers_known_pose_from_exact_flow():
    B, S = 2, 64
    K = torch.tensor([[190.0, 0, 31.5], [0, 190.0, 31.5], [0, 0, 1]]).repeat(B, 1, 1)
    depth = _sphere_depth(B, S, K, 600.0, 60.0)
    R0 = axis_angle_to_matrix(torch.tensor([[0.2, 0.5, -0.3], [1.0, 0.0, 0.4]]))
    T0 = make_pose(R0, torch.tensor([0.0, 0.0, 600.0]).repeat(B, 1))
    dR = axis_angle_to_matrix(torch.tensor([[0.0, math.radians(6), 0.0], [math.radians(-4), 0.0, 0.05]]))
    T_t = make_pose(dR @ R0, torch.tensor([[6.0, -4.0, 25.0], [-3.0, 2.0, -30.0]]) + T0[:, :3, 3])
    fg = depth > 0
    X = depth_to_object_points(depth, K, T0)
    flow = pose_induced_flow(X, fg, K, T_t)
    T, ok = pnp_poses(flow, X, fg, K, T0)
    assert ok.all()
    assert float((T[:, :3, 3] - T_t[:, :3, 3]).norm(dim=-1).max()) < 1.0
    assert float(geodesic_angle(T[:, :3, :3], T_t[:, :3, :3]).max()) < math.radians(0.5)
    # Too few correspondences: the previous pose is kept.
    few = torch.zeros_like(fg)
    few[:, 30, 30:34] = True
    T_keep, ok2 = pnp_poses(flow, X, few & fg, K, T0)
    assert not ok2.any() and torch.equal(T_keep, T0)


def test_pnp_variant_runs_at_eval_and_trains_on_flow_only():
    cfg = _tiny(pose="pnp", lookup="free")
    net = SCFlow(cfg)
    assert net.pose_head is None
    inp = _inputs(cfg)
    with torch.no_grad():
        out = net.eval()(*inp)
    assert len(out["poses"]) == cfg.iters and all(torch.isfinite(T).all() for T in out["poses"])
    out_t = net.train()(*inp)  # PFA trains without PnP
    assert out_t["poses"] == [] and len(out_t["flows"]) == cfg.iters
    # Shape lookup + PnP runs PnP in training too (for its lookup centres); its poses carry no gradient.
    out_s = SCFlow(dataclasses.replace(cfg, lookup="shape")).train()(*inp)
    assert len(out_s["poses"]) == cfg.iters and not any(T.requires_grad for T in out_s["poses"])
    assert out_s["flows"][-1].requires_grad


def _pnp_pair(B=2):
    """Train-mode shape+pnp and free+pnp nets with the same weights, and their inputs."""
    cfg = _tiny(pose="pnp", lookup="shape")
    torch.manual_seed(0)
    net_s = SCFlow(cfg).train()
    net_f = SCFlow(dataclasses.replace(cfg, lookup="free")).train()
    net_f.load_state_dict(net_s.state_dict())
    return cfg, net_s, net_f, _inputs(cfg, B=B)


def test_shape_pnp_trains_differently_from_free_pnp():
    from scflow.train import compute_loss

    cfg, net_s, net_f, inp = _pnp_pair()
    real, render, depth, K, T0, idx = inp
    T_gt = T0.clone()
    T_gt[:, :3, 3] += torch.tensor([5.0, -4.0, 25.0])
    B = len(T0)
    b = {
        "K": K,
        "T0": T0,
        "T_gt": T_gt,
        "visib": (depth > 0).float(),
        "diameter": torch.full((B,), 120.0),
        "points": depth_to_object_points(depth, K, T0)[:, (depth > 0)[0]][:, ::7],
        "symmetric": torch.zeros(B, dtype=torch.bool),
    }
    grads, losses = {}, {}
    for name, net in (("shape", net_s), ("free", net_f)):
        out = net(*inp)
        loss, parts = compute_loss(out, b, depth, _tiny_train(), pose_loss=False)
        assert parts["pose"] == 0.0 and parts["flow"] > 0  # flow (+ mask) only, poses or not
        loss.backward()
        grads[name] = torch.cat([p.grad.flatten() for p in net.parameters()])
        losses[name], first = float(loss.detach()), out["flows"][0].detach()
        if name == "shape":
            first_s, last_s = first, out["flows"][-1].detach()
        else:  # the same first iteration (both look up at zero flow), different later ones
            assert torch.allclose(first_s, first, atol=1e-5)
            assert float((last_s - out["flows"][-1].detach()).abs().max()) > 1e-3
    assert losses["shape"] != pytest.approx(losses["free"], rel=1e-6)
    assert float((grads["shape"] - grads["free"]).abs().max()) > 1e-6
    # The pose term would be nonzero: dropping it is what keeps the PnP variants flow-only.
    with torch.no_grad():
        _, with_pose = compute_loss(net_s(*inp), b, depth, _tiny_train(), pose_loss=True)
    assert with_pose["pose"] > 0


def _tiny_train():
    return get_preset("tiny")[1]


def test_shape_pnp_lookup_follows_the_pnp_pose_in_training():
    from scflow.model.scflow import cell_centre_points, low_res_pose_flow

    cfg, net_s, net_f, (real, render, depth, K, T0, idx) = _pnp_pair()
    T_t = T0.clone()
    T_t[:, :3, :3] = axis_angle_to_matrix(torch.tensor([[0.0, 0.15, 0.05]])) @ T0[:, :3, :3]
    T_t[:, :3, 3] += torch.tensor([20.0, 15.0, -60.0])
    X = depth_to_object_points(depth, K, T0)
    exact = pose_induced_flow(X, depth > 0, K, T_t)
    looks = []
    net_s._upsample = lambda base, delta, up: exact  # the network "predicts" the exact flow
    net_s.update.register_forward_pre_hook(lambda m, args: looks.append(args[3].detach().clone()))
    out = net_s(real, render, depth, K, T0, idx)
    assert len(looks) == cfg.iters == len(out["poses"])
    assert float(looks[0].abs().max()) == 0.0  # T0: zero pose-induced flow
    Xc, vc, uvc = cell_centre_points(X, depth > 0)
    for k in range(1, cfg.iters):  # the lookup centre of iteration k is the flow of PnP's pose after k-1
        want = low_res_pose_flow(Xc, vc, uvc, K, out["poses"][k - 1], cfg.crop_size // 8)
        assert torch.allclose(looks[k], want, atol=1e-4)
    assert float((out["poses"][0][:, :3, 3] - T_t[:, :3, 3]).norm(dim=-1).max()) < 1.0  # PnP found T_t
    target = low_res_pose_flow(Xc, vc, uvc, K, T_t, cfg.crop_size // 8)
    assert float(target.abs().max()) > 0.5 and torch.allclose(looks[1], target, atol=0.02)


def test_per_class_head_gathers_per_sample():
    cfg = _tiny(class_agnostic=False, object_ids=(3, 7))
    assert cfg.object_index(7) == 1
    net = SCFlow(cfg).eval()
    with torch.no_grad():  # slot 1 halves the depth (z = z / exp(ln 2)), slot 0 is the identity
        net.pose_head.trans_out.bias.copy_(torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, math.log(2.0)]))
    real, render, depth, K, T0, _ = _inputs(cfg)
    with torch.no_grad():
        out = net(real, render, depth, K, T0, torch.tensor([0, 1]), iters=1)
    z = out["poses"][0][:, 2, 3]
    assert z[0].item() == pytest.approx(600.0, abs=1e-3)
    assert z[1].item() == pytest.approx(300.0, abs=1e-3)
    with torch.no_grad():  # swapped classes swap the results
        z2 = net(real, render, depth, K, T0, torch.tensor([1, 0]), iters=1)["poses"][0][:, 2, 3]
    assert z2[0].item() == pytest.approx(300.0, abs=1e-3) and z2[1].item() == pytest.approx(600.0, abs=1e-3)


def test_convex_upsampling_and_no_mask_head():
    cfg = _tiny(upsample="convex", mask_head=False)
    net = SCFlow(cfg).eval()
    with torch.no_grad():
        out = net(*_inputs(cfg))
    assert out["masks"] == [] and tuple(out["flows"][-1].shape) == (2, 2, 64, 64)


def test_correlation_lookup_matches_direct_dot_products():
    g = torch.Generator().manual_seed(1)
    f1, f2 = torch.randn(1, 8, 4, 4, generator=g), torch.randn(1, 8, 4, 4, generator=g)
    corr = CorrBlock(f1, f2, levels=2, radius=1)
    coords = torch.zeros(1, 2, 4, 4)
    coords[0, 0, 1, 2], coords[0, 1, 1, 2] = 2.0, 1.0  # source pixel (v=1,u=2) looks at target (u=2, v=1)
    out = corr(coords)
    assert out.shape == (1, 2 * 9, 4, 4)
    # Level 0 window centre (index 4) is <f1(1,2), f2(1,2)> / sqrt(8); offset dx=+1 (index 5) -> f2(1,3).
    assert out[0, 4, 1, 2].item() == pytest.approx((f1[0, :, 1, 2] @ f2[0, :, 1, 2]).item() / math.sqrt(8), rel=1e-5)
    assert out[0, 5, 1, 2].item() == pytest.approx((f1[0, :, 1, 2] @ f2[0, :, 1, 3]).item() / math.sqrt(8), rel=1e-5)
    # Level 1: target (2,1) at level 0 is (0.75, 0.25) at level 1: bilinear mix of pooled cells.
    pooled = torch.nn.functional.avg_pool2d((f1[0, :, 1, 2, None, None] * f2[0]).sum(0)[None] / math.sqrt(8), 2)[0]
    want = (
        pooled[0, 0] * 0.25 * 0.75
        + pooled[0, 1] * 0.75 * 0.75
        + pooled[1, 0] * 0.25 * 0.25
        + pooled[1, 1] * 0.75 * 0.25
    )
    assert out[0, 9 + 4, 1, 2].item() == pytest.approx(want.item(), rel=1e-5)


def test_low_res_pose_flow_equals_bilinear_downsampling():
    import torch.nn.functional as F

    from scflow.model.scflow import cell_centre_points, low_res_pose_flow

    def downsample_flow(flow, factor=8):  # the independent path: bilinear /8 in low-resolution pixels
        return F.interpolate(flow, scale_factor=1.0 / factor, mode="bilinear", align_corners=False) / factor

    cfg = _tiny()
    real, render, depth, K, T0, _ = _inputs(cfg)
    T1 = T0.clone()
    T1[:, :3, :3] = axis_angle_to_matrix(torch.tensor([[0.05, 0.1, -0.02]])) @ T0[:, :3, :3]
    T1[:, :3, 3] += torch.tensor([3.0, -2.0, 15.0])
    X = depth_to_object_points(depth, K, T0)
    ref = downsample_flow(pose_induced_flow(X, depth > 0, K, T1))
    got = low_res_pose_flow(*cell_centre_points(X, depth > 0), K, T1, 8)
    assert float(ref.abs().max()) > 0.1
    assert torch.allclose(got, ref, atol=1e-4)


def test_return_flows_false_gives_same_poses():
    cfg = _tiny()
    net = SCFlow(cfg).eval()
    _perturb_outputs(net)
    inp = _inputs(cfg)
    with torch.no_grad():
        a, b = net(*inp), net(*inp, return_flows=False)
    assert b["flows"] == [] and b["masks"] == []
    assert all(torch.allclose(x, y, atol=1e-5) for x, y in zip(a["poses"], b["poses"]))


def test_return_flows_last_gives_the_final_flow_and_mask_only():
    """The Refiner's mode: full-resolution flow and mask of the last iteration only, equal to the full run's."""
    cfg = _tiny(iters=4)
    net = SCFlow(cfg).eval()
    _perturb_outputs(net)
    inp = _inputs(cfg)
    with torch.no_grad():
        a, b = net(*inp), net(*inp, return_flows="last")
    assert len(a["flows"]) == 4 and len(b["flows"]) == 1 and len(b["masks"]) == 1
    assert torch.allclose(a["flows"][-1], b["flows"][0], atol=1e-4)
    assert torch.allclose(a["masks"][-1], b["masks"][0], atol=1e-6)
    assert all(torch.allclose(x, y, atol=1e-5) for x, y in zip(a["poses"], b["poses"]))
    with pytest.raises(InputError):
        net(*inp, return_flows="first")


def test_pnp_forward_wiring_recovers_pose_when_the_flow_is_exact():
    cfg = _tiny(pose="pnp")
    net = SCFlow(cfg).eval()
    real, render, depth, K, T0, idx = _inputs(cfg)
    T_t = T0.clone()
    T_t[:, :3, :3] = axis_angle_to_matrix(torch.tensor([[0.0, 0.08, 0.03]])) @ T0[:, :3, :3]
    T_t[:, :3, 3] += torch.tensor([4.0, 3.0, -20.0])
    exact = pose_induced_flow(depth_to_object_points(depth, K, T0), depth > 0, K, T_t)
    net._upsample = lambda base, delta, up: exact  # the network "predicts" the exact flow
    with torch.no_grad():
        out = net(real, render, depth, K, T0, idx, iters=2)
    for T in out["poses"]:
        assert float((T[:, :3, 3] - T_t[:, :3, 3]).norm(dim=-1).max()) < 1.0
        assert float(geodesic_angle(T[:, :3, :3], T_t[:, :3, :3]).max()) < math.radians(0.5)


@pytest.mark.parametrize("pose", ["gn", "pnp"])
def test_each_pose_step_recovers_the_pose_from_an_exact_flow(pose):
    """model/pose_step.py on its own: the step chosen at construction, called with one signature
    step(frame, Iterate, T), solves the pose whose pose-induced flow equals the given flow (closed form)."""
    from scflow.model.pose_step import GaussNewtonStep, Iterate, PnPStep, RegressorStep
    from scflow.model.scflow import low_res_pose_flow

    want = {"regressor": RegressorStep, "gn": GaussNewtonStep, "pnp": PnPStep}
    for p, cls in want.items():
        assert type(SCFlow(_tiny(pose=p)).pose_step) is cls
    cfg = _tiny(pose=pose, gn_steps=10)
    net = SCFlow(cfg).eval()
    real, render, depth, K, T0, idx = _inputs(cfg)
    T_t = T0.clone()
    T_t[:, :3, :3] = axis_angle_to_matrix(torch.tensor([[0.0, 0.05, 0.02]])) @ T0[:, :3, :3]
    T_t[:, :3, 3] += torch.tensor([3.0, -2.0, -15.0])
    frame = net.pose_step.start(net.geometry(depth, K, T0, idx))
    hs = cfg.crop_size // 8
    flow_low = low_res_pose_flow(frame.Xc, frame.vc, frame.uvc, K, T_t, hs)
    flow_full = pose_induced_flow(frame.X, frame.fg, K, T_t)
    it = Iterate(h=None, flow=flow_low, pif=torch.zeros_like(flow_low), mask_low=None, flow_full=flow_full)
    with torch.no_grad():
        T = net.pose_step(frame, it, T0)
    assert float((T[:, :3, 3] - T_t[:, :3, 3]).norm(dim=-1).max()) < 1.0
    assert float(geodesic_angle(T[:, :3, :3], T_t[:, :3, :3]).max()) < math.radians(0.5)
    # the initial pose was far from it
    assert float((T0[:, :3, 3] - T_t[:, :3, 3]).norm(dim=-1).min()) > 10.0

"""6D-to-rotation and the pose update stay finite (and a rotation stays a rotation) for degenerate network
outputs: zero vectors, huge values, inf, NaN; also over many iterations and through a whole network."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from scflow import geometry as G

FAST = settings(max_examples=40, deadline=None)
SPECIAL = [0.0, -0.0, 1e-45, 1e-30, 1.0, -1.0, 1e30, -1e30, 3e38, -3e38, math.inf, -math.inf, math.nan]
any_float = st.one_of(st.sampled_from(SPECIAL), st.floats(allow_nan=True, allow_infinity=True, width=32))


def _is_rotation(R: torch.Tensor, tol: float) -> bool:
    R = R.double()
    eye = torch.eye(3, dtype=torch.float64).expand_as(R)
    return bool(
        torch.isfinite(R).all()
        and (R @ R.transpose(-1, -2) - eye).abs().max() < tol
        and (torch.linalg.det(R) - 1).abs().max() < tol
    )


def _pose(t, dtype=torch.float64):
    T = torch.eye(4, dtype=dtype).repeat(len(t), 1, 1)
    T[:, :3, 3] = torch.as_tensor(t, dtype=dtype)
    return T


@pytest.mark.parametrize("dtype, tol", [(torch.float32, 1e-5), (torch.float64, 1e-12)])
@FAST
@given(x=st.lists(any_float, min_size=6, max_size=6))
def test_rot6d_any_input_is_a_rotation(dtype, tol, x):
    R = G.rot6d_to_matrix(torch.tensor([x], dtype=dtype))
    assert R.shape == (1, 3, 3) and _is_rotation(R, tol)


def test_rot6d_zero_and_huge_closed_forms():
    x = torch.tensor([[0.0] * 6, [1e30, 0, 0, 0, 1e30, 0], [0, 0, 0, 0, 5.0, 0]], dtype=torch.float32)
    R = G.rot6d_to_matrix(x)
    assert _is_rotation(R, 1e-5)
    assert torch.allclose(R[1], torch.eye(3), atol=1e-6)  # huge but well-formed: exactly the identity
    assert torch.allclose(R[0, :, 0], torch.tensor([1.0, 0, 0]))  # zero first column falls back to e_x
    assert torch.allclose(R[2, :, 1], torch.tensor([0.0, 1, 0]))  # and keeps a usable second column


def test_rot6d_gradients_finite_for_degenerate_inputs():
    x = torch.tensor([[0.0] * 6, [1e30, 1e30, 0, 1e30, 1e30, 0], [1, 2, 3, 2, 4, 6]], requires_grad=True)
    G.rot6d_to_matrix(x).square().sum().backward()
    assert torch.isfinite(x.grad).all()


@FAST
@given(
    r6=st.lists(any_float, min_size=6, max_size=6),
    d=st.lists(any_float, min_size=3, max_size=3),
    z=st.floats(50.0, 5000.0),
    xy=st.floats(-500.0, 500.0),
)
def test_pose_update_any_output_is_finite(r6, d, z, xy):
    T = _pose([[xy, -xy, z]], torch.float32)
    out = G.apply_pose_update(T, torch.tensor([r6]), torch.tensor([d]))
    assert torch.isfinite(out).all()
    assert _is_rotation(out[:, :3, :3], 1e-4)
    zn = float(out[0, 2, 3])
    assert z / 100 * (1 - 1e-5) <= zn <= z * 100 * (1 + 1e-5)  # one step changes depth by <= 100x
    assert torch.equal(out[0, 3], torch.tensor([0.0, 0, 0, 1]))


def test_translation_update_bounds_closed_form():
    t = torch.tensor([[30.0, -20.0, 600.0]] * 4, dtype=torch.float64)
    d = torch.tensor(
        [[0, 0, 1e6], [0, 0, -math.inf], [math.nan, math.nan, math.nan], [1e9, -1e9, 0]], dtype=torch.float64
    )
    out = G.apply_translation_update(t, d)
    assert torch.allclose(out[0], torch.tensor([0.3, -0.2, 6.0], dtype=torch.float64))  # z / 100, same ray
    assert torch.allclose(out[1], torch.tensor([3000.0, -2000.0, 60000.0], dtype=torch.float64))  # z * 100
    assert torch.allclose(out[2], t[2])  # NaN = no update
    assert torch.allclose(out[3], torch.tensor([6030.0, -6020.0, 600.0], dtype=torch.float64))  # +-10 offset
    # inside the bounds it is still the exact inverse of the training target
    tg = torch.tensor([[-40.0, 25.0, 900.0]], dtype=torch.float64)
    assert torch.allclose(G.apply_translation_update(t[:1], G.translation_update_target(t[:1], tg)), tg)


@pytest.mark.parametrize("dz", [1e30, -1e30])
def test_many_extreme_iterations_stay_finite(dz):
    T = _pose([[10.0, 10.0, 600.0]], torch.float32)
    r6 = torch.tensor([[1e30, -1e30, 0, 0, 0, 0]])
    for k in range(60):
        T = G.apply_pose_update(T, r6, torch.tensor([[100.0 * (-1) ** k, 1e30, dz]]))
        assert torch.isfinite(T).all(), k
    z = float(T[0, 2, 3])
    assert (z == pytest.approx(G.Z_MIN_MM)) if dz > 0 else (z == pytest.approx(G.Z_MAX_MM))
    assert _is_rotation(T[:, :3, :3], 1e-4)


def test_pose_update_gradients_finite_for_degenerate_outputs():
    T = _pose([[10.0, 0, 600.0], [0, 0, 600.0]], torch.float32)
    r6 = torch.tensor([[0.0] * 6, [1e30] * 6], requires_grad=True)
    d = torch.tensor([[0.0, 0, 0], [1e30, -1e30, 1e30]], requires_grad=True)
    G.apply_pose_update(T, r6, d, detach_z=False).sum().backward()
    assert torch.isfinite(r6.grad).all() and torch.isfinite(d.grad).all()


def test_network_with_exploding_pose_head_gives_finite_poses():
    """A tiny SCFlow whose pose head outputs huge values still returns finite rigid poses."""
    from scflow.config import get_preset
    from scflow.model.scflow import SCFlow

    torch.manual_seed(0)
    cfg, _ = get_preset("tiny", object_ids=(1,))
    model = SCFlow(cfg).eval()
    assert cfg.pose == "regressor" and model.pose_head is not None  # the tiny preset regresses its poses
    with torch.no_grad():
        for p in model.pose_head.parameters():
            p.copy_(torch.randn_like(p) * 1e6)
    S = cfg.crop_size
    K = torch.tensor([[[S * 1.5, 0, S / 2 - 0.5], [0, S * 1.5, S / 2 - 0.5], [0, 0, 1]]])
    depth = torch.zeros(1, S, S)
    depth[:, S // 4 : 3 * S // 4, S // 4 : 3 * S // 4] = 600.0
    T0 = _pose([[0.0, 0.0, 600.0]], torch.float32)
    with torch.inference_mode():
        out = model(
            torch.rand(1, 3, S, S), torch.rand(1, 3, S, S), depth, K, T0, torch.zeros(1, dtype=torch.long), iters=4
        )
    assert len(out["poses"]) == 4
    for T in out["poses"]:
        assert torch.isfinite(T).all() and _is_rotation(T[:, :3, :3], 1e-4)

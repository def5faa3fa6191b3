"""Shading (scflow/shading.py): the polish's render lit as the image is, fitted from one albedo + normals render."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from scflow.render.base import Light
from scflow.shading import ALBEDO_LIGHT, DIRECTIONS, MIN_ALBEDO, GREY, fit_light, fitted_render, light_directions, shade


@pytest.fixture(scope="module", params=["gl", "torch"])
def scene(request):
    """A demo object (the textured can, obj 2) 600 mm in front of a 256 px crop camera, turned so that its
    sides and top show, on each renderer -> render(lights) -> (rgb (n,S,S,3), mask, normals) numpy."""
    from scflow.assets import demo_models_dir
    from scflow.bop.models import load_models
    from scflow.geometry import axis_angle_to_matrix
    from scflow.render import create_renderer

    mesh = load_models(demo_models_dir(), [2])[2]
    renderer = create_renderer(request.param, device="cpu")
    renderer.add_mesh(2, mesh)
    T = torch.eye(4)
    T[:3, :3] = axis_angle_to_matrix(torch.tensor([[0.6, 0.5, 0.2]], dtype=torch.float64))[0].float()
    T[:3, 3] = torch.tensor([5.0, -3.0, 600.0])
    K = torch.tensor([[900.0, 0, 127.5], [0, 900.0, 127.5], [0, 0, 1]])

    def render(lights):
        n = len(lights)
        out = renderer.render(
            [2] * n, T.expand(n, 4, 4), K.expand(n, 3, 3), (256, 256), light=lights, xyz=False, normals=True
        )
        return out.rgb.cpu().numpy(), out.mask.cpu().numpy(), out.normals.cpu().numpy()

    return render


def test_directions_cover_the_camera_side_cap_evenly():
    """320 unit directions, all with z <= -0.2 (towards the camera), and no large hole: every point of the cap
    is within 7 degrees of one of them (measured 6.3 on a 5,000-point probe of the cap)."""
    d = light_directions()
    assert d.shape == (320, 3) and np.allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-6)
    assert float(d[:, 2].max()) <= -0.2
    probe = light_directions(5000)
    worst = np.degrees(np.arccos(np.clip((probe @ d.T).max(1), -1, 1))).max()
    assert worst < 7.0, worst
    assert np.array_equal(DIRECTIONS, d)


def test_the_formula_is_the_renderers_shading(scene):
    """The numpy shading of the albedo render and its normals target, for a light the renderer was not asked
    for, against the renderer's own render of that light (GLSL / torch, an independent path): measured mean
    |diff| ~2e-6 of full scale (float rounding); bars 1e-4, 99th percentile 1e-3."""
    (albedo,), (mask,), (normals,) = scene([ALBEDO_LIGHT])
    m = mask & (albedo @ GREY > MIN_ALBEDO)
    assert m.sum() > 5000
    d = np.array([0.5, -0.4, -0.77])
    d /= np.linalg.norm(d)
    want, _, _ = scene([Light(direction=d, ambient=0.3, diffuse=0.7)])
    got = shade(albedo, normals, d, np.array([[0.3, 0.7]] * 3, np.float32))
    diff = np.abs(got - want[0])[m]
    assert float(diff.mean()) < 1e-4 and float(np.percentile(diff, 99)) < 1e-3, (diff.mean(), np.percentile(diff, 99))


def test_the_fit_recovers_a_light_and_a_colour_balance(scene):
    """An 'image' rendered under a known light, with per-channel gains (1.15, 0.95, 0.8) and noise of 2% of
    full scale. Measured: direction 1.8 degrees off (bar 5; the spiral's spacing is ~6), gains within 0.02
    (bar 0.03), the fitted render 0.016 from the image (the noise's own mean |value|; bar 0.018) where the
    fixed light is 0.14 off (bar: 5x the fit's)."""
    (albedo,), (mask,), (normals,) = scene([ALBEDO_LIGHT])
    d0 = np.array([-0.6, 0.3, -0.74])
    d0 /= np.linalg.norm(d0)
    lit, _, _ = scene([Light(direction=d0, ambient=0.25, diffuse=0.75)])
    gain = np.array([1.15, 0.95, 0.8], np.float32)
    rng = np.random.default_rng(0)
    image = np.clip(lit[0] * gain + rng.normal(0, 0.02, lit[0].shape), 0, 1).astype(np.float32)
    ok = mask & (albedo @ GREY > MIN_ALBEDO)
    d, g = fit_light(albedo, normals, ok, mask, image)
    assert np.degrees(np.arccos(np.clip(d @ d0, -1, 1))) < 5.0
    assert np.allclose(g[:, 0], 0.25 * gain, atol=0.03) and np.allclose(g[:, 1], 0.75 * gain, atol=0.03), g
    fitted = fitted_render(albedo, normals, mask, image)
    fixed, _, _ = scene([Light()])
    err_fit = float(np.abs(fitted - image)[ok].mean())
    err_fixed = float(np.abs(fixed[0] - image)[ok].mean())
    assert err_fit < 0.018 and err_fixed > 5 * err_fit, (err_fit, err_fixed)
    assert float(np.abs(fitted[~mask]).max()) == 0.0


def test_too_few_pixels_is_no_fit():
    """Fewer than 30 usable pixels (a sliver of a silhouette) -> None, for the caller to keep its fixed light."""
    S = 64
    albedo = np.full((S, S, 3), 0.5, np.float32)
    normals = np.zeros((S, S, 3), np.float32)
    normals[..., 2] = -1.0
    mask = np.zeros((S, S), bool)
    mask[10:14, 10:14] = True
    assert fitted_render(albedo, normals, mask, np.zeros((S, S, 3), np.float32)) is None

"""scflow.crop: box, M / K_crop consistency, image sampling against pixel-centre closed forms and OpenCV."""

import cv2
import numpy as np
import pytest
import torch

from scflow import geometry as G
from scflow.crop import CropTransform, box_to_matrix, crop_images, crop_transform, map_points, unmap_points


def _setup(B=2, dtype=torch.float64):
    g = torch.Generator().manual_seed(0)
    pts = torch.randn(B, 500, 3, generator=g, dtype=dtype) * torch.tensor([40.0, 25.0, 30.0], dtype=dtype)
    R = G.random_rotation(B, g, dtype=dtype)
    T = G.make_pose(R, torch.tensor([[20.0, -15.0, 700.0], [-60.0, 30.0, 900.0]], dtype=dtype)[:B])
    K = torch.tensor([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]], dtype=dtype).expand(B, 3, 3).clone()
    return pts, T, K


def test_box_is_square_scaled_tight_box():
    pts, T, K = _setup()
    ct = crop_transform(pts, T, K, 256, scale=1.1)
    assert isinstance(ct, CropTransform) and ct.size == 256
    uv = G.project(G.transform_points(T, pts), K)
    lo, hi = uv.amin(1), uv.amax(1)
    side = (hi - lo).amax(-1) * 1.1
    c = (lo + hi) / 2
    ref = torch.cat([c - side[:, None] / 2, c + side[:, None] / 2], -1)
    assert torch.allclose(ct.box, ref, atol=1e-9)
    # box edges map to the crop's outer pixel edges -0.5 and S-0.5
    corners = torch.stack([ct.box[:, :2], ct.box[:, 2:]], 1)
    assert torch.allclose(
        map_points(corners, ct.M), torch.tensor([[-0.5, -0.5], [255.5, 255.5]], dtype=torch.float64).expand(2, 2, 2)
    )
    # per-item scale
    ct2 = crop_transform(pts, T, K, 128, scale=torch.tensor([1.0, 1.25], dtype=torch.float64))
    w = ct2.box[:, 2] - ct2.box[:, 0]
    assert torch.allclose(w, (hi - lo).amax(-1) * torch.tensor([1.0, 1.25], dtype=torch.float64))


def test_K_crop_projection_equals_mapped_projection_and_round_trip():
    pts, T, K = _setup()
    ct = crop_transform(pts, T, K, 256, scale=1.2)
    Xc = G.transform_points(T, pts)
    assert torch.allclose(map_points(G.project(Xc, K), ct.M), G.project(Xc, ct.K_crop), atol=1e-9)
    uv = torch.rand(2, 50, 2, dtype=torch.float64) * 600
    assert torch.allclose(unmap_points(map_points(uv, ct.M), ct.M), uv, atol=1e-9)
    # all projected points land inside the crop
    uvc = G.project(Xc, ct.K_crop)
    assert uvc.min() >= -0.5 and uvc.max() <= 255.5


def test_degenerate_points_give_finite_transform():
    K = torch.eye(3)[None] * torch.tensor([500.0, 500.0, 1.0])[:, None]
    T = G.make_pose(torch.eye(3)[None], torch.tensor([[0.0, 0.0, 500.0]]))
    ct = crop_transform(torch.zeros(1, 10, 3), T, K, 64)
    assert torch.isfinite(ct.M).all() and (ct.box[:, 2] - ct.box[:, 0]).item() == pytest.approx(2.0)


def test_marked_pixel_lands_where_map_points_says():
    H, W, S = 60, 80, 32
    img = torch.zeros(1, 1, H, W)
    v, u = 37, 51
    img[0, 0, v, u] = 1.0
    # unit scale, integer offset: exact sampling
    M = box_to_matrix(torch.tensor([[30.5, 20.5, 30.5 + S, 20.5 + S]]), S)
    uc, vc = map_points(torch.tensor([[[float(u), float(v)]]]), M)[0, 0].tolist()
    assert (uc, vc) == (20.0, 16.0)
    for mode in ("bilinear", "nearest"):
        out = crop_images(img, M, S, pad=0.0, mode=mode)
        assert out[0, 0, 16, 20] == 1.0 and out.sum() == 1.0
    # 2x upsampling with a fractional offset: the bilinear tent's centroid is the mapped point
    M2 = box_to_matrix(torch.tensor([[43.3, 29.9, 43.3 + 16, 29.9 + 16]], dtype=torch.float64), S)
    out = crop_images(img.double(), M2, S, pad=0.0)[0, 0]
    g = G.pixel_grid(S, S, dtype=torch.float64)
    centroid = (g * out[..., None]).sum((0, 1)) / out.sum()
    target = map_points(torch.tensor([[[float(u), float(v)]]], dtype=torch.float64), M2)[0, 0]
    assert torch.allclose(centroid, target, atol=1e-6)
    i, j = divmod(int(out.argmax()), S)
    assert abs(j - target[0]) <= 0.5 + 1e-9 and abs(i - target[1]) <= 0.5 + 1e-9


def test_matches_opencv_warp_affine_and_padding():
    H, W, S = 48, 64, 40
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    img = np.stack([np.sin(xx / 7) * 0.4 + 0.5, np.cos(yy / 5) * 0.4 + 0.5, (xx + yy) / (H + W)], -1)
    # box partly outside the image (left and top)
    M = box_to_matrix(torch.tensor([[-10.0, -6.0, 40.0, 44.0]]), S)
    out = crop_images(torch.from_numpy(img).permute(2, 0, 1)[None], M, S, pad=0.5)[0].permute(1, 2, 0).numpy()
    ref = cv2.warpAffine(
        img,
        M[0, :2].numpy().astype(np.float64),
        (S, S),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=(0.5, 0.5, 0.5),
    )
    src = unmap_points(G.pixel_grid(S, S).reshape(1, -1, 2), M)[0].reshape(S, S, 2).numpy()
    inside = (src[..., 0] >= 0) & (src[..., 0] <= W - 1) & (src[..., 1] >= 0) & (src[..., 1] <= H - 1)
    outside = (src[..., 0] < -1) | (src[..., 1] < -1)
    assert inside.sum() > 500 and outside.sum() > 100
    assert np.abs(out[inside] - ref[inside]).max() < 0.02  # cv2 uses 5-bit fixed-point weights
    assert np.allclose(out[outside], 0.5)


def test_nearest_masks_and_depth_keep_dtype_and_pad():
    H, W, S = 30, 40, 20
    mask = torch.zeros(2, H, W, dtype=torch.bool)
    mask[:, 10:20, 15:25] = True
    depth = mask.float() * 700.0
    M = box_to_matrix(torch.tensor([[9.5, 4.5, 29.5, 24.5], [-10.5, -10.5, 9.5, 9.5]]), S)
    m = crop_images(mask, M, S, mode="nearest")
    assert m.dtype == torch.bool and m.shape == (2, S, S)
    src = unmap_points(G.pixel_grid(S, S).reshape(1, -1, 2).expand(2, -1, -1), M).reshape(2, S, S, 2)
    u, v = src[..., 0].round().long(), src[..., 1].round().long()
    ok = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    ref = torch.zeros(2, S, S, dtype=torch.bool)
    b = torch.arange(2)[:, None, None].expand(2, S, S)
    ref[ok] = mask[b[ok], v[ok], u[ok]]
    assert torch.equal(m, ref) and m[0].sum() == 100 and not m[1].any()
    d = crop_images(depth, M, S, pad=0.0, mode="nearest")
    assert torch.equal(d, ref.float() * 700.0)
    with pytest.raises(ValueError):
        crop_images(depth, M, S, mode="bicubic")


def test_render_in_crop_equals_crop_of_render():
    """A synthetic 'render' (analytic disc of a projected sphere) drawn with K_crop equals cropping the
    full-image drawing with M: the K_crop / M / sampling conventions agree."""
    H, W, S = 120, 160, 64
    K = torch.tensor([[[300.0, 0, 80.0], [0, 300.0, 60.0], [0, 0, 1]]], dtype=torch.float64)
    T = G.make_pose(torch.eye(3, dtype=torch.float64)[None], torch.tensor([[10.0, 5.0, 600.0]], dtype=torch.float64))
    ct = crop_transform(torch.randn(1, 300, 3, dtype=torch.float64) * 30, T, K, S, scale=1.3)

    def disc(Kx, h, w):
        c = G.project(T[:, None, :3, 3], Kx)[0, 0]
        px_per_mm = Kx[0, 0, 0] / 600.0
        g = G.pixel_grid(h, w, dtype=torch.float64)
        # edge softness fixed in metric units so both drawings are samples of one continuous picture
        return torch.sigmoid((20.0 - (g - c).norm(dim=-1) / px_per_mm) * 0.4)[None, None]

    full = disc(K, H, W)
    assert torch.allclose(crop_images(full, ct.M, S, pad=0.0), disc(ct.K_crop, S, S), atol=0.02)

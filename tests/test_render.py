"""Renderer backends against each other, an independent float64 ray cast and closed forms."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch
import trimesh

from scflow.errors import InputError, RenderError
from scflow.mesh import Mesh
from scflow.render import Light, RenderOutput, create_renderer
from scflow.render import gl as gl_mod

BACKENDS = ["gl", "torch"]


def _mesh(tm: trimesh.Trimesh, **kw) -> Mesh:
    return Mesh(
        vertices=np.asarray(tm.vertices, np.float32),
        faces=np.asarray(tm.faces, np.int64),
        normals=np.asarray(tm.vertex_normals, np.float32),
        **kw,
    )


def _rot(axis_angle) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(axis_angle).as_matrix()


def _pose(R, t) -> torch.Tensor:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return torch.tensor(T, dtype=torch.float32)


K0 = torch.tensor([[300.0, 0.0, 61.3], [0.0, 310.0, 47.8], [0.0, 0.0, 1.0]])
SIZE = (96, 128)
SPHERE = trimesh.creation.icosphere(subdivisions=2, radius=40.0)
BOX = trimesh.creation.box(extents=(60.0, 40.0, 20.0))
BOX.unmerge_vertices()  # flat faces: each face gets its own vertices, vertex normals = face normals
POSES = [
    _pose(np.eye(3), (0.0, 0.0, 400.0)),
    _pose(_rot([0.3, -0.5, 0.2]), (12.0, -7.0, 380.0)),
    _pose(_rot([-1.2, 0.4, 2.0]), (-20.0, 10.0, 450.0)),
]


def quadrant_quad() -> Mesh:
    """A 100 x 100 mm square in the model z = 0 plane facing a camera at identity rotation, textured with
    four quadrants (image top-left red, top-right blue, bottom-left green, bottom-right white)."""
    v = np.array([[-50, -50, 0], [50, -50, 0], [50, 50, 0], [-50, 50, 0]], np.float32)  # y down = image down
    faces = np.array([[0, 2, 1], [0, 3, 2]], np.int64)
    uv = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], np.float32)  # OBJ: v = 1 is the top image row
    tex = np.zeros((8, 8, 3), np.uint8)
    tex[:4, :4] = (255, 0, 0)
    tex[:4, 4:] = (0, 0, 255)
    tex[4:, :4] = (0, 255, 0)
    tex[4:, 4:] = (255, 255, 255)
    n = np.tile(np.float32([0, 0, -1]), (4, 1))
    return Mesh(vertices=v, faces=faces, normals=n, uv=uv, texture=tex, name="quad")


def raycast(tm: trimesh.Trimesh, T: torch.Tensor, K: torch.Tensor, size) -> np.ndarray:
    """Independent float64 Moller-Trumbore depth (H,W) at pixel centres u=j, v=i (0 = miss)."""
    H, W = size
    Tn, Kn = T.double().numpy(), K.double().numpy()
    tri = (np.asarray(tm.vertices) @ Tn[:3, :3].T + Tn[:3, 3])[np.asarray(tm.faces)]  # (F,3,3)
    jj, ii = np.meshgrid(np.arange(W), np.arange(H))
    d = np.stack([jj.ravel(), ii.ravel(), np.ones(H * W)], 1) @ np.linalg.inv(Kn).T  # (R,3), d_z = 1
    e1, e2, a = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], tri[:, 0]
    best = np.full(H * W, np.inf)
    for s in range(0, H * W, 1024):
        dr = d[s : s + 1024, None, :]
        p = np.cross(dr, e2[None])
        det = (p * e1[None]).sum(-1)
        inv = 1.0 / np.where(np.abs(det) < 1e-12, np.nan, det)
        tv = -a[None]
        bu = (tv * p).sum(-1) * inv
        q = np.cross(tv, e1[None])
        bv = (dr * q).sum(-1) * inv
        tt = (e2[None] * q).sum(-1) * inv
        hit = (bu >= 0) & (bv >= 0) & (bu + bv <= 1) & (tt > 0)
        best[s : s + 1024] = np.where(hit, tt, np.inf).min(1)  # t along d with d_z = 1 is the depth
    return np.where(np.isfinite(best), best, 0.0).reshape(H, W)


def iou(a, b) -> float:
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    return float((a & b).sum() / max(1, (a | b).sum()))


def depth_agreement(d1, d2, tol=0.01) -> float:
    """IoU of two depth maps where a pixel both mark only counts as shared when |d1 - d2| < tol.

    GL snaps vertices to 1/256 px, so a pixel centre within ~0.005 px of a silhouette sliver (a face seen
    edge-on, whose depth changes by mm per 0.01 px) can take the neighbour face's depth: such pixels are
    counted against the same 0.1% budget as mask differences.
    """
    d1, d2 = np.asarray(d1, np.float64), np.asarray(d2, np.float64)
    a, b = d1 > 0, d2 > 0
    good = a & b & (np.abs(d1 - d2) < tol)
    return float(good.sum() / max(1, (a | b).sum()))


@pytest.fixture(scope="module")
def renderers():
    out = {}
    for be in BACKENDS:
        r = create_renderer(be)
        r.add_mesh(1, _mesh(SPHERE, colors=None))
        r.add_mesh(2, _mesh(BOX, colors=np.tile(np.float32([0.2, 0.5, 0.9]), (len(BOX.vertices), 1))))
        r.add_mesh(3, quadrant_quad())
        out[be] = r
    return out


@pytest.mark.parametrize("be", BACKENDS)
def test_outputs_types_shapes(renderers, be):
    o = renderers[be].render([1, 2], torch.stack(POSES[:2]), K0.expand(2, 3, 3), SIZE)
    assert isinstance(o, RenderOutput)
    assert o.rgb.shape == (2, 96, 128, 3) and o.xyz.shape == (2, 96, 128, 3)
    assert o.depth.shape == (2, 96, 128) and o.mask.shape == (2, 96, 128)
    assert o.rgb.dtype == o.depth.dtype == o.xyz.dtype == torch.float32 and o.mask.dtype == torch.bool
    assert torch.equal(o.mask, o.depth > 0)
    bg = ~o.mask
    assert (o.rgb[bg] == 0).all() and (o.xyz[bg] == 0).all() and (o.depth[bg] == 0).all()
    assert renderers[be].meshes[1].cull == 1 and renderers[be].meshes[3].cull == 0  # closed / open


@pytest.mark.parametrize("be", BACKENDS)
def test_without_xyz_gives_the_same_rgb_and_depth(renderers, be):
    """xyz=False (the pipeline's call: one GL target instead of two) changes nothing else, in either order."""
    args = ([1, 2, 3], torch.stack(POSES[:3]), K0.expand(3, 3, 3), SIZE)
    lean = renderers[be].render(*args, xyz=False)
    full = renderers[be].render(*args)
    again = renderers[be].render(*args, xyz=False)
    assert lean.xyz is None and full.xyz is not None
    for o in (lean, again):
        assert torch.equal(o.rgb, full.rgb) and torch.equal(o.depth, full.depth) and torch.equal(o.mask, full.mask)


@pytest.mark.parametrize("mesh_id,tm", [(1, SPHERE), (2, BOX)])
def test_backends_match_raycast(renderers, mesh_id, tm):
    for T in POSES:
        ref = raycast(tm, T, K0, SIZE)
        outs = {be: renderers[be].render([mesh_id], T[None], K0[None], SIZE) for be in BACKENDS}
        for be, o in outs.items():
            m, d = o.mask[0].numpy(), o.depth[0].numpy()
            assert iou(m, ref > 0) >= 0.999, be
            assert depth_agreement(d, ref) >= 0.999, be
            both = m & (ref > 0)
            assert np.abs(d[both] - ref[both]).max() < (0.01 if be == "torch" else 2.0), be
        a, b = outs["gl"], outs["torch"]
        assert iou(a.mask[0], b.mask[0]) >= 0.999
        assert depth_agreement(a.depth[0], b.depth[0]) >= 0.999


@pytest.mark.parametrize("be", BACKENDS)
def test_box_closed_form(renderers, be):
    """Face-on box: front face at z = 400 - 10, a rectangle of known pixel extent, xyz on the plane z=-10."""
    o = renderers[be].render([2], POSES[0][None], K0[None], SIZE)
    z = 390.0
    u0, u1 = 61.3 + 300.0 * -30 / z, 61.3 + 300.0 * 30 / z
    v0, v1 = 47.8 + 310.0 * -20 / z, 47.8 + 310.0 * 20 / z
    jj, ii = np.meshgrid(np.arange(128), np.arange(96))
    want = (jj >= u0) & (jj <= u1) & (ii >= v0) & (ii <= v1)
    m = o.mask[0].numpy()
    assert np.array_equal(m, want)
    assert np.abs(o.depth[0].numpy()[m] - z).max() < 0.01
    xyz = o.xyz[0].numpy()[m]
    assert np.abs(xyz[:, 2] + 10.0).max() < 0.01
    assert np.abs(xyz[:, 0] - (jj[m] - 61.3) * z / 300.0).max() < 0.01
    # vertex colour, face normal -z towards the default light (from the camera): ambient + diffuse = 1
    assert np.allclose(o.rgb[0].numpy()[m], [0.2, 0.5, 0.9], atol=1e-4)


@pytest.mark.parametrize("be", BACKENDS)
def test_xyz_is_backprojected_depth(renderers, be):
    T = torch.stack(POSES)
    o = renderers[be].render([1, 2, 1], T, K0.expand(3, 3, 3), SIZE)
    jj, ii = np.meshgrid(np.arange(128), np.arange(96))
    pix = np.stack([jj, ii, np.ones_like(jj)], -1).astype(np.float64)
    for b in range(3):
        Xc = (pix @ np.linalg.inv(K0.double().numpy()).T) * o.depth[b].double().numpy()[..., None]
        R, t = T[b, :3, :3].double().numpy(), T[b, :3, 3].double().numpy()
        Xm = (Xc - t) @ R  # R^T (Xc - t)
        m = o.mask[b].numpy()
        assert np.abs(Xm[m] - o.xyz[b].double().numpy()[m]).max() < 0.01


@pytest.mark.parametrize("be", BACKENDS)
def test_normals_target_is_the_sphere_radial_direction(renderers, be):
    """normals=True: unit camera-frame normals on the silhouette, 0 off it; on the sphere within 0.05 of the
    radial direction (interpolated vertex normals of 320 faces), facing the camera (n_z < 0) on most of it;
    the other outputs are those of the same render without the target, xyz included."""
    T = torch.stack([POSES[1], POSES[0]])
    o = renderers[be].render([1, 2], T, K0.expand(2, 3, 3), SIZE, normals=True)
    ref = renderers[be].render([1, 2], T, K0.expand(2, 3, 3), SIZE)
    assert o.normals.shape == (2, *SIZE, 3) and o.normals.dtype == torch.float32
    assert torch.equal(o.rgb, ref.rgb) and torch.equal(o.depth, ref.depth) and torch.equal(o.xyz, ref.xyz)
    m = o.mask[0]
    radial = torch.nn.functional.normalize(o.xyz[0][m] @ T[0, :3, :3].T, dim=1)
    n = o.normals[0][m]
    assert torch.allclose(n.norm(dim=1), torch.ones(len(n)), atol=1e-5)
    assert float((n - radial).norm(dim=1).max()) < 0.05
    assert float((n[:, 2] < 0).double().mean()) > 0.95
    assert float(o.normals[~o.mask].abs().max()) == 0.0


@pytest.mark.parametrize("be", BACKENDS)
def test_lambert_shading_grey_sphere(renderers, be):
    T = POSES[1]
    light = Light(direction=(0.3, -0.4, -1.0), ambient=0.3, diffuse=0.5)
    o = renderers[be].render([1], T[None], K0[None], SIZE, light=light)
    m = o.mask[0]
    n = o.xyz[0][m] @ T[:3, :3].T  # radial model direction in the camera frame
    n = n / n.norm(dim=1, keepdim=True)
    ld = torch.tensor(light.direction) / torch.tensor(light.direction).norm()
    want = 0.7 * (0.3 + 0.5 * (n @ ld).clamp_min(0))
    # interpolated vertex normals of a 320-face sphere deviate a little from the radial direction
    assert (o.rgb[0][m][:, 0] - want).abs().max() < 0.04
    assert torch.allclose(o.rgb[0][m][:, 0], o.rgb[0][m][:, 2])
    back = renderers[be].render([1], T[None], K0[None], SIZE, light=Light(direction=(0, 0, 1), ambient=0.4))
    facing = n[:, 2] < -0.2  # light behind the object: ambient only, except at the silhouette
    assert facing.sum() > 0.8 * m.sum()
    assert (back.rgb[0][m][facing] - 0.7 * 0.4).abs().max() < 1e-5


@pytest.mark.parametrize("be", BACKENDS)
def test_texture_quadrants_land_where_expected(renderers, be):
    T = _pose(np.eye(3), (0.0, 0.0, 500.0))
    K = torch.tensor([[400.0, 0, 63.5], [0, 400.0, 47.5], [0, 0, 1]])
    o = renderers[be].render([3], T[None], K[None], SIZE)
    rgb = o.rgb[0].numpy()
    # the quad spans +-40 px around (63.5, 47.5); sample well inside each quadrant
    assert np.allclose(rgb[20, 36], [1, 0, 0], atol=1e-3)  # top-left red
    assert np.allclose(rgb[20, 90], [0, 0, 1], atol=1e-3)  # top-right blue
    assert np.allclose(rgb[75, 36], [0, 1, 0], atol=1e-3)  # bottom-left green
    assert np.allclose(rgb[75, 90], [1, 1, 1], atol=1e-3)  # bottom-right white
    # the open quad is not culled: seen from behind it still covers the same pixels (mirrored texture)
    Tb = _pose(_rot([0, np.pi, 0]), (0.0, 0.0, 500.0))
    ob = renderers[be].render([3], Tb[None], K[None], SIZE)
    assert iou(ob.mask[0], o.mask[0]) > 0.99
    assert np.allclose(ob.rgb[0].numpy()[20, 36], [0, 0, 1.0 * 0.4], atol=1e-3)  # back side: ambient


def test_texture_rgb_agrees_between_backends(renderers):
    Ts = torch.stack([_pose(_rot([0.4, 0.3, 0.1]), (5.0, 3.0, 520.0)), POSES[1], POSES[2]])
    outs = [renderers[be].render([3, 1, 2], Ts, K0.expand(3, 3, 3), SIZE) for be in BACKENDS]
    both = outs[0].mask & outs[1].mask
    assert iou(outs[0].mask, outs[1].mask) >= 0.999
    diff = (outs[0].rgb - outs[1].rgb)[both].abs()
    assert diff.mean() < 2e-3 and torch.quantile(diff.flatten(), 0.99) < 0.02


@pytest.mark.parametrize("be", BACKENDS)
def test_batch_equals_one_by_one_and_chunking(renderers, be, monkeypatch):
    rng = np.random.default_rng(0)
    ids = [1, 3, 2, 1, 2, 3, 1]
    T = torch.stack([_pose(_rot(rng.normal(size=3)), (rng.uniform(-20, 20), rng.uniform(-20, 20), 450.0)) for _ in ids])
    K = K0.expand(len(ids), 3, 3)
    r = renderers[be]
    batch = r.render(ids, T, K, SIZE)
    if be == "gl":
        monkeypatch.setattr(gl_mod, "MAX_TILE_PIXELS", 3 * 96 * 128)  # 3 tiles per framebuffer
    else:
        monkeypatch.setattr(r, "max_candidates", 500)
    chunked = r.render(ids, T, K, SIZE)
    for b, o in enumerate(ids):
        one = r.render([o], T[b : b + 1], K[:1], SIZE)
        for other in (batch, chunked):
            assert torch.equal(one.mask[0], other.mask[b])
            assert (one.depth[0] - other.depth[b]).abs().max() < 1e-4
            assert (one.xyz[0] - other.xyz[b]).abs().max() < 1e-3
            assert (one.rgb[0] - other.rgb[b]).abs().max() < 1e-3


@pytest.mark.parametrize("be", BACKENDS)
def test_culling_does_not_change_closed_mesh(renderers, be):
    r = create_renderer(be)
    r.add_mesh(2, _mesh(BOX), cull=False)
    a = r.render([2], POSES[2][None], K0[None], SIZE)
    b = renderers[be].render([2], POSES[2][None], K0[None], SIZE)
    assert torch.equal(a.mask, b.mask) and (a.depth - b.depth).abs().max() < 1e-4


@pytest.mark.parametrize("be", BACKENDS)
def test_bad_inputs_raise_typed_errors(renderers, be):
    r = renderers[be]
    with pytest.raises(InputError, match="unknown obj_id 9"):
        r.render([9], POSES[0][None], K0[None], SIZE)
    with pytest.raises(InputError, match="poses"):
        r.render([1, 1], POSES[0][None], K0[None].expand(2, 3, 3), SIZE)
    with pytest.raises(InputError, match="light"):
        r.render([1], POSES[0][None], K0[None], SIZE, light=[Light(), Light()])
    with pytest.raises(InputError, match="size"):
        r.render([1], POSES[0][None], K0[None], (0, 10))
    with pytest.raises(RenderError):
        create_renderer("vulkan")


def test_fork_safe_context_creation():
    """A renderer built (not used) in the parent renders in a fork child; after the parent has a context,
    a fork child gets a RenderError instead of hanging, and backend='auto' falls back to torch there."""
    script = textwrap.dedent(
        """
        import multiprocessing as mp, warnings, numpy as np, torch, trimesh
        from scflow.mesh import Mesh
        from scflow.render import create_renderer
        tm = trimesh.creation.icosphere(subdivisions=2, radius=40.0)
        mesh = Mesh(vertices=tm.vertices.astype(np.float32), faces=tm.faces.astype(np.int64))
        K = torch.tensor([[300.0, 0, 31.7], [0, 300.0, 32.2], [0, 0, 1]]); T = torch.eye(4); T[2, 3] = 400
        r = create_renderer("gl"); r.add_mesh(1, mesh)
        def child(q, backend):
            try:
                rr = r if backend is None else create_renderer(backend)
                rr.add_mesh(1, mesh)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    q.put(int(rr.render([1], T, K, (64, 64)).mask.sum()))
            except Exception as e:
                q.put(type(e).__name__)
        def run(backend):
            ctx = mp.get_context("fork"); q = ctx.Queue()
            p = ctx.Process(target=child, args=(q, backend)); p.start(); p.join(25)
            if p.is_alive():
                p.kill(); return "hang"
            return q.get(timeout=5)
        first = run(None)
        parent = int(r.render([1], T, K, (64, 64)).mask.sum())
        print(first, parent, run("gl"), run("auto"))
        """
    )
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=55)
    assert res.returncode == 0, res.stderr[-2000:]
    first, parent, gl_after, auto_after = res.stdout.split()
    assert int(parent) > 500 and first == parent
    assert gl_after == "RenderError"
    assert abs(int(auto_after) - int(parent)) <= 3  # the torch fallback: same mask up to edge pixels


def test_two_gl_renderers_in_one_process_do_not_interfere():
    """Refine-then-evaluate keeps two GL renderers alive; each must draw into its own context."""
    import trimesh

    from scflow.geometry import make_pose
    from scflow.mesh import Mesh
    from scflow.render.gl import GLRenderer

    def as_mesh(tm):
        return Mesh(vertices=np.asarray(tm.vertices, np.float32), faces=np.asarray(tm.faces, np.int64))

    K = torch.tensor([[[500.0, 0, 64], [0, 500.0, 64], [0, 0, 1]]])
    T1 = make_pose(torch.eye(3)[None], torch.tensor([[0.0, 0.0, 400.0]]))
    T2 = make_pose(torch.eye(3)[None], torch.tensor([[20.0, 0.0, 900.0]]))
    r1, r2 = GLRenderer(), GLRenderer()
    r1.add_mesh(1, as_mesh(trimesh.creation.box((60.0, 60.0, 60.0))))
    a1 = r1.render([1], T1, K, (128, 128)).depth
    r2.add_mesh(2, as_mesh(trimesh.creation.icosphere(3, 50.0)))
    r2.add_mesh(3, as_mesh(trimesh.creation.box((10.0, 10.0, 10.0))))
    b2 = r2.render([3, 2], T2.repeat(2, 1, 1), K.repeat(2, 1, 1), (96, 96)).depth
    a1_again = r1.render([1], T1, K, (128, 128)).depth
    assert torch.equal(a1, a1_again)
    assert abs(float(a1[a1 > 0].min()) - 370.0) < 0.05  # front face of the box at z = 400 - 30
    assert abs(float(b2[1][b2[1] > 0].min()) - 850.0) < 0.5  # sphere front at 900 - 50

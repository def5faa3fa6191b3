"""The renderer interface shared by every backend, plus the input checks and mesh preparation they share.

Conventions (docs/architecture.md): poses map model -> camera in mm, OpenCV camera, pixel (row i, col j)
samples the continuous image point (u=j, v=i). Outputs are float32 torch tensors on the renderer's
device: rgb (B,H,W,3) in [0,1], depth (B,H,W) camera z in mm (0 = background), mask (B,H,W) bool,
xyz (B,H,W,3) model-frame mm (0 = background).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, Sequence, runtime_checkable

import numpy as np
import torch

from ..errors import InputError, RenderError

GREY = 0.7  # colour of meshes with neither texture nor vertex colours
MIN_NEAR_MM = 1.0


@dataclass
class RenderOutput:
    """rgb (B,H,W,3) float32 [0,1]; depth (B,H,W) float32 mm; mask (B,H,W) bool; xyz (B,H,W,3) float32 mm,
    or None when render(..., xyz=False) was asked (the pipeline back-projects depth instead); normals
    (B,H,W,3) float32 unit camera-frame normals (the interpolated vertex normals the shading uses, 0 off the
    silhouette) when render(..., normals=True) was asked, else None."""

    rgb: torch.Tensor
    depth: torch.Tensor
    mask: torch.Tensor
    xyz: torch.Tensor | None
    normals: torch.Tensor | None = None


@dataclass
class Light:
    """A directional light in the camera frame.

    `direction` (3,) points from the surface towards the light; the default (0,0,-1) lights from the
    camera, so surfaces facing the camera get ambient + diffuse.
    """

    direction: tuple[float, float, float] | np.ndarray = (0.0, 0.0, -1.0)
    ambient: float = 0.4
    diffuse: float = 0.6


@runtime_checkable
class Renderer(Protocol):
    def add_mesh(self, obj_id: int, mesh) -> None: ...

    def render(
        self,
        obj_ids: Sequence[int],
        poses: torch.Tensor,
        K: torch.Tensor,
        size: tuple[int, int],
        light: Light | list[Light] | None = None,
        xyz: bool = True,
        normals: bool = False,
    ) -> RenderOutput: ...


@dataclass
class MeshArrays:
    """A mesh reduced to what a rasteriser needs (numpy, float32 / int64).

    vertices (V,3), faces (F,3), normals (V,3) unit, colors (V,3) in [0,1] (grey when the mesh has none),
    uv (V,2) or None, texture (H,W,3) float32 in [0,1] top row first or None, radius: max |vertex|
    (bounds camera z to t_z +- radius for any rotation), cull: +1 closed and outward-oriented,
    -1 closed and inward-oriented (back faces culled either way), 0 open or culling disabled.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    colors: np.ndarray
    uv: np.ndarray | None
    texture: np.ndarray | None
    radius: float
    cull: int
    extra: dict = field(default_factory=dict)


def closed_orientation(vertices: np.ndarray, faces: np.ndarray) -> int:
    """+1 for a closed outward-oriented mesh, -1 for closed inward, 0 when not closed (no culling).

    Vertices are merged by position first so that UV/normal seams do not make a closed surface look open.
    """
    import trimesh

    try:
        tm = trimesh.Trimesh(vertices=np.asarray(vertices, np.float64), faces=np.asarray(faces), process=True)
        if not (tm.is_watertight and tm.is_winding_consistent):
            return 0
        vol = float(tm.volume)
    except Exception:
        return 0
    if not np.isfinite(vol) or vol == 0.0:
        return 0
    return 1 if vol > 0 else -1


def prepare_mesh(obj_id: int, mesh, cull: bool | None = None) -> MeshArrays:
    """Validate a `scflow.mesh.Mesh` and convert it to `MeshArrays`; raises MeshError on unusable data.

    cull: None = decide from the mesh (closed -> cull), False = never cull, True = cull if closed.
    """
    from ..errors import MeshError

    where = f"mesh {obj_id}" + (f" ({mesh.name})" if getattr(mesh, "name", "") else "")
    v = np.asarray(mesh.vertices, dtype=np.float32)
    f = np.asarray(mesh.faces)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise MeshError(where, f"vertices must be (V,3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise MeshError(where, f"faces must be (F,3) triangles, got {f.shape}")
    if not np.isfinite(v).all():
        raise MeshError(where, "vertices contain NaN or inf")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= len(v):
        raise MeshError(where, f"face index out of range [0, {len(v)})")
    n = None if mesh.normals is None else np.asarray(mesh.normals, dtype=np.float32)
    if n is None or n.shape != v.shape or not np.isfinite(n).all():
        from scflow.mesh import vertex_normals

        n = vertex_normals(v, f)
    else:
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        n = np.where(norm > 0, n / np.maximum(norm, 1e-30), np.float32([0, 0, 1])).astype(np.float32)
    if mesh.colors is not None:
        c = np.asarray(mesh.colors)
        c = c.astype(np.float32) / 255.0 if c.dtype == np.uint8 else c.astype(np.float32)
        if c.shape[0] != len(v) or c.shape[1] < 3:
            raise MeshError(where, f"colors must be (V,3) for V={len(v)}, got {c.shape}")
        c = np.clip(c[:, :3], 0.0, 1.0)
    else:
        c = np.full((len(v), 3), GREY, dtype=np.float32)
    uv, tex = None, None
    if getattr(mesh, "uv", None) is not None and getattr(mesh, "texture", None) is not None:
        uv = np.asarray(mesh.uv, dtype=np.float32)
        if uv.shape != (len(v), 2) or not np.isfinite(uv).all():
            raise MeshError(where, f"uv must be finite (V,2) for V={len(v)}, got {uv.shape}")
        t = np.asarray(mesh.texture)
        if t.ndim == 2:
            t = np.repeat(t[:, :, None], 3, axis=2)
        if t.ndim != 3 or t.shape[2] < 3 or t.shape[0] == 0 or t.shape[1] == 0:
            raise MeshError(where, f"texture must be (H,W,3), got {t.shape}")
        t = t[:, :, :3]
        tex = (t.astype(np.float32) / 255.0) if t.dtype == np.uint8 else t.astype(np.float32)
        tex = np.ascontiguousarray(np.clip(tex, 0.0, 1.0))
    radius = float(np.linalg.norm(v.astype(np.float64), axis=1).max())
    orient = closed_orientation(v, f) if cull is not False else 0
    return MeshArrays(v, f, n, c, uv, tex, radius, orient)


@dataclass
class Batch:
    """Checked render inputs: obj_ids list[int] (B), poses (B,4,4) float32, K (B,3,3) float32 (CPU),
    size (H,W), lights (B,3) unit directions, ambient (B,), diffuse (B,), near (B,), far (B,)."""

    obj_ids: list[int]
    poses: torch.Tensor
    K: torch.Tensor
    size: tuple[int, int]
    light_dir: torch.Tensor
    ambient: torch.Tensor
    diffuse: torch.Tensor
    near: torch.Tensor
    far: torch.Tensor


def resolve_lights(light: Light | list[Light] | None, B: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """-> directions (B,3) unit float32, ambient (B,), diffuse (B,)."""
    if light is None:
        lights = [Light()] * B
    elif isinstance(light, Light):
        lights = [light] * B
    else:
        lights = list(light)
        if len(lights) != B:
            raise InputError("render light", f"got {len(lights)} lights for a batch of {B}")
    d = torch.tensor(np.array([np.asarray(li.direction, dtype=np.float64) for li in lights]), dtype=torch.float64)
    if d.shape != (B, 3):
        raise InputError("render light", "direction must be a 3-vector")
    norm = d.norm(dim=1, keepdim=True)
    if not torch.isfinite(d).all() or (norm == 0).any():
        raise InputError("render light", "direction must be finite and non-zero")
    amb = torch.tensor([float(li.ambient) for li in lights], dtype=torch.float32)
    dif = torch.tensor([float(li.diffuse) for li in lights], dtype=torch.float32)
    return (d / norm).float(), amb, dif


def clip_planes(poses: torch.Tensor, radii: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-item near/far planes (B,) that enclose the whole object: camera z lies in t_z +- radius.

    Tight planes keep the GL z-buffer precise; both backends clip at the same `near`, so they agree even
    when the camera is inside the bounding sphere (near falls back to MIN_NEAR_MM).
    """
    tz = poses[:, 2, 3].double()
    r = radii.double()
    near = torch.clamp(0.9 * (tz - r), min=MIN_NEAR_MM)
    far = torch.maximum(1.1 * (tz + r) + 1.0, 2.0 * near)
    return near.float(), far.float()


def check_batch(obj_ids, poses, K, size, light, meshes: dict) -> Batch:
    """Validate render() arguments (raising InputError naming the field) and bring them to CPU float32."""
    ids = [int(o) for o in obj_ids]
    B = len(ids)
    if B == 0:
        raise InputError("render obj_ids", "empty batch")
    for o in ids:
        if o not in meshes:
            raise InputError("render obj_ids", f"unknown obj_id {o} (call add_mesh first; known: {sorted(meshes)})")
    poses = torch.as_tensor(poses).detach().to("cpu", torch.float32)
    K = torch.as_tensor(K).detach().to("cpu", torch.float32)
    if poses.ndim == 2:
        poses = poses.expand(B, 4, 4)
    if K.ndim == 2:
        K = K.expand(B, 3, 3)
    if poses.shape != (B, 4, 4):
        raise InputError("render poses", f"expected ({B},4,4), got {tuple(poses.shape)}")
    if K.shape != (B, 3, 3):
        raise InputError("render K", f"expected ({B},3,3), got {tuple(K.shape)}")
    if not torch.isfinite(poses).all():
        raise InputError("render poses", "contain NaN or inf")
    if not torch.isfinite(K).all() or (K[:, 0, 0] == 0).any() or (K[:, 1, 1] == 0).any():
        raise InputError("render K", "must be finite with non-zero fx, fy")
    if not torch.allclose(K[:, 2], torch.tensor([0.0, 0.0, 1.0]).expand(B, 3)):
        raise InputError("render K", "last row must be [0, 0, 1]")
    try:
        H, W = (int(size[0]), int(size[1]))
    except (TypeError, ValueError, IndexError):
        raise InputError("render size", f"expected (H, W), got {size!r}") from None
    if H <= 0 or W <= 0:
        raise InputError("render size", f"must be positive, got {(H, W)}")
    d, amb, dif = resolve_lights(light, B)
    radii = torch.tensor([meshes[o].radius for o in ids], dtype=torch.float64)
    near, far = clip_planes(poses, radii)
    return Batch(ids, poses.contiguous(), K.contiguous(), (H, W), d, amb, dif, near, far)


def create_renderer(backend: str = "auto", device: str | torch.device = "cpu") -> Renderer:
    """backend "gl" (moderngl + EGL), "torch" (pure-PyTorch z-buffer) or "auto".

    "auto" picks torch on a CUDA device (tensors stay on the GPU) and GL otherwise, falling back to the
    torch rasteriser if no GL context can be created at the first render. No GL context is created here
    (fork safety: DataLoader workers may fork after this call).
    """
    device = torch.device(device)
    if backend == "torch":
        from .torch_raster import TorchRenderer

        return TorchRenderer(device=device)
    if backend == "gl":
        from .gl import GLRenderer

        return GLRenderer(device=device)
    if backend == "auto":
        if device.type == "cuda":
            from .torch_raster import TorchRenderer

            return TorchRenderer(device=device)
        try:
            from .gl import GLRenderer
        except ImportError:
            from .torch_raster import TorchRenderer

            return TorchRenderer(device=device)
        return GLRenderer(device=device, fallback_to_torch=True)
    raise RenderError(f"unknown render backend {backend!r} (expected 'auto', 'gl' or 'torch')")

"""Meshes in millimetres: one `Mesh` type for every file format, loaded by `load_mesh` (PLY through `scflow.ply`,
other formats through trimesh) and checked by `validate_mesh` (units, faces, finite vertices). `load_ply_vertices`
(from `scflow.ply`, importable here) reads only a PLY's vertices, in float64 as stored, for the evaluation."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from scflow.errors import MeshError
from scflow.ply import load_ply_vertices, read_ply, write_ply

__all__ = ["Mesh", "load_mesh", "load_ply_vertices", "save_ply", "validate_mesh", "vertex_normals", "face_areas"]


@dataclass(eq=False)
class Mesh:
    """A triangle mesh in millimetres.

    vertices (V,3) float32 mm; faces (F,3) int64; normals (V,3) float32 unit vertex normals;
    colors (V,3) float32 in [0,1] or None; uv (V,2) float32 (v = 0 at the texture's bottom row) or None;
    texture (H,W,3) uint8, top row first, or None.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None = None
    colors: np.ndarray | None = None
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    name: str = ""
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def has_texture(self) -> bool:
        return self.uv is not None and self.texture is not None

    @property
    def bbox_min(self) -> np.ndarray:
        return self.vertices.min(axis=0).astype(np.float64)

    @property
    def bbox_size(self) -> np.ndarray:
        return (self.vertices.max(axis=0) - self.vertices.min(axis=0)).astype(np.float64)

    @cached_property
    def diameter(self) -> float:
        """Largest distance between two vertices (BOP's `calc_pts_diameter`), in mm.

        The farthest pair always lies on the convex hull, so large meshes are reduced to their hull
        vertices first: the result stays exact and costs O(H^2) instead of O(V^2).
        """
        pts = np.asarray(self.vertices, dtype=np.float64)
        if len(pts) > 2000:
            try:
                from scipy.spatial import ConvexHull

                pts = pts[ConvexHull(pts).vertices]
            except Exception:  # degenerate (flat) meshes: fall back to the exact chunked search
                pass
        return _exact_diameter(pts)

    def sample_points(self, n: int, seed: int = 0) -> np.ndarray:
        """(n,3) float32 points uniform on the surface (area-weighted), deterministic for a seed."""
        v = np.asarray(self.vertices, dtype=np.float64)
        f = np.asarray(self.faces)
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
        rng = np.random.default_rng(seed)
        total = area.sum()
        p = area / total if total > 0 else np.full(len(f), 1.0 / len(f))
        idx = rng.choice(len(f), size=n, p=p)
        r1 = np.sqrt(rng.random(n))[:, None]
        r2 = rng.random(n)[:, None]
        pts = (1 - r1) * a[idx] + r1 * (1 - r2) * b[idx] + r1 * r2 * c[idx]
        return pts.astype(np.float32)


def _exact_diameter(pts: np.ndarray, max_entries: int = 1 << 22) -> float:
    """Largest pairwise distance of (N,3) points, exact, with bounded memory.

    Points are sorted by distance r to the centroid (descending); a pair containing p is at most
    r(p) + r_max long, so once that bound drops below the best pair found, no later point can improve it.
    Only pairs (i, j >= i) are compared."""
    from scipy.spatial.distance import cdist

    if len(pts) < 2:
        return 0.0
    r = np.linalg.norm(pts - pts.mean(axis=0), axis=1)
    order = np.argsort(-r)
    pts, r = pts[order], r[order]
    best = 0.0
    i = 0
    while i < len(pts):
        if r[i] + r[0] <= best:
            break
        rows = max(1, min(len(pts) - i, max_entries // max(len(pts) - i, 1)))
        best = max(best, float(np.sqrt(cdist(pts[i : i + rows], pts[i:], "sqeuclidean").max())))
        i += rows
    return best


# ---------------------------------------------------------------------------------------------- loading
def _read_ply(path: Path, where: str) -> Mesh:
    d = read_ply(path, where)
    texture = None
    if d.texture_file is not None and d.uv is not None:
        texture = _read_texture(_texture_path(path, d.texture_file, where), where)
    return Mesh(d.vertices, d.faces, d.normals, d.colors, d.uv, texture, name=path.stem)


def _texture_path(mesh_path: Path, name: str, where: str) -> Path:
    """The file a `comment TextureFile` names, which must lie in the mesh's folder (or below it): a model
    in a dataset must not make scflow read arbitrary files (absolute paths, '..')."""
    rel = Path(name.replace("\\", "/"))
    if rel.is_absolute() or ".." in rel.parts or not rel.parts:
        raise MeshError(where, f"'comment TextureFile {name}' must name a file in the model's folder")
    folder = mesh_path.parent.resolve()
    full = (folder / rel).resolve()
    try:
        full.relative_to(folder)
    except ValueError:  # a symlink pointing elsewhere
        raise MeshError(where, f"'comment TextureFile {name}' leads outside the model's folder") from None
    return full


def _read_texture(tex_path: Path, where: str) -> np.ndarray:
    from PIL import Image

    try:
        with Image.open(tex_path) as im:
            return np.asarray(im.convert("RGB"), dtype=np.uint8).copy()
    except FileNotFoundError:
        raise MeshError(where, f"texture file '{tex_path.name}' named by 'comment TextureFile' not found") from None
    except Exception as err:  # PIL raises many types for broken images
        raise MeshError(where, f"cannot read texture '{tex_path.name}': {err}") from None


def _pil_to_rgb(img) -> np.ndarray | None:
    if img is None:
        return None
    return np.asarray(img.convert("RGB"), dtype=np.uint8).copy()


def _read_trimesh(path: Path, where: str) -> Mesh:
    import trimesh

    try:
        tm = trimesh.load(str(path), force="mesh", process=False)
    except Exception as err:  # trimesh raises assorted exceptions for broken files
        raise MeshError(where, f"cannot read mesh: {type(err).__name__}: {err}") from None
    if not isinstance(tm, trimesh.Trimesh):
        raise MeshError(where, "file holds no triangle mesh (empty scene or point cloud)")
    verts = np.asarray(tm.vertices, dtype=np.float64)
    faces = np.asarray(tm.faces, dtype=np.int64).reshape(-1, 3)
    colors = uv = texture = None
    vis = tm.visual
    if vis.kind == "texture":
        mat = getattr(vis, "material", None)
        img = getattr(mat, "image", None) or getattr(mat, "baseColorTexture", None)
        if vis.uv is not None and len(vis.uv) == len(verts) and img is not None:
            uv = np.asarray(vis.uv, dtype=np.float64)
            texture = _pil_to_rgb(img)
        else:  # a material without a usable image: keep its flat colour
            main = np.asarray(getattr(mat, "main_color", [178, 178, 178, 255]), dtype=np.float64)[:3] / 255.0
            colors = np.tile(main, (len(verts), 1))
    elif vis.kind in ("vertex", "face"):
        vc = np.asarray(vis.vertex_colors, dtype=np.float64)[:, :3] / 255.0
        if len(vc) == len(verts):
            colors = vc
    normals = None
    if "vertex_normals" in tm._cache:  # normals from the file; otherwise computed in load_mesh
        normals = np.asarray(tm.vertex_normals, dtype=np.float64)
    return Mesh(verts, faces, normals, colors, uv, texture, name=path.stem)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V,3) area-weighted unit vertex normals; vertices on no (or only degenerate) faces get (0,0,1)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # length = 2 * area: area weighting
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    out = np.where(norm > 0, n / np.maximum(norm, 1e-300), np.array([0.0, 0.0, 1.0]))
    return out.astype(np.float32)


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    return 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)


def validate_mesh(mesh: Mesh, where: str = "", check_units: bool = True) -> None:
    """Raise MeshError when `mesh` cannot be used: no faces, bad indices, NaN/inf vertices, all or most
    faces of zero area, or (with `check_units`) a diameter < 1 mm, i.e. a model that is in metres."""
    where = where or mesh.name or "mesh"
    v, f = mesh.vertices, mesh.faces
    if len(v) == 0:
        raise MeshError(where, "mesh has no vertices")
    if f.ndim != 2 or f.shape[1] != 3:
        raise MeshError(where, f"faces must be triangles, got shape {tuple(f.shape)}")
    if len(f) == 0:
        raise MeshError(where, "mesh has no faces (a point cloud cannot be rendered)")
    if not np.all(np.isfinite(v)):
        raise MeshError(where, f"{int((~np.isfinite(v)).any(axis=1).sum())} vertices are NaN or infinite")
    if f.min() < 0 or f.max() >= len(v):
        raise MeshError(where, f"face index out of range (0..{len(v) - 1})")
    for nm in ("normals", "colors", "uv"):
        a = getattr(mesh, nm)
        if a is not None and len(a) != len(v):
            raise MeshError(where, f"{nm} has {len(a)} rows for {len(v)} vertices")
    diag = float(np.linalg.norm(mesh.bbox_size))
    degenerate = face_areas(v, f) <= 1e-12 * max(diag, 1e-30) ** 2
    if degenerate.mean() > 0.5:
        raise MeshError(where, f"{int(degenerate.sum())} of {len(f)} faces have zero area (degenerate mesh)")
    if check_units and mesh.diameter < 1.0:
        raise MeshError(
            where,
            f"diameter is {mesh.diameter:.4g}: the model looks like it is in metres, "
            "models must be in millimetres (pass --scale 1000)",
        )


def load_mesh(path: str | os.PathLike, scale: float | None = None, allow_metres: bool = False) -> Mesh:
    """Load a PLY (vertex colours, per-vertex or per-face UVs, `comment TextureFile`), OBJ(+MTL) or GLB/other
    trimesh format as a `Mesh` in mm (vertices times `scale` when given). Vertex order is kept.

    Raises MeshError naming `path` for a missing/unreadable file, no faces, non-triangles (PLY), NaN/inf
    vertices, degenerate faces, or a diameter < 1 (metres) unless `scale` is given or `allow_metres`."""
    path = Path(path)
    where = str(path)
    if not path.is_file():
        raise MeshError(where, "mesh file not found")
    if scale is not None and not (np.isfinite(scale) and scale > 0):
        raise MeshError(where, f"scale must be a positive number, got {scale}")
    try:
        mesh = _read_ply(path, where) if path.suffix.lower() == ".ply" else _read_trimesh(path, where)
    except MeshError:
        raise
    except (OSError, ValueError, IndexError, KeyError, TypeError) as err:
        raise MeshError(where, f"cannot read mesh: {err}") from None
    verts = mesh.vertices * (float(scale) if scale is not None else 1.0)
    mesh = Mesh(
        vertices=verts.astype(np.float32),
        faces=np.ascontiguousarray(mesh.faces, dtype=np.int64),
        normals=mesh.normals,
        colors=None if mesh.colors is None else np.clip(mesh.colors, 0, 1).astype(np.float32),
        uv=None if mesh.uv is None else mesh.uv.astype(np.float32),
        texture=mesh.texture,
        name=mesh.name,
    )
    if mesh.uv is None:
        mesh.texture = None
    validate_mesh(mesh, where, check_units=scale is None and not allow_metres)
    n = mesh.normals
    if n is None or len(n) != len(verts) or not np.all(np.isfinite(n)) or np.any(np.linalg.norm(n, axis=1) < 1e-6):
        mesh.normals = vertex_normals(mesh.vertices, mesh.faces)
    else:
        mesh.normals = (n / np.linalg.norm(n, axis=1, keepdims=True)).astype(np.float32)
    return mesh


# ---------------------------------------------------------------------------------------------- saving


def save_ply(mesh: Mesh, path: str | os.PathLike) -> None:
    """Write `mesh` as a binary little-endian BOP-style PLY (`scflow.ply.write_ply`). A texture goes to
    `<stem>.png` next to it, named by `comment TextureFile`. Both files are written atomically."""
    from PIL import Image

    from scflow.io_utils import atomic_path

    path = Path(path)
    n = mesh.normals if mesh.normals is not None else vertex_normals(mesh.vertices, mesh.faces)
    tex_name = path.stem + ".png" if mesh.has_texture else None
    if tex_name:
        with atomic_path(path.parent / tex_name) as tmp:
            Image.fromarray(np.asarray(mesh.texture, dtype=np.uint8)).save(tmp, format="PNG")
    write_ply(path, mesh.vertices, n, mesh.faces, mesh.colors, mesh.uv, tex_name)

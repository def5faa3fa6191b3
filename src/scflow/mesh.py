"""Meshes in millimetres: one `Mesh` type for every file format (loading is in `load_mesh`; `load_ply_vertices`
reads only a PLY's vertices, in float64 as stored, for the evaluation)."""

from __future__ import annotations

import io
import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from scflow.errors import MeshError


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

_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


def _ply_header(data: bytes, where: str) -> tuple[str, list, list[str], int]:
    """Parse a PLY header -> (format, elements [(name, count, [(prop, type, list_count_type|None)])],
    comments, byte offset of the body)."""
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise MeshError(where, "not a PLY file (no 'ply' magic or no end_header)")
    nl = data.find(b"\n", end)
    body = nl + 1 if nl >= 0 else len(data)
    fmt, elements, comments = "", [], []
    for raw in data[:end].decode("latin-1").splitlines()[1:]:
        tok = raw.split()
        if not tok:
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] in ("comment", "obj_info"):
            comments.append(raw.strip()[len(tok[0]) :].strip())
        elif tok[0] == "element":
            elements.append((tok[1], int(tok[2]), []))
        elif tok[0] == "property" and elements:
            if tok[1] == "list":
                if tok[2] not in _PLY_TYPES or tok[3] not in _PLY_TYPES:
                    raise MeshError(where, f"unknown PLY list type in '{raw.strip()}'")
                elements[-1][2].append((tok[4], _PLY_TYPES[tok[3]], _PLY_TYPES[tok[2]]))
            else:
                if tok[1] not in _PLY_TYPES:
                    raise MeshError(where, f"unknown PLY property type '{tok[1]}'")
                elements[-1][2].append((tok[2], _PLY_TYPES[tok[1]], None))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise MeshError(where, f"unsupported PLY format '{fmt}'")
    return fmt, elements, comments, body


def _ply_binary_element(buf, pos, count, props, endian, where, name):
    """Read `count` rows of one element; lists must all have the length of the first row (3 for faces)."""
    fields = []
    for pname, ptype, ctype in props:
        if ctype is None:
            fields.append((pname, endian + ptype))
        else:
            if pos + np.dtype(ctype).itemsize > len(buf):
                raise MeshError(where, f"truncated PLY: element '{name}' ends early")
            # Peek the first list length; rows are then fixed-size records (checked below).
            off = pos + (np.dtype(fields).itemsize if fields else 0)
            n = int(np.frombuffer(buf, endian + ctype, 1, off)[0]) if count else 0
            fields.append((pname + "#n", endian + ctype))
            fields.append((pname, endian + ptype, (max(n, 1),)))
    dt = np.dtype(fields)
    need = dt.itemsize * count
    if pos + need > len(buf):
        why = "truncated PLY or non-triangle faces" if any(c is not None for _, _, c in props) else "truncated PLY"
        raise MeshError(where, f"{why} in element '{name}' ({len(buf) - pos} bytes left, {need} needed)")
    rows = np.frombuffer(buf, dt, count, pos)
    for pname, _, ctype in props:
        if ctype is not None and count and np.any(rows[pname + "#n"] != rows[pname + "#n"][0]):
            raise MeshError(
                where,
                f"element '{name}' has lists of different lengths in '{pname}' (only triangle faces are supported)",
            )
    return {k: rows[k] for k in rows.dtype.names}, pos + need


def _ply_ascii_element(lines, start, count, props, where, name, cast: bool = True):
    """Parse `count` rows of one ASCII element from lines[start:]; -> ({property: array}, next line).
    Numbers are parsed to float64 and cast to each property's declared type, unless `cast` is False
    (load_ply_vertices: the float64 values as written, as the BOP toolkit reads them)."""
    rows = lines[start : start + count]
    if len(rows) < count:
        raise MeshError(where, f"truncated PLY: element '{name}' has {len(rows)} of {count} rows")
    out = {}
    if count == 0:
        return {p: np.zeros((0,) if c is None else (0, 3), t) for p, t, c in props}, start
    try:
        if all(c is None for _, _, c in props):
            arr = np.array([r.split() for r in rows], dtype=np.float64).reshape(count, len(props))
            for i, (pname, ptype, _) in enumerate(props):
                out[pname] = arr[:, i].astype(ptype) if cast else arr[:, i]
            return out, start + count
        toks = [r.split() for r in rows]
        lens = {len(t) for t in toks}
        if len(lens) > 1:
            raise MeshError(where, f"element '{name}' rows differ in length (only triangle faces are supported)")
        arr = np.array(toks, dtype=np.float64).reshape(count, -1)
    except ValueError as err:
        raise MeshError(where, f"bad number in PLY element '{name}': {err}") from None
    col = 0
    for pname, ptype, ctype in props:
        if ctype is None:
            out[pname] = arr[:, col].astype(ptype) if cast else arr[:, col]
            col += 1
        else:
            n = int(arr[0, col]) if count else 0
            out[pname + "#n"] = arr[:, col].astype(np.int64)
            out[pname] = arr[:, col + 1 : col + 1 + n].astype(ptype if cast else np.float64)
            col += 1 + n
    return out, start + count


def _read_ply(path: Path, where: str) -> Mesh:
    data = path.read_bytes()
    fmt, elements, comments, pos = _ply_header(data, where)
    parsed = {}
    if fmt == "ascii":
        lines = [ln for ln in data[pos:].decode("latin-1").splitlines() if ln.strip()]
        li = 0
        for name, count, props in elements:
            parsed[name], li = _ply_ascii_element(lines, li, count, props, where, name)
    else:
        endian = "<" if fmt == "binary_little_endian" else ">"
        for name, count, props in elements:
            parsed[name], pos = _ply_binary_element(data, pos, count, props, endian, where, name)
    vtx = parsed.get("vertex", {})
    names = set(vtx)
    if not {"x", "y", "z"} <= names:
        raise MeshError(where, "PLY has no vertex element with x, y, z")
    col = lambda k: np.asarray(vtx[k], dtype=np.float64)  # noqa: E731
    verts = np.stack([col("x"), col("y"), col("z")], 1)
    normals = np.stack([col("nx"), col("ny"), col("nz")], 1) if {"nx", "ny", "nz"} <= names else None
    colors = None
    for r, g, b in (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue")):
        if {r, g, b} <= names:
            c = np.stack([col(r), col(g), col(b)], 1)
            colors = c / 255.0 if np.dtype(vtx[r].dtype).kind in "ui" or c.max() > 1.0 else c
            break
    uv = None
    for u, v in (("texture_u", "texture_v"), ("u", "v"), ("s", "t")):
        if {u, v} <= names:
            uv = np.stack([col(u), col(v)], 1)
            break
    faces = np.zeros((0, 3), np.int64)
    face_uv = None
    if "face" in parsed:
        fel = parsed["face"]
        fnames = set(fel)
        key = next((k for k in ("vertex_indices", "vertex_index") if k in fnames), None)
        if key is None:
            raise MeshError(where, "PLY face element has no vertex_indices list")
        idx = np.asarray(fel[key]).reshape(len(fel[key]), -1) if len(fel[key]) else np.zeros((0, 3), np.int64)
        if len(idx) and (idx.shape[1] != 3 or np.any(np.asarray(fel[key + "#n"]) != 3)):
            raise MeshError(
                where, f"faces with {int(np.asarray(fel[key + '#n']).max())} corners: only triangle faces are supported"
            )
        faces = idx.astype(np.int64)
        if "texcoord" in fnames and len(faces):
            face_uv = np.asarray(fel["texcoord"], dtype=np.float64).reshape(len(faces), -1)
            if face_uv.shape[1] != 6:
                raise MeshError(where, "face texcoord lists must hold 6 numbers (3 corners x u,v)")
    if len(faces) and (faces.min() < 0 or faces.max() >= len(verts)):
        raise MeshError(where, f"face index out of range (0..{len(verts) - 1})")
    if face_uv is not None and uv is None:
        # Per-corner UVs (BOP's 'texcoord'): give every corner its own vertex so UVs are per vertex.
        flat = faces.reshape(-1)
        verts = verts[flat]
        normals = normals[flat] if normals is not None else None
        colors = colors[flat] if colors is not None else None
        uv = face_uv.reshape(-1, 2)
        faces = np.arange(len(flat), dtype=np.int64).reshape(-1, 3)
    texture = None
    tex_name = next((c.split(None, 1)[1] for c in comments if c.startswith("TextureFile") and len(c.split()) > 1), None)
    if tex_name is not None and uv is not None:
        texture = _read_texture(_texture_path(path, tex_name.strip(), where), where)
    return Mesh(verts, faces, normals, colors, uv, texture, name=path.stem)


def load_ply_vertices(path: str | os.PathLike, where: str | None = None) -> np.ndarray:
    """(N,3) float64 positions of a PLY's vertex element, parsed by the same header and element readers as
    `load_mesh` but without parsing any element after the vertices (faces, ...): what the evaluation needs.

    The values are those the BOP toolkit's `inout.load_ply` returns, to the last bit: ASCII numbers parsed
    straight to float64 (load_mesh rounds them to the declared type, float32 for `property float`), binary
    values widened from their stored type. Vertex order is kept; nothing is scaled, centred or validated
    beyond the file being a well-formed PLY with finite x, y, z. Raises MeshError naming `path`."""
    path = Path(path)
    where = where or str(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise MeshError(where, "mesh file not found") from None
    except OSError as err:
        raise MeshError(where, f"cannot read mesh: {err}") from None
    fmt, elements, _, pos = _ply_header(data, where)
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise MeshError(where, "PLY has no vertex element with x, y, z")
    upto = elements[: names.index("vertex") + 1]  # the vertex element and any element before it
    if fmt == "ascii":
        lines, need = [], sum(count for _, count, _ in upto)
        body = io.BytesIO(data)  # shares `data`; read line by line up to the last vertex row only
        body.seek(pos)
        for raw in body:
            if len(lines) == need:
                break
            if raw.strip():  # one row per non-empty line, as in _read_ply
                lines.append(raw.decode("latin-1"))
        li = 0
        for name, count, props in upto:
            vtx, li = _ply_ascii_element(lines, li, count, props, where, name, cast=False)
    else:
        endian = "<" if fmt == "binary_little_endian" else ">"
        for name, count, props in upto:
            vtx, pos = _ply_binary_element(data, pos, count, props, endian, where, name)
    if not {"x", "y", "z"} <= set(vtx):
        raise MeshError(where, "PLY has no vertex element with x, y, z")
    verts = np.stack([np.asarray(vtx[k], dtype=np.float64) for k in "xyz"], 1)
    if len(verts) == 0:
        raise MeshError(where, "PLY has no vertices")
    bad = ~np.isfinite(verts).all(axis=1)
    if bad.any():
        raise MeshError(where, f"{int(bad.sum())} vertices are NaN or infinite")
    return verts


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
    """Write `mesh` as a binary little-endian BOP-style PLY (x y z nx ny nz [red green blue]
    [texture_u texture_v], faces as `list uchar int vertex_indices`). A texture goes to `<stem>.png` next to
    it, named by `comment TextureFile`. Both files are written atomically."""
    from PIL import Image

    from scflow.io_utils import atomic_path

    path = Path(path)
    v = np.asarray(mesh.vertices, dtype=np.float32)
    n = mesh.normals if mesh.normals is not None else vertex_normals(mesh.vertices, mesh.faces)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if mesh.colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if mesh.uv is not None:
        fields += [("texture_u", "<f4"), ("texture_v", "<f4")]
    rows = np.zeros(len(v), dtype=np.dtype(fields))
    for i, k in enumerate("xyz"):
        rows[k] = v[:, i]
        rows["n" + k] = np.asarray(n, dtype=np.float32)[:, i]
    if mesh.colors is not None:
        c = np.clip(np.rint(np.asarray(mesh.colors, dtype=np.float64) * 255.0), 0, 255).astype(np.uint8)
        rows["red"], rows["green"], rows["blue"] = c[:, 0], c[:, 1], c[:, 2]
    if mesh.uv is not None:
        rows["texture_u"] = mesh.uv[:, 0]
        rows["texture_v"] = mesh.uv[:, 1]
    frows = np.zeros(len(mesh.faces), dtype=np.dtype([("n", "u1"), ("i", "<i4", (3,))]))
    frows["n"] = 3
    frows["i"] = np.asarray(mesh.faces, dtype=np.int64)
    tex_name = path.stem + ".png" if mesh.has_texture else None
    header = ["ply", "format binary_little_endian 1.0", "comment Created by scflow"]
    if tex_name:
        header.append(f"comment TextureFile {tex_name}")
    header.append(f"element vertex {len(v)}")
    ptype = {"<f4": "float", "u1": "uchar"}
    header += [f"property {ptype[t]} {k}" for k, t in fields]
    header += [f"element face {len(frows)}", "property list uchar int vertex_indices", "end_header"]
    if tex_name:
        with atomic_path(path.parent / tex_name) as tmp:
            Image.fromarray(np.asarray(mesh.texture, dtype=np.uint8)).save(tmp, format="PNG")
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(("\n".join(header) + "\n").encode("ascii"))
            fh.write(rows.tobytes())
            fh.write(frows.tobytes())

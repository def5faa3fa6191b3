"""The PLY file format (BOP's meshes): the header, ascii and binary elements, reading a whole file, reading only
its vertices (the evaluation's reader), and writing one. `scflow.mesh` turns what is read here into a `Mesh`.

Everything read comes back as float64 / int64 arrays (ASCII numbers rounded to their declared type first, except in
`load_ply_vertices`, which keeps them as the BOP toolkit reads them); errors are MeshError naming the file.
"""

from __future__ import annotations

import io
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scflow.errors import MeshError


@dataclass
class PlyData:
    """What a PLY holds for a mesh: vertices (V,3) float64; faces (F,3) int64; normals, colors (V,3) float64 or None
    (colors in [0,1]); uv (V,2) float64 or None; texture_file: the name its `comment TextureFile` gives, or None."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None
    colors: np.ndarray | None
    uv: np.ndarray | None
    texture_file: str | None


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


def read_ply(path: Path, where: str) -> PlyData:
    """Parse a PLY file (ascii or binary, any element order) -> PlyData; raises MeshError naming `where`.

    Per-corner UVs (BOP's face `texcoord` lists) give every corner its own vertex, so UVs are per vertex."""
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
        flat = faces.reshape(-1)
        verts = verts[flat]
        normals = normals[flat] if normals is not None else None
        colors = colors[flat] if colors is not None else None
        uv = face_uv.reshape(-1, 2)
        faces = np.arange(len(flat), dtype=np.int64).reshape(-1, 3)
    tex_name = next((c.split(None, 1)[1] for c in comments if c.startswith("TextureFile") and len(c.split()) > 1), None)
    return PlyData(verts, faces, normals, colors, uv, None if tex_name is None else tex_name.strip())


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
            if raw.strip():  # one row per non-empty line, as in read_ply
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


def write_ply(
    path: str | os.PathLike,
    vertices: np.ndarray,
    normals: np.ndarray,
    faces: np.ndarray,
    colors: np.ndarray | None = None,
    uv: np.ndarray | None = None,
    texture_file: str | None = None,
) -> None:
    """Write a binary little-endian BOP-style PLY atomically: x y z nx ny nz [red green blue] [texture_u
    texture_v] as float32 / uchar, faces as `list uchar int vertex_indices`, `comment TextureFile` when given.
    vertices, normals (V,3); faces (F,3); colors (V,3) in [0,1]; uv (V,2)."""
    from scflow.io_utils import atomic_path

    path = Path(path)
    v, n = np.asarray(vertices, dtype=np.float32), np.asarray(normals, dtype=np.float32)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if uv is not None:
        fields += [("texture_u", "<f4"), ("texture_v", "<f4")]
    rows = np.zeros(len(v), dtype=np.dtype(fields))
    for i, k in enumerate("xyz"):
        rows[k] = v[:, i]
        rows["n" + k] = n[:, i]
    if colors is not None:
        c = np.clip(np.rint(np.asarray(colors, dtype=np.float64) * 255.0), 0, 255).astype(np.uint8)
        rows["red"], rows["green"], rows["blue"] = c[:, 0], c[:, 1], c[:, 2]
    if uv is not None:
        rows["texture_u"] = uv[:, 0]
        rows["texture_v"] = uv[:, 1]
    frows = np.zeros(len(faces), dtype=np.dtype([("n", "u1"), ("i", "<i4", (3,))]))
    frows["n"] = 3
    frows["i"] = np.asarray(faces, dtype=np.int64)
    header = ["ply", "format binary_little_endian 1.0", "comment Created by scflow"]
    if texture_file:
        header.append(f"comment TextureFile {texture_file}")
    header.append(f"element vertex {len(v)}")
    ptype = {"<f4": "float", "u1": "uchar"}
    header += [f"property {ptype[t]} {k}" for k, t in fields]
    header += [f"element face {len(frows)}", "property list uchar int vertex_indices", "end_header"]
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(("\n".join(header) + "\n").encode("ascii"))
            fh.write(rows.tobytes())
            fh.write(frows.tobytes())

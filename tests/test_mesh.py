"""mesh.load_mesh / save_ply / validate_mesh on small meshes built here and on pybullet_data meshes."""

from __future__ import annotations

import struct

import numpy as np
import pytest
import trimesh

from scflow.errors import MeshError
from scflow.mesh import Mesh, load_mesh, save_ply, validate_mesh, vertex_normals


def _box_mesh(extents=(10.0, 20.0, 30.0)) -> Mesh:
    tm = trimesh.creation.box(extents)
    return Mesh(np.asarray(tm.vertices, np.float32), np.asarray(tm.faces, np.int64), name="box")


def _ascii_ply(path, verts, faces, extra_header="", vprops="", vextra=None, face_lists=None):
    lines = ["ply", "format ascii 1.0"] + ([extra_header] if extra_header else [])
    lines += [f"element vertex {len(verts)}", "property float x", "property float y", "property float z"]
    lines += [ln for ln in vprops.split("\n") if ln]
    lines += [f"element face {len(face_lists or faces)}", "property list uchar int vertex_indices", "end_header"]
    for i, v in enumerate(verts):
        lines.append(
            " ".join(str(x) for x in v) + ("" if vextra is None else " " + " ".join(str(x) for x in vextra[i]))
        )
    for f in face_lists or faces:
        lines.append(f"{len(f)} " + " ".join(str(i) for i in f))
    path.write_text("\n".join(lines) + "\n")


def test_trimesh_ply_keeps_vertex_order_and_diameter(tmp_path):
    tm = trimesh.creation.box((10, 20, 30))
    tm.export(tmp_path / "b.ply")
    tm.export(tmp_path / "a.ply", encoding="ascii")
    for name in ("b.ply", "a.ply"):
        m = load_mesh(tmp_path / name)
        np.testing.assert_array_equal(m.vertices, np.asarray(tm.vertices, np.float32))
        np.testing.assert_array_equal(m.faces, tm.faces)
        assert m.diameter == pytest.approx(np.sqrt(10**2 + 20**2 + 30**2), rel=1e-6)
        np.testing.assert_allclose(np.linalg.norm(m.normals, axis=1), 1.0, atol=1e-5)
        assert m.faces.dtype == np.int64 and m.vertices.dtype == np.float32


def test_computed_normals_of_sphere_are_radial():
    tm = trimesh.creation.icosphere(subdivisions=3, radius=50.0)
    n = vertex_normals(tm.vertices, tm.faces)
    radial = tm.vertices / np.linalg.norm(tm.vertices, axis=1, keepdims=True)
    assert np.min(np.sum(n * radial, axis=1)) > 0.999


def test_save_ply_roundtrip_colours_uv_texture(tmp_path):
    base = _box_mesh()
    rng = np.random.default_rng(0)
    colors = rng.integers(0, 256, (len(base.vertices), 3)) / 255.0
    uv = rng.random((len(base.vertices), 2)).astype(np.float32)
    tex = rng.integers(0, 256, (7, 5, 3), dtype=np.uint8)
    m = Mesh(base.vertices, base.faces, vertex_normals(base.vertices, base.faces), colors.astype(np.float32), uv, tex)
    save_ply(m, tmp_path / "obj_000001.ply")
    assert (tmp_path / "obj_000001.png").is_file()
    r = load_mesh(tmp_path / "obj_000001.ply")
    np.testing.assert_array_equal(r.vertices, m.vertices)
    np.testing.assert_array_equal(r.faces, m.faces)
    np.testing.assert_allclose(r.colors, m.colors, atol=0.5 / 255)
    np.testing.assert_array_equal(r.uv, uv)
    np.testing.assert_array_equal(r.texture, tex)
    np.testing.assert_allclose(r.normals, m.normals, atol=1e-6)


def test_saved_ply_layout_matches_bop_reader(tmp_path):
    """Parse the bytes independently (as the BOP toolkit's struct-based reader does)."""
    m = _box_mesh()
    m.colors = np.full((8, 3), 0.5, np.float32)
    save_ply(m, tmp_path / "m.ply")
    data = (tmp_path / "m.ply").read_bytes()
    head, body = data.split(b"end_header\n", 1)
    lines = head.decode().splitlines()
    assert lines[1] == "format binary_little_endian 1.0"
    props = [ln.split()[-1] for ln in lines if ln.startswith("property") and "list" not in ln]
    assert props == ["x", "y", "z", "nx", "ny", "nz", "red", "green", "blue"]
    assert "property list uchar int vertex_indices" in lines
    rec = struct.Struct("<6f3B")
    v0 = rec.unpack_from(body, 0)
    np.testing.assert_allclose(v0[:3], m.vertices[0])
    assert v0[6:] == (128, 128, 128)
    fstart = rec.size * 8
    n, a, b, c = struct.unpack_from("<B3i", body, fstart)
    assert n == 3 and [a, b, c] == list(m.faces[0])
    assert len(body) == fstart + 13 * len(m.faces)


def test_texture_file_comment_and_face_texcoords(tmp_path):
    from PIL import Image

    tex = np.zeros((4, 2, 3), np.uint8)
    tex[0] = 255  # top row white
    Image.fromarray(tex).save(tmp_path / "t.png")
    verts = [[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]]
    faces = [[0, 1, 2], [0, 1, 3]]
    uv = [[0, 0], [1, 0], [0, 1], [1, 1]]
    _ascii_ply(
        tmp_path / "m.ply",
        verts,
        faces,
        "comment TextureFile t.png",
        "property float texture_u\nproperty float texture_v",
        uv,
    )
    m = load_mesh(tmp_path / "m.ply")
    assert m.has_texture and m.texture.shape == (4, 2, 3) and m.texture[0, 0, 0] == 255
    np.testing.assert_array_equal(m.uv, np.array(uv, np.float32))
    # BOP's per-face 'texcoord' lists: every corner becomes its own vertex.
    txt = (tmp_path / "m.ply").read_text().replace("property float texture_u\nproperty float texture_v\n", "")
    txt = txt.replace(
        "property list uchar int vertex_indices",
        "property list uchar int vertex_indices\nproperty list uchar float texcoord",
    )
    body_start = txt.index("end_header\n") + len("end_header\n")
    vlines = ["0 0 0", "10 0 0", "0 10 0", "0 0 10"]
    flines = ["3 0 1 2 6 0 0 1 0 0 1", "3 0 1 3 6 0 0 1 0 1 1"]
    (tmp_path / "f.ply").write_text(txt[:body_start] + "\n".join(vlines + flines) + "\n")
    f = load_mesh(tmp_path / "f.ply")
    assert f.vertices.shape == (6, 3) and f.faces.tolist() == [[0, 1, 2], [3, 4, 5]]
    np.testing.assert_array_equal(f.vertices[4], [10, 0, 0])
    np.testing.assert_array_equal(f.uv[5], [1, 1])


def test_glb_vertex_colours(tmp_path):
    tm = trimesh.creation.box((10, 20, 30))
    cols = np.tile(np.array([[255, 0, 0, 255]], np.uint8), (8, 1))
    cols[3] = [0, 0, 255, 255]
    tm.visual.vertex_colors = cols
    tm.export(tmp_path / "b.glb")
    m = load_mesh(tmp_path / "b.glb")
    assert m.colors is not None and m.vertices.shape == (8, 3)
    k = int(np.argmin(np.linalg.norm(m.vertices - tm.vertices[3], axis=1)))
    np.testing.assert_allclose(m.colors[k], [0, 0, 1], atol=1e-6)
    assert m.diameter == pytest.approx(np.sqrt(1400), rel=1e-6)


def test_errors_name_the_file(tmp_path):
    with pytest.raises(MeshError, match="not found") as e:
        load_mesh(tmp_path / "nope.ply")
    assert "nope.ply" in str(e.value)
    save_ply(_box_mesh(), tmp_path / "ok.ply")
    data = (tmp_path / "ok.ply").read_bytes()
    (tmp_path / "trunc.ply").write_bytes(data[:-20])
    with pytest.raises(MeshError, match="trunc.ply.*truncated"):
        load_mesh(tmp_path / "trunc.ply")
    (tmp_path / "junk.ply").write_bytes(b"\x00\x01garbage")
    with pytest.raises(MeshError, match="not a PLY"):
        load_mesh(tmp_path / "junk.ply")
    verts = [[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0]]
    _ascii_ply(tmp_path / "quad.ply", verts, [], face_lists=[[0, 1, 2, 3]])
    with pytest.raises(MeshError, match="triangle"):
        load_mesh(tmp_path / "quad.ply")
    _ascii_ply(tmp_path / "mixed.ply", verts, [], face_lists=[[0, 1, 2], [0, 1, 2, 3]])
    with pytest.raises(MeshError, match="triangle"):
        load_mesh(tmp_path / "mixed.ply")
    _ascii_ply(tmp_path / "pts.ply", verts, [])
    with pytest.raises(MeshError, match="no faces"):
        load_mesh(tmp_path / "pts.ply")
    _ascii_ply(tmp_path / "nan.ply", [[0, 0, 0], [10, 0, "nan"], [0, 10, 0]], [[0, 1, 2]])
    with pytest.raises(MeshError, match="NaN"):
        load_mesh(tmp_path / "nan.ply")
    _ascii_ply(
        tmp_path / "flat.ply", [[0, 0, 0], [10, 0, 0], [20, 0, 0], [0, 10, 0]], [[0, 1, 2], [0, 2, 1], [0, 1, 3]]
    )
    with pytest.raises(MeshError, match="zero area"):
        load_mesh(tmp_path / "flat.ply")
    _ascii_ply(tmp_path / "idx.ply", [[0, 0, 0], [10, 0, 0], [0, 10, 0]], [[0, 1, 5]])
    with pytest.raises(MeshError, match="out of range"):
        load_mesh(tmp_path / "idx.ply")


def test_metre_mesh_refused_unless_scaled(tmp_path):
    trimesh.creation.box((0.1, 0.2, 0.3)).export(tmp_path / "m.ply")
    with pytest.raises(MeshError, match="--scale 1000"):
        load_mesh(tmp_path / "m.ply")
    m = load_mesh(tmp_path / "m.ply", scale=1000)
    assert m.diameter == pytest.approx(1000 * np.sqrt(0.14), rel=1e-5)
    assert load_mesh(tmp_path / "m.ply", allow_metres=True).diameter == pytest.approx(np.sqrt(0.14), rel=1e-5)
    with pytest.raises(MeshError, match="scale"):
        load_mesh(tmp_path / "m.ply", scale=-1)
    with pytest.raises(MeshError, match="metres"):
        validate_mesh(Mesh(m.vertices / 1000, m.faces), "x")


def _pb(name):
    """A mesh inside pybullet_data (installed with the dev extras; these tests skip only without it)."""
    import os

    pybullet_data = pytest.importorskip("pybullet_data")
    return os.path.join(pybullet_data.getDataPath(), name)


def test_pybullet_obj_meshes(tmp_path):
    ball = load_mesh(_pb("soccerball.obj"), scale=100)
    assert ball.has_texture and ball.texture.shape == (256, 256, 3) and ball.uv.shape == (6141, 2)
    assert ball.faces.shape == (9048, 3)
    assert 0.0 <= ball.uv.min() and ball.uv.max() <= 1.0
    assert ball.diameter == pytest.approx(101.0, abs=0.5)
    save_ply(ball, tmp_path / "obj_000001.ply")
    back = load_mesh(tmp_path / "obj_000001.ply")
    np.testing.assert_array_equal(back.texture, ball.texture)
    np.testing.assert_array_equal(back.uv, ball.uv)
    with pytest.raises(MeshError, match="metres"):
        load_mesh(_pb("objects/mug.obj"))
    mug = load_mesh(_pb("objects/mug.obj"), scale=1000)
    assert mug.faces.shape == (864, 3) and 100 < mug.diameter < 200
    bunny = load_mesh(_pb("bunny.obj"))
    assert bunny.faces.shape == (902, 3) and bunny.normals.shape == bunny.vertices.shape


def test_diameter_exact_against_pdist():
    from scipy.spatial.distance import pdist

    from scflow.mesh import _exact_diameter

    rng = np.random.default_rng(3)
    x = rng.normal(size=(2500, 3)) * [1.0, 2.0, 3.0]
    assert _exact_diameter(x, max_entries=5000) == pytest.approx(pdist(x).max(), abs=1e-12)
    tm = trimesh.creation.icosphere(subdivisions=4, radius=50.0)  # every vertex on the hull
    m = Mesh(np.asarray(tm.vertices, np.float32), np.asarray(tm.faces))
    assert m.diameter == pytest.approx(pdist(m.vertices.astype(np.float64)).max(), abs=1e-9)


def _binary_ply(path, verts, faces, endian="<", vfields=(), pre_element=False):
    """A binary PLY (float x y z [+ vfields (name, numpy type, values)], uchar/int faces), either endianness;
    `pre_element`: an element with a list before the vertices (readers must skip it)."""
    order = "binary_little_endian" if endian == "<" else "binary_big_endian"
    fields = [("x", endian + "f4"), ("y", endian + "f4"), ("z", endian + "f4")]
    fields += [(n, endian + t) for n, t, _ in vfields]
    rows = np.zeros(len(verts), np.dtype(fields))
    for i, k in enumerate("xyz"):
        rows[k] = np.asarray(verts)[:, i]
    for n, _, vals in vfields:
        rows[n] = vals
    frows = np.zeros(len(faces), np.dtype([("n", "u1"), ("i", endian + "i4", (3,))]))
    frows["n"], frows["i"] = 3, faces
    ptype = {"f4": "float", "f8": "double", "u1": "uchar", "i4": "int"}
    head = ["ply", f"format {order} 1.0"]
    pre = b""
    if pre_element:
        head += ["element info 2", "property list uchar short codes", "property double w"]
        row = np.array([2], "u1").tobytes() + np.array([5, -6], endian + "i2").tobytes()
        pre = (row + np.array([1.5], endian + "f8").tobytes()) * 2
    head += [f"element vertex {len(verts)}"] + [f"property {ptype[t[1:]]} {n}" for n, t in fields]
    head += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    path.write_bytes(("\n".join(head) + "\n").encode() + pre + rows.tobytes() + frows.tobytes())


def _sphere(n_sub=2):
    tm = trimesh.creation.icosphere(subdivisions=n_sub, radius=40.0)
    rng = np.random.default_rng(0)
    v = (np.asarray(tm.vertices) + rng.normal(0, 0.3, (len(tm.vertices), 3))).astype(np.float32)
    return v, np.asarray(tm.faces, np.int64)


@pytest.mark.parametrize(
    "kind",
    ["binary_little_endian", "binary_big_endian", "ascii_float", "ascii_double", "binary_element_before_vertices"],
)
def test_vertex_only_reader_equals_the_mesh_reader(tmp_path, kind):
    """load_ply_vertices (the evaluation's reader) and the full PLY reader behind load_mesh return the same
    float64 vertices: the same header and element parsers, minus the faces."""
    from scflow.mesh import _read_ply, load_ply_vertices

    v, f = _sphere()
    rng = np.random.default_rng(1)
    p = tmp_path / "m.ply"
    if kind.startswith("binary"):
        cols = [("red", "u1", rng.integers(0, 256, len(v))), ("nx", "f8", rng.normal(size=len(v)))]
        _binary_ply(p, v, f, ">" if "big" in kind else "<", cols, pre_element="before" in kind)
    elif kind == "ascii_float":  # values a float32 holds exactly: the declared type rounds nothing away
        v = np.round(v * 64) / 64
        _ascii_ply(p, v.tolist(), f.tolist(), vprops="property uchar red", vextra=[[7]] * len(v))
    else:  # 'property double' and 17 significant digits: float64 values no float32 holds
        v = v.astype(np.float64) + rng.uniform(-1e-3, 1e-3, v.shape)
        _ascii_ply(p, [[repr(float(x)) for x in r] for r in v], f.tolist())
        p.write_text(p.read_text().replace("property float", "property double"))
    got = load_ply_vertices(p)
    full = _read_ply(p, str(p))
    assert got.dtype == np.float64 and got.shape == (len(v), 3)
    np.testing.assert_array_equal(got, full.vertices)
    np.testing.assert_array_equal(got, np.asarray(v, np.float64))
    np.testing.assert_array_equal(full.faces, f)


def test_vertex_only_reader_keeps_ascii_numbers_as_written(tmp_path):
    """ASCII numbers stay the float64 the text names (the BOP toolkit's `float(token)`), where the mesh reader
    rounds them to the declared float32, as rendering uses them."""
    from scflow.mesh import _read_ply, load_ply_vertices

    p = tmp_path / "m.ply"
    _ascii_ply(p, [[0.1, -2.7, 1e-7], [3e1, 123.456, 0.3]], [[0, 1, 0]])
    got = load_ply_vertices(p)
    assert got.tolist() == [[0.1, -2.7, 1e-7], [30.0, 123.456, 0.3]]
    np.testing.assert_array_equal(_read_ply(p, str(p)).vertices, got.astype(np.float32))


@pytest.mark.parametrize("fmt", ["binary", "ascii"])
def test_vertex_only_reader_never_parses_the_faces(tmp_path, fmt, monkeypatch):
    """A 10k-vertex / 20k-face file: only the vertex element goes through the element parsers, and a face
    element that is garbage (cut short, or not numbers) does not matter, where load_mesh refuses it."""
    import scflow.mesh as mesh_mod
    import scflow.ply as ply_mod

    v, f = _sphere(n_sub=5)  # 10,242 vertices, 20,480 faces
    p = tmp_path / "big.ply"
    if fmt == "binary":
        _binary_ply(p, v, f)
        p.write_bytes(p.read_bytes()[: -13 * len(f) + 100])  # faces cut short
    else:
        _ascii_ply(p, v.tolist(), f.tolist())
        txt = p.read_text().splitlines()
        p.write_text("\n".join(txt[: -len(f)] + ["3 zero one two"] * len(f)) + "\n")
    with pytest.raises(MeshError, match="big.ply"):
        load_mesh(p)
    seen = []
    real_bin, real_ascii = ply_mod._ply_binary_element, ply_mod._ply_ascii_element

    def spy_bin(buf, pos, count, props, endian, where, name):
        seen.append(name)
        return real_bin(buf, pos, count, props, endian, where, name)

    def spy_ascii(lines, start, count, props, where, name, **kw):
        seen.append(name)
        assert len(lines) == len(v)  # the face lines were not even split off the text
        return real_ascii(lines, start, count, props, where, name, **kw)

    monkeypatch.setattr(ply_mod, "_ply_binary_element", spy_bin)
    monkeypatch.setattr(ply_mod, "_ply_ascii_element", spy_ascii)
    got = mesh_mod.load_ply_vertices(p)
    assert seen == ["vertex"]
    np.testing.assert_array_equal(got, v.astype(np.float64))


def test_vertex_only_reader_errors_name_the_file(tmp_path):
    from scflow.errors import BopFormatError
    from scflow.eval.api import read_ply_vertices
    from scflow.mesh import load_ply_vertices

    v, f = _sphere(n_sub=1)
    cases = {}
    (tmp_path / "junk.ply").write_bytes(b"\x00\x01garbage")
    cases["junk.ply"] = "not a PLY"
    _binary_ply(tmp_path / "short.ply", v, f)
    data = (tmp_path / "short.ply").read_bytes()
    (tmp_path / "short.ply").write_bytes(data[: len(data) - 13 * len(f) - 5])
    cases["short.ply"] = "truncated"
    _ascii_ply(tmp_path / "nan.ply", [[0, 0, "nan"], [1, 2, 3]], [[0, 1, 0]])
    cases["nan.ply"] = "1 vertices are NaN"
    _ascii_ply(tmp_path / "bad.ply", [[0, 0, "x1"], [1, 2, 3]], [[0, 1, 0]])
    cases["bad.ply"] = "bad number in PLY element 'vertex'"
    (tmp_path / "noxyz.ply").write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float u\nend_header\n1\n")
    cases["noxyz.ply"] = "no vertex element with x, y, z"
    cases["missing.ply"] = "not found"
    for name, msg in cases.items():
        with pytest.raises(MeshError, match=msg) as e:
            load_ply_vertices(tmp_path / name)
        assert str(tmp_path / name) in str(e.value)
        with pytest.raises(BopFormatError, match=msg) as e:
            read_ply_vertices(tmp_path / name)
        assert str(e.value).startswith(str(tmp_path / name) + ": ")

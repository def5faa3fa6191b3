"""models_import.import_models, the symmetry specs and `scflow models import`."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from scflow.bop.models import load_models, load_models_info, symmetry_transformations
from scflow.cli import main
from scflow.errors import InputError, MeshError
from scflow.models_import import import_models, parse_symmetry


@pytest.fixture
def metre_box(tmp_path):
    tm = trimesh.creation.box((0.04, 0.05, 0.06))
    tm.apply_translation([0.1, -0.2, 0.3])  # off-centre, in metres
    tm.export(tmp_path / "box.ply")
    return tmp_path / "box.ply"


@pytest.fixture
def cylinder(tmp_path):
    tm = trimesh.creation.cylinder(radius=20.0, height=80.0, sections=64)
    tm.apply_translation([5.0, 6.0, 7.0])
    tm.export(tmp_path / "cyl.obj")
    return tmp_path / "cyl.obj"


def test_import_scales_and_centres(tmp_path, metre_box):
    out = tmp_path / "models"
    with pytest.raises(MeshError, match="--scale 1000"):
        import_models([metre_box], out)
    assert not (out / "models_info.json").exists()
    recs = import_models([metre_box], out, ids=[5], scale=1000)
    assert recs[0].obj_id == 5 and recs[0].path == out / "obj_000005.ply"
    info = load_models_info(out / "models_info.json")[5]
    np.testing.assert_allclose(info.min, [-20, -25, -30], atol=1e-4)
    np.testing.assert_allclose(info.size, [40, 50, 60], atol=1e-4)
    assert info.diameter == pytest.approx(np.sqrt(40**2 + 50**2 + 60**2), rel=1e-6)
    mesh = load_models(out)[5]
    np.testing.assert_allclose((mesh.vertices.min(0) + mesh.vertices.max(0)) / 2, 0, atol=1e-4)
    assert mesh.normals.shape == mesh.vertices.shape
    # --diameter instead of --scale, merged into the existing models_info.json
    import_models([metre_box], out, ids=[6], diameter=200.0)
    infos = load_models_info(out / "models_info.json")
    assert sorted(infos) == [5, 6] and infos[6].diameter == pytest.approx(200.0, rel=1e-5)
    np.testing.assert_allclose(infos[6].size / infos[5].size, 200.0 / infos[5].diameter, rtol=1e-5)


def test_symmetry_specs():
    oid, s = parse_symmetry("3:discrete:z180")
    assert oid == 3 and len(s.discrete) == 1
    np.testing.assert_array_equal(s.discrete[0], np.diag([-1.0, -1, 1, 1]))
    _, s = parse_symmetry("3:discrete:x180,y180")  # Klein four-group: x180, y180, z180
    diags = sorted(tuple(np.diag(m)[:3]) for m in s.discrete)
    assert diags == [(-1, -1, 1), (-1, 1, -1), (1, -1, -1)]
    _, s = parse_symmetry("3:discrete:z90")
    assert len(s.discrete) == 3
    _, s = parse_symmetry("3:discrete:x90,z90")  # rotation group of the cube
    assert len(s.discrete) == 23
    M = np.eye(4)
    M[:3, :3] = np.diag([-1.0, -1, 1])
    M[:3, 3] = [0, 0, 4]
    _, s = parse_symmetry("2:discrete:" + ",".join(str(x) for x in M.reshape(-1)))
    np.testing.assert_array_equal(s.discrete[0], M)
    _, s = parse_symmetry("2:continuous:1,1,0@0,0,5")
    np.testing.assert_allclose(s.continuous[0]["axis"], [2**-0.5, 2**-0.5, 0])
    assert s.continuous[0]["offset"].tolist() == [0, 0, 5]
    for bad, msg in [
        ("x:discrete:z180", "not an integer"),
        ("1:spiral:z", "kind"),
        ("1:discrete:z70", "divide 360"),
        ("1:discrete:q180", "neither"),
        ("1:continuous:0,0,0", "zero"),
        ("1:continuous:w", "axis"),
        ("1:discrete:" + ",".join(["2"] * 16), "rigid"),
        ("1:z", "expected"),
    ]:
        with pytest.raises(InputError, match=msg):
            parse_symmetry(bad)


def test_import_symmetries_and_residual(tmp_path, cylinder):
    out = tmp_path / "m"
    recs = import_models(
        [cylinder, cylinder], out, ids=[1, 2], symmetries=["1:continuous:z", "1:discrete:x180", "2:continuous:x"]
    )
    info = load_models_info(out / "models_info.json")
    assert len(symmetry_transformations(info[1])) == 2 * 315
    # the cylinder (axis z after centring) is invariant about z, not about x
    assert recs[0].symmetry_residual_mm < 0.05 * info[1].diameter
    assert recs[1].symmetry_residual_mm > 0.2 * info[2].diameter
    with pytest.raises(InputError, match="not among the imported ids"):
        import_models([cylinder], out, symmetries=["4:continuous:z"])
    with pytest.raises(InputError, match="ids"):
        import_models([cylinder], out, ids=[1, 2])


def test_cli_models_import(tmp_path, metre_box, cylinder, capsys):
    out = tmp_path / "cli"
    assert main(["models", "import", str(metre_box), "--out", str(out)]) == 2
    assert "--scale 1000" in capsys.readouterr().err
    rc = main(
        [
            "models",
            "import",
            str(metre_box),
            str(cylinder),
            "--out",
            str(out),
            "--ids",
            "3,9",
            "--diameter",
            "100",
            "--symmetry",
            "9:continuous:z",
        ]
    )
    assert rc == 0
    raw = json.loads((out / "models_info.json").read_text())
    assert set(raw) == {"3", "9"} and raw["9"]["symmetries_continuous"] == [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]
    assert raw["3"]["diameter"] == pytest.approx(100, rel=1e-5)
    assert "obj 9" in capsys.readouterr().out
    assert main(["models", "import", str(tmp_path / "none.ply"), "--out", str(out)]) == 2
    assert "none.ply: mesh file not found" in capsys.readouterr().err


def test_import_textured_obj(tmp_path):
    pybullet_data = pytest.importorskip("pybullet_data")
    import os

    src = os.path.join(pybullet_data.getDataPath(), "soccerball.obj")
    import_models([src], tmp_path, scale=100)
    assert (tmp_path / "obj_000001.png").is_file()
    m = load_models(tmp_path)[1]
    assert m.has_texture and m.texture.shape == (256, 256, 3)


# ------------------------------------------------------------------ units: per-mesh --scale, plausible sizes
@pytest.fixture
def own_meshes(tmp_path):
    """The new user's two meshes: duck.obj, ~1.92 units across in unknown units (like pybullet_data's duck,
    1.93), and domino.obj in metres (like pybullet_data's domino: 25.4 x 6.35 x 50.8 mm)."""
    d = tmp_path / "meshes"
    d.mkdir()
    trimesh.creation.box((1.0, 1.0, 1.3)).export(d / "duck.obj")
    trimesh.creation.box((0.0254, 0.00635, 0.0508)).export(d / "domino.obj")
    return d / "duck.obj", d / "domino.obj"


def _err_line(capsys):
    out, err = capsys.readouterr()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def test_cli_refuses_implausible_sizes_with_a_scale_hint(tmp_path, own_meshes, capsys):
    duck, domino = own_meshes
    out = tmp_path / "models"
    assert main(["models", "import", str(duck), str(domino), "--out", str(out)]) == 2
    line = _err_line(capsys)
    assert f"{duck}: diameter 1.921 mm is too small" in line
    assert "--scale duck.obj=10 (19.21 mm)" in line and "--scale duck.obj=1000 (1,921 mm)" in line
    assert "--diameter duck.obj=MM" in line and "--force" in line
    assert "also implausible" in line and "looks like metres: --scale domino.obj=1000 (57.15 mm)" in line
    assert not out.exists()  # nothing written
    # a single mesh: the hint is the bare flag
    assert main(["models", "import", str(domino), "--out", str(out)]) == 2
    assert "looks like metres: --scale 1000 (57.15 mm)" in _err_line(capsys)
    # too large: a mesh already in mm scaled by 1000
    box = tmp_path / "box_mm.ply"
    trimesh.creation.box((40.0, 50.0, 60.0)).export(box)
    assert main(["models", "import", str(box), "--out", str(out), "--scale", "1000"]) == 2
    line = _err_line(capsys)
    assert "diameter 87,750 mm is too large" in line and "millimetres already: --scale 1 (87.75 mm)" in line
    # --diameter outside the range, and --force
    assert main(["models", "import", str(box), "--out", str(out), "--diameter", "5"]) == 2
    assert "--diameter 5 mm is too small" in _err_line(capsys)
    assert main(["models", "import", str(duck), "--out", str(out), "--force"]) == 0
    o, e = capsys.readouterr()
    assert e.strip() == (
        f"warning: {duck}: diameter 1.921 mm is outside the plausible 10-2,000 mm; kept as it is (--force)"
    )
    assert "obj 1:" in o and "diameter 1.92 mm" in o


def test_cli_scale_per_mesh(tmp_path, own_meshes, capsys):
    duck, domino = own_meshes
    out = tmp_path / "models"
    # one bare --scale for both is what the user tried: it makes a 1.9 m duck, accepted (in range) but
    # printed, and `scflow synth` warns about it (test_synth.py)
    assert main(["models", "import", str(duck), str(domino), "--out", str(out), "--scale", "1000"]) == 0
    o = capsys.readouterr().out
    assert f"obj 1: {duck} -> " in o and "diameter 1920.94 mm" in o and "diameter 57.15 mm" in o
    assert (
        main(
            [
                "models",
                "import",
                str(duck),
                str(domino),
                "--out",
                str(out),
                "--ids",
                "1,8",
                "--scale",
                "duck.obj=50",
                "--scale",
                "1000",
            ]
        )
        == 0
    )
    o = capsys.readouterr().out.splitlines()
    assert o[0].startswith(f"obj 1: {duck} -> {out / 'obj_000001.ply'} (scale 50, diameter 96.05 mm")
    assert o[1].startswith(f"obj 8: {domino} -> {out / 'obj_000008.ply'} (scale 1000, diameter 57.15 mm")
    infos = load_models_info(out / "models_info.json")
    assert infos[1].diameter == pytest.approx(50 * np.sqrt(1 + 1 + 1.69), rel=1e-5)
    assert infos[8].diameter == pytest.approx(1000 * np.linalg.norm([0.0254, 0.00635, 0.0508]), rel=1e-5)
    # a path as typed also names a mesh; a named --diameter wins over a bare --scale
    assert (
        main(
            [
                "models",
                "import",
                str(duck),
                str(domino),
                "--out",
                str(out),
                "--ids",
                "1,8",
                "--diameter",
                f"{duck}=120",
                "--scale",
                "1000",
            ]
        )
        == 0
    )
    capsys.readouterr()
    infos = load_models_info(out / "models_info.json")
    assert infos[1].diameter == pytest.approx(120, rel=1e-5) and infos[8].diameter == pytest.approx(57.15, rel=1e-4)
    for argv, needle in [
        (["--scale", "dino.obj=3"], "'dino.obj' is none of the meshes given (duck.obj, domino.obj)"),
        (["--scale", "5", "--scale", "1000"], "two values for all meshes"),
        (["--scale", "duck.obj=5", "--scale", "duck.obj=6"], "two values"),
        (["--scale", "duck.obj=-5"], "positive"),
        (["--scale", "duck.obj=x"], "not a number"),
        (["--scale", "duck.obj=50", "--diameter", "duck.obj=100"], "both --scale 50 and --diameter 100"),
        (["--scale", "1000", "--diameter", "100"], "both --scale 1000 and --diameter 100"),
    ]:
        assert main(["models", "import", str(duck), str(domino), "--out", str(tmp_path / "x"), *argv]) == 2
        assert needle in _err_line(capsys), argv
    assert not (tmp_path / "x").exists()


def test_scale_names_must_be_unambiguous(tmp_path):
    from scflow.models_import import per_mesh_values

    paths = [tmp_path / "a" / "m.obj", tmp_path / "b" / "m.obj", tmp_path / "c.ply"]
    with pytest.raises(InputError, match="matches 2 meshes"):
        per_mesh_values(["m.obj=2"], paths, "--scale")
    assert per_mesh_values([f"{paths[1]}=2", "7"], paths, "--scale") == [7.0, 2.0, 7.0]
    assert per_mesh_values({"c.ply": 3.0}, paths, "--scale") == [None, None, 3.0]
    assert per_mesh_values(1000, paths, "--scale") == [1000.0] * 3

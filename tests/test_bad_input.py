"""Bad input never crashes with a traceback and never writes a wrong answer silently.

Every kind of bad input below must give a one-line typed error (scflow.errors.*) that names the file
(and line / image / field where there is one), exit code 2 from the CLI, or a documented pass-through.

 #  kind of bad input                                        where checked                     expected
--  -------------------------------------------------------  --------------------------------  -------------------
 1  dataset folder missing                                   scflow eval / refine CLI          exit 2, names dir
 2  results / init CSV missing                               scflow eval / refine CLI          exit 2, names file
 3  results CSV is a folder / not UTF-8 (unreadable)         read_results_csv                  BopFormatError
 4  mesh file missing                                        scflow models import              exit 2, names file
 5  JSON truncated at any byte offset (hypothesis)           load_scene_camera                 BopFormatError file:line
 6  JSON with random byte corruption (hypothesis)            load_scene_camera                 error or finite K
 7  JSON of the wrong top-level type                         load_scene_gt                     BopFormatError
 8  scene_gt entry missing obj_id                            load_scene_gt                     names im/gt/field
 9  scene_gt rotation not orthonormal                        load_scene_gt                     names field
10  scene_gt t with a non-number                             load_scene_gt                     names field
11  models_info with a negative / missing diameter           load_models_info                  names obj
12  test_targets not a list / negative inst_count           load_test_targets                 names target
13  JSON that is not UTF-8                                   load_json                         BopFormatError
14  CSV row with the wrong field count                       scflow eval CLI                   exit 2, file:line
15  CSV score / id that is not a number                      parse_results_lines               file:line, field
16  CSV t with NaN                                           parse_results_lines               file:line
17  CSV R with inf                                           parse_results_lines               file:line
18  CSV R not orthonormal                                    scflow eval CLI                   exit 2, file:line
19  CSV R a reflection (det -1)                              parse_results_lines               file:line
20  CSV t that looks like metres                             scflow refine CLI                 exit 2, file
21  CSV duplicate rows                                       parse_results_lines               file:line
22  CSV inconsistent per-image times                         parse_results_lines               file:line
23  CSV negative ids                                         parse_results_lines               file:line
24  CSV random garbage lines (hypothesis)                    parse_results_lines               error or rows
25  CSV truncated at any byte offset (hypothesis)            read_results_csv                  error or exact prefix
26  PLY truncated at any byte offset (hypothesis)            load_mesh                         MeshError
27  PLY with no faces                                        load_mesh                         MeshError
28  PLY with quad faces (non-triangles)                      load_mesh                         MeshError
29  PLY with a NaN vertex                                    load_mesh                         MeshError
30  PLY with (mostly) degenerate faces                       load_mesh                         MeshError
31  PLY in metres                                            scflow models import              exit 2, --scale hint
32  not a PLY at all (random bytes)                          load_mesh                         MeshError
33  OBJ with garbage / no faces                              load_mesh                         MeshError
34  PLY face index out of range                              load_mesh                         MeshError
35  ASCII PLY with a non-number                              load_mesh                         MeshError
36  PLY TextureFile pointing outside the model folder        load_mesh                         MeshError (no read)
37  PNG truncated at random offsets (hypothesis)             read_rgb                          BopFormatError
38  PNG of random bytes                                      BopSplit.rgb                      BopFormatError
39  RGB image of the wrong size for camera.json / K          BopSplit.rgb                      BopFormatError
40  RGB image with 2 channels (gray+alpha)                   read_rgb                          documented: gray
41  depth image with 3 channels                              BopSplit.depth                    BopFormatError
42  K singular (last row not 0 0 1 / zero focal)             load_scene_camera                 names cam_K
43  K that does not match the image (principal point out)    validate_camera / BopSplit.rgb    names cam_K
44  depth_scale missing                                      BopSplit.depth                    names depth_scale
45  depth_scale zero / negative                              load_scene_camera                 names depth_scale
46  empty split (no scenes)                                  scflow eval CLI                   exit 2
47  split name that escapes the root ("../x")               BopDataset.split / CLI            exit 2
48  models folder name that escapes the root                BopDataset                        BopFormatError
49  ids in CSV / JSON out of range when building paths       BopSplit                          BopFormatError
50  initial pose behind the camera                           refine.instance_problems          pass-through reason
51  initial pose outside the image                           refine.instance_problems          pass-through reason
52  initial pose covering only a few pixels                  refine.instance_problems          pass-through reason
53  initial pose with NaN                                    refine.instance_problems          pass-through reason
54  init CSV row for an image not in the split               scflow refine CLI                 exit 2, row
55  checkpoint truncated                                     scflow refine CLI                 exit 2, names file
56  checkpoint of another architecture                       scflow refine CLI                 exit 2
57  per-class checkpoint for other objects                   scflow refine CLI                 exit 2, names objects
58  checkpoint that does not exist                           scflow refine CLI                 exit 2
59  numeric CLI options out of range (--iters 0, ...)        scflow refine / demo CLI          exit 2, names option
60  object in the CSV that is not in the models              scflow eval CLI                   exit 2, file:line
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from scflow.bop import images as IMG
from scflow.bop.dataset import BopDataset
from scflow.bop.jsonio import load_json, save_json
from scflow.bop.models import ModelInfo, load_models_info, save_models_info
from scflow.bop.results import PoseEstimate, parse_results_lines, read_results_csv, write_results_csv
from scflow.bop.scene import (
    load_scene_camera,
    load_scene_gt,
    load_test_targets,
    save_scene_camera,
    save_scene_gt,
    save_scene_gt_info,
    validate_camera,
)
from scflow.errors import BopFormatError, CheckpointError, InputError, MeshError, ScflowError
from scflow.mesh import Mesh, load_mesh, save_ply, vertex_normals

H, W = 120, 160
K = np.array([[200.0, 0.0, 79.5], [0.0, 200.0, 59.5], [0.0, 0.0, 1.0]])
R0 = np.eye(3)
T0 = np.array([0.0, 0.0, 500.0])
FAST = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


# ---------------------------------------------------------------------------------------------- helpers


def box_arrays(size=(40.0, 30.0, 20.0)):
    sx, sy, sz = (s / 2 for s in size)
    V = np.array([[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)], np.float32)
    F = np.array(
        [
            [0, 1, 3],
            [0, 3, 2],
            [4, 6, 7],
            [4, 7, 5],
            [0, 4, 5],
            [0, 5, 1],
            [2, 3, 7],
            [2, 7, 6],
            [0, 2, 6],
            [0, 6, 4],
            [1, 5, 7],
            [1, 7, 3],
        ],
        np.int64,
    )
    return V, F


def box_mesh(scale=1.0):
    V, F = box_arrays()
    V = V * np.float32(scale)
    return Mesh(V, F, vertex_normals(V, F), np.full((len(V), 3), 0.7, np.float32), name="box")


def ascii_ply(V, F, extra_face_rows=None):
    lines = [
        "ply",
        "format ascii 1.0",
        f"element vertex {len(V)}",
        "property float x",
        "property float y",
        "property float z",
        f"element face {len(F) if extra_face_rows is None else len(extra_face_rows)}",
        "property list uchar int vertex_indices",
        "end_header",
    ]
    lines += [" ".join(str(float(x)) for x in v) for v in V]
    lines += extra_face_rows if extra_face_rows is not None else [f"3 {a} {b} {c}" for a, b, c in F]
    return "\n".join(lines) + "\n"


def make_dataset(root: Path, camera_json=True) -> Path:
    """A one-image BOP dataset: models/ (a 40x30x20 mm box), test/000000/{rgb,depth,scene_*.json}."""
    save_ply(box_mesh(), root / "models" / "obj_000001.ply")
    V, _ = box_arrays()
    save_models_info(
        root / "models" / "models_info.json",
        {
            1: ModelInfo(
                float(np.linalg.norm([40, 30, 20])), V.min(0).astype(float), (V.max(0) - V.min(0)).astype(float)
            )
        },
    )
    scene = root / "test" / "000000"
    save_scene_camera(scene / "scene_camera.json", {0: {"cam_K": K, "depth_scale": 1.0}})
    save_scene_gt(scene / "scene_gt.json", {0: [{"obj_id": 1, "cam_R_m2c": R0, "cam_t_m2c": T0}]})
    save_scene_gt_info(scene / "scene_gt_info.json", {0: [{"visib_fract": 1.0, "px_count_visib": 500}]})
    IMG.write_rgb(scene / "rgb" / "000000.png", np.random.default_rng(0).integers(0, 256, (H, W, 3), np.uint8))
    IMG.write_depth(scene / "depth" / "000000.png", np.full((H, W), 500.0))
    if camera_json:
        save_json(
            root / "camera.json",
            {"cx": K[0, 2], "cy": K[1, 2], "depth_scale": 1.0, "fx": K[0, 0], "fy": K[1, 1], "height": H, "width": W},
        )
    return root


def est_line(scene=0, im=0, obj=1, score=1.0, R=R0, t=T0, time=0.5) -> str:
    return (
        f"{scene},{im},{obj},{score},{' '.join(str(float(x)) for x in np.ravel(R))},"
        f"{' '.join(str(float(x)) for x in np.ravel(t))},{time}"
    )


def write_csv(path: Path, rows) -> Path:
    path.write_text("scene_id,im_id,obj_id,score,R,t,time\n" + "\n".join(rows) + "\n")
    return path


@pytest.fixture
def ds(tmp_path):
    return make_dataset(tmp_path / "ds")


def run_cli(argv, capsys):
    from scflow.cli import main

    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def cli_error(argv, capsys, *needles) -> str:
    """Run the CLI in-process; assert exit 2 and exactly one stderr line holding every needle."""
    code, out, err = run_cli(argv, capsys)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2, (code, out, err)
    assert "Traceback" not in err
    assert len(lines) == 1, err
    for n in needles:
        assert str(n) in lines[0], (n, lines[0])
    return lines[0]


def raises_naming(exc, fn, *needles):
    with pytest.raises(exc) as info:
        fn()
    msg = str(info.value)
    assert "\n" not in msg, msg
    for n in needles:
        assert str(n) in msg, (n, msg)
    return msg


# ---------------------------------------------------------------------------------------------- baseline


def test_baseline_dataset_evaluates_cleanly(ds, tmp_path, capsys):
    """The good dataset works, so every failure below is caused by the one bad thing in it."""
    res = write_csv(tmp_path / "r.csv", [est_line()])
    code, out, err = run_cli(
        ["eval", ds, "--results", res, "--out", tmp_path / "rep.json", "--vsd", "off", "--quiet"], capsys
    )
    assert code == 0, err
    rep = json.loads((tmp_path / "rep.json").read_text())
    assert rep["overall"]["add_0.1d"] == pytest.approx(1.0)


# ---------------------------------------------------------------------------------------------- 1-4 paths


def test_eval_and_refine_reject_a_missing_dataset_folder(tmp_path, capsys):
    res = write_csv(tmp_path / "r.csv", [est_line()])
    cli_error(["eval", tmp_path / "nope", "--results", res, "--out", tmp_path / "o.json"], capsys, "nope", "not found")
    cli_error(["refine", tmp_path / "nope", "--init", res, "--out", tmp_path / "o.csv"], capsys, "nope")


def test_eval_and_refine_reject_a_missing_csv_and_write_no_output(ds, tmp_path, capsys):
    cli_error(["eval", ds, "--results", tmp_path / "none.csv", "--out", tmp_path / "o.json"], capsys, "none.csv")
    cli_error(["refine", ds, "--init", tmp_path / "none.csv", "--out", tmp_path / "o.csv"], capsys, "none.csv")
    assert not (tmp_path / "o.json").exists() and not (tmp_path / "o.csv").exists()


def test_read_results_csv_rejects_a_folder_or_a_non_utf8_file(tmp_path):
    (tmp_path / "dir.csv").mkdir()
    raises_naming(BopFormatError, lambda: read_results_csv(tmp_path / "dir.csv"), "dir.csv")
    (tmp_path / "bin.csv").write_bytes(b"\xff\xfe\x00garbage\x80\x81")
    raises_naming(BopFormatError, lambda: read_results_csv(tmp_path / "bin.csv"), "bin.csv")


def test_models_import_rejects_a_missing_mesh_file(tmp_path, capsys):
    cli_error(["models", "import", tmp_path / "ghost.ply", "--out", tmp_path / "models"], capsys, "ghost.ply")
    assert not (tmp_path / "models" / "models_info.json").exists()


# ---------------------------------------------------------------------------------------------- 5-13 JSON

_CAM_TEXT = json.dumps(
    {
        "0": {"cam_K": K.reshape(9).tolist(), "depth_scale": 1.0},
        "1": {"cam_K": K.reshape(9).tolist(), "depth_scale": 0.1},
    },
    indent=1,
)


@FAST
@given(cut=st.integers(0, len(_CAM_TEXT.rstrip()) - 1))
def test_load_scene_camera_rejects_json_truncated_at_any_offset(cut):
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "scene_camera.json"
        p.write_text(_CAM_TEXT[:cut])
        msg = raises_naming(BopFormatError, lambda: load_scene_camera(p), "scene_camera.json")
        assert "invalid JSON" in msg or "must be" in msg


@FAST
@given(pos=st.integers(0, len(_CAM_TEXT) - 1), byte=st.integers(0, 255))
def test_load_scene_camera_byte_corruption_errors_or_yields_valid_cameras(pos, byte):
    data = bytearray(_CAM_TEXT.encode())
    data[pos] = byte
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "scene_camera.json"
        p.write_bytes(bytes(data))
        try:
            cams = load_scene_camera(p)
        except BopFormatError as err:
            assert "scene_camera.json" in str(err) and "\n" not in str(err)
            return
        # Accepted: a still-valid file (e.g. a digit changed); whatever is returned is usable.
        for cam in cams.values():
            assert cam["cam_K"].shape == (3, 3) and np.all(np.isfinite(cam["cam_K"]))
            assert cam["depth_scale"] is None or cam["depth_scale"] > 0


def test_load_scene_gt_rejects_json_not_keyed_by_image_id(tmp_path):
    p = tmp_path / "scene_gt.json"
    p.write_text("[1, 2, 3]")
    raises_naming(BopFormatError, lambda: load_scene_gt(p), "scene_gt.json", "keyed by image id")
    p.write_text('{"abc": []}')
    raises_naming(BopFormatError, lambda: load_scene_gt(p), "scene_gt.json", "abc")


def _gt(**e):
    d = {"obj_id": 1, "cam_R_m2c": R0.reshape(9).tolist(), "cam_t_m2c": T0.tolist()}
    d.update(e)
    return {k: v for k, v in d.items() if v is not None}


def test_load_scene_gt_rejects_missing_obj_id_bad_rotation_or_bad_t(tmp_path):
    p = tmp_path / "scene_gt.json"
    p.write_text(json.dumps({"3": [_gt(), _gt(obj_id=None)]}))
    raises_naming(BopFormatError, lambda: load_scene_gt(p), "scene_gt.json", "im 3 gt 1", "obj_id")
    p.write_text(json.dumps({"3": [_gt(cam_R_m2c=[1, 0, 0, 0, 2, 0, 0, 0, 1])]}))
    raises_naming(BopFormatError, lambda: load_scene_gt(p), "im 3 gt 0", "cam_R_m2c")
    p.write_text(json.dumps({"3": [_gt(cam_t_m2c=[0, "x", 500])]}))
    raises_naming(BopFormatError, lambda: load_scene_gt(p), "im 3 gt 0", "cam_t_m2c")


def test_load_models_info_rejects_a_negative_or_missing_diameter(tmp_path):
    p = tmp_path / "models_info.json"
    p.write_text('{"4": {"diameter": -3}}')
    raises_naming(BopFormatError, lambda: load_models_info(p), "models_info.json", "obj 4", "diameter")
    p.write_text('{"4": {"min_x": 0}}')
    raises_naming(BopFormatError, lambda: load_models_info(p), "obj 4", "diameter")


def test_load_test_targets_rejects_a_non_list_or_negative_inst_count(tmp_path):
    p = tmp_path / "test_targets_bop19.json"
    p.write_text('{"a": 1}')
    raises_naming(BopFormatError, lambda: load_test_targets(p), "test_targets_bop19.json", "list")
    p.write_text('[{"scene_id": 0, "im_id": 0, "obj_id": 1, "inst_count": -1}]')
    raises_naming(BopFormatError, lambda: load_test_targets(p), "target 0", "inst_count")


def test_load_json_rejects_a_file_that_is_not_utf8(tmp_path):
    p = tmp_path / "scene_gt.json"
    p.write_bytes(b'{"0": [\xff\xfe]}')
    raises_naming(BopFormatError, lambda: load_json(p), "scene_gt.json", "cannot read")


# ---------------------------------------------------------------------------------------------- 14-25 CSV


def test_eval_rejects_a_csv_row_with_the_wrong_field_count(ds, tmp_path, capsys):
    res = write_csv(tmp_path / "r.csv", [est_line(), "0,0,1,1.0,1 0 0 0 1 0 0 0 1,0 0 500"])
    cli_error(["eval", ds, "--results", res, "--out", tmp_path / "o.json"], capsys, "r.csv:3", "7", "got 6")
    assert not (tmp_path / "o.json").exists()


@pytest.mark.parametrize(
    "rows, needles",
    [
        ([est_line(score="high")], ["x.csv:1", "score"]),  # 15
        (["a" + est_line()], ["x.csv:1", "scene_id"]),  # 15
        ([est_line(t=[0, float("nan"), 500])], ["x.csv:1", "t", "NaN"]),  # 16
        ([est_line(R=[1, 0, 0, 0, 1, 0, 0, 0, float("inf")])], ["x.csv:1", "R", "infinite"]),  # 17
        ([est_line(R=np.diag([1.0, 1.0, -1.0]))], ["x.csv:1", "determinant"]),  # 19
        ([est_line(), est_line(obj=2), est_line()], ["x.csv:3", "duplicate of line 1"]),  # 21
        ([est_line(time=0.5), est_line(obj=2, time=0.7)], ["x.csv:2", "time", "line 1"]),  # 22
        ([est_line(im=-1)], ["x.csv:1", "im_id", "negative"]),  # 23
    ],
)
def test_parse_results_lines_rejects_a_bad_row_naming_file_line_and_field(rows, needles):
    raises_naming(BopFormatError, lambda: parse_results_lines(rows, "x.csv"), *needles)


def test_eval_rejects_a_non_orthonormal_rotation_in_the_csv(ds, tmp_path, capsys):
    R = np.array([[1.0, 0.1, 0], [0, 1, 0], [0, 0, 1]])
    res = write_csv(tmp_path / "r.csv", [est_line(R=R)])
    cli_error(["eval", ds, "--results", res, "--out", tmp_path / "o.json"], capsys, "r.csv:2", "orthonormal")


def test_eval_and_refine_reject_translations_that_look_like_metres(ds, tmp_path, capsys):
    res = write_csv(tmp_path / "r.csv", [est_line(t=[0.01, 0.0, 0.5])])
    cli_error(["refine", ds, "--init", res, "--out", tmp_path / "o.csv"], capsys, "r.csv", "metres")
    cli_error(["eval", ds, "--results", res, "--out", tmp_path / "o.json"], capsys, "r.csv", "metres")
    assert not (tmp_path / "o.csv").exists()


_CSV_ALPHABET = st.sampled_from(list("0123456789 ,.-+eEnaifNI\t") + ["1e308", "nan", "inf", "1 0 0 0 1 0 0 0 1"])


@FAST
@given(
    lines=st.lists(st.lists(_CSV_ALPHABET, max_size=40).map("".join), min_size=1, max_size=4), keep_good=st.booleans()
)
def test_parse_results_lines_on_garbage_errors_or_yields_valid_poses(lines, keep_good):
    rows = ([est_line()] if keep_good else []) + lines
    try:
        ests = parse_results_lines(rows, "g.csv")
    except BopFormatError as err:
        assert str(err).startswith("g.csv") and "\n" not in str(err)
        return
    for e in ests:  # whatever is accepted is a valid estimate
        assert np.all(np.isfinite(e.R)) and np.all(np.isfinite(e.t))
        assert np.abs(e.R @ e.R.T - np.eye(3)).max() < 1e-3 and abs(np.linalg.det(e.R) - 1) < 1e-2


_GOOD_ROWS = [est_line(im=i, obj=o, t=[10.0 * i, -5.0 * o, 400.0 + i], time=0.25 + i) for i in range(2) for o in (1, 2)]
_GOOD_TEXT = "scene_id,im_id,obj_id,score,R,t,time\n" + "\n".join(_GOOD_ROWS) + "\n"


@FAST
@given(cut=st.integers(0, len(_GOOD_TEXT) - 1))
def test_read_results_csv_truncated_anywhere_errors_or_gives_exact_prefix(cut):
    """A truncated CSV is refused, or is a prefix whose rows equal the original's. Only a cut inside
    the last field (time, seconds) can change a value, and never a pose."""
    full = parse_results_lines(_GOOD_TEXT.splitlines(), "full")
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "cut.csv"
        p.write_text(_GOOD_TEXT[:cut])
        try:
            ests = read_results_csv(p)
        except BopFormatError as err:
            assert "cut.csv" in str(err)
            return
    assert len(ests) <= len(full)
    for a, b in zip(ests, full):
        assert (a.scene_id, a.im_id, a.obj_id, a.score) == (b.scene_id, b.im_id, b.obj_id, b.score)
        assert np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t)
    for a, b in zip(ests[:-1], full):
        assert a.time == b.time


# ---------------------------------------------------------------------------------------------- 26-36 meshes


@pytest.fixture(scope="module")
def ply_bytes(tmp_path_factory):
    p = tmp_path_factory.mktemp("ply") / "box.ply"
    save_ply(box_mesh(), p)
    return p.read_bytes()


@FAST
@given(frac=st.floats(0.0, 0.999))
def test_load_mesh_rejects_a_ply_truncated_at_any_offset(ply_bytes, frac):
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "cut.ply"
        p.write_bytes(ply_bytes[: int(frac * len(ply_bytes))])
        raises_naming(MeshError, lambda: load_mesh(p), "cut.ply")


@pytest.mark.parametrize("kind", ["no_faces", "quads", "nan", "degenerate", "index", "ascii_garbage"])
def test_load_mesh_rejects_a_malformed_ply_naming_the_problem(tmp_path, kind):
    V, F = box_arrays()
    needles = {
        "no_faces": "no faces",
        "quads": "triangle",
        "nan": "NaN",
        "degenerate": "zero area",
        "index": "out of range",
        "ascii_garbage": "bad number",
    }[kind]
    if kind == "no_faces":
        text = ascii_ply(V, F[:0])
    elif kind == "quads":
        text = ascii_ply(V, F, extra_face_rows=["4 0 1 3 2", "4 4 6 7 5"])
    elif kind == "nan":
        V = V.copy()
        V[2, 1] = np.nan
        text = ascii_ply(V, F)
    elif kind == "degenerate":
        text = ascii_ply(V, F, extra_face_rows=["3 0 0 1"] * 10 + ["3 0 1 3"])
    elif kind == "index":
        text = ascii_ply(V, F, extra_face_rows=["3 0 1 99"])
    else:
        text = ascii_ply(V, F).replace("-20.0", "-2O.0", 1)
    p = tmp_path / f"{kind}.ply"
    p.write_text(text)
    raises_naming(MeshError, lambda: load_mesh(p), f"{kind}.ply", needles)


def test_models_import_rejects_a_metre_mesh_and_accepts_it_with_scale(tmp_path, capsys):
    save_ply(box_mesh(scale=0.001), tmp_path / "m.ply")
    cli_error(
        ["models", "import", tmp_path / "m.ply", "--out", tmp_path / "models"],
        capsys,
        "m.ply",
        "metres",
        "--scale 1000",
    )
    assert not (tmp_path / "models").exists()
    code, _, err = run_cli(
        ["models", "import", tmp_path / "m.ply", "--out", tmp_path / "models", "--scale", "1000"], capsys
    )
    assert code == 0, err
    assert load_mesh(tmp_path / "models" / "obj_000001.ply").diameter == pytest.approx(
        np.linalg.norm([40, 30, 20]), rel=1e-5
    )


@FAST
@given(data=st.binary(min_size=0, max_size=200))
def test_load_mesh_rejects_random_bytes_as_ply_or_obj(data):
    with tempfile.TemporaryDirectory() as d:
        for name in ("junk.ply", "junk.obj"):
            p = Path(d) / name
            p.write_bytes(data)
            raises_naming(MeshError, lambda: load_mesh(p), name)


def test_load_mesh_rejects_an_obj_without_valid_faces(tmp_path):
    p = tmp_path / "pts.obj"
    p.write_text("v 0 0 0\nv 10 0 0\nv 0 10 0\n")
    raises_naming(MeshError, lambda: load_mesh(p), "pts.obj")
    p.write_text("v 0 0 0\nv 10 0 0\nv 0 10 0\nf 1 2 9\n")
    raises_naming(MeshError, lambda: load_mesh(p), "pts.obj")


def test_load_mesh_rejects_a_texture_path_outside_the_model_folder(tmp_path):
    """`comment TextureFile ../secret.png` must not make scflow read a file outside the model folder."""
    from PIL import Image

    Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(tmp_path / "secret.png")
    V, F = box_arrays()
    lines = (
        [
            "ply",
            "format ascii 1.0",
            "comment TextureFile ../secret.png",
            f"element vertex {len(V)}",
            "property float x",
            "property float y",
            "property float z",
            "property float texture_u",
            "property float texture_v",
            f"element face {len(F)}",
            "property list uchar int vertex_indices",
            "end_header",
        ]
        + [f"{x} {y} {z} 0.5 0.5" for x, y, z in V]
        + [f"3 {a} {b} {c}" for a, b, c in F]
    )
    (tmp_path / "models").mkdir()
    p = tmp_path / "models" / "obj_000001.ply"
    p.write_text("\n".join(lines) + "\n")
    raises_naming(MeshError, lambda: load_mesh(p), "obj_000001.ply", "TextureFile")
    p.write_text(p.read_text().replace("../secret.png", "/etc/passwd"))
    raises_naming(MeshError, lambda: load_mesh(p), "obj_000001.ply", "TextureFile")


# ---------------------------------------------------------------------------------------------- 37-45 images, K


@pytest.fixture(scope="module")
def png_bytes(tmp_path_factory):
    p = tmp_path_factory.mktemp("png") / "a.png"
    IMG.write_rgb(p, np.random.default_rng(1).integers(0, 256, (H, W, 3), np.uint8))
    return p.read_bytes()


@FAST
@given(frac=st.floats(0.0, 0.98))
def test_read_rgb_rejects_a_truncated_png(png_bytes, frac):
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "cut.png"
        p.write_bytes(png_bytes[: int(frac * len(png_bytes))])
        raises_naming(BopFormatError, lambda: IMG.read_rgb(p), "cut.png")


def test_split_rgb_rejects_a_png_of_random_bytes(ds):
    p = ds / "test" / "000000" / "rgb" / "000000.png"
    p.write_bytes(os.urandom(300))
    raises_naming(BopFormatError, lambda: BopDataset(ds).split("test").rgb(0, 0), "000000.png", "decode")


def test_split_rgb_rejects_an_image_of_the_wrong_size_for_camera_json(ds):
    p = ds / "test" / "000000" / "rgb" / "000000.png"
    IMG.write_rgb(p, np.zeros((H // 2, W // 2, 3), np.uint8))
    raises_naming(BopFormatError, lambda: BopDataset(ds).split("test").rgb(0, 0), "000000.png", f"{W}x{H}")


def test_split_rgb_rejects_wrong_size_for_intrinsics_without_camera_json(tmp_path):
    ds = make_dataset(tmp_path / "ds", camera_json=False)
    IMG.write_rgb(ds / "test" / "000000" / "rgb" / "000000.png", np.zeros((60, 80, 3), np.uint8))
    raises_naming(BopFormatError, lambda: BopDataset(ds).split("test").rgb(0, 0), "cam_K", "80x60", "does not match")


def test_read_rgb_reads_a_gray_alpha_png_as_gray_in_three_channels(tmp_path):
    """Documented pass-through: gray(+alpha) images are read as gray repeated to 3 channels."""
    from PIL import Image

    g = (np.arange(H * W) % 251).astype(np.uint8).reshape(H, W)
    Image.fromarray(np.dstack([g, np.full_like(g, 200)]), mode="LA").save(tmp_path / "ga.png")
    rgb = IMG.read_rgb(tmp_path / "ga.png")
    assert rgb.shape == (H, W, 3) and np.array_equal(rgb[..., 0], g) and np.array_equal(rgb[..., 2], g)


def test_split_depth_rejects_3_channel_8_bit_or_wrongly_sized_depth(ds):
    sp = BopDataset(ds).split("test")
    assert sp.depth(0, 0)[5, 5] == 500.0
    p = ds / "test" / "000000" / "depth" / "000000.png"
    IMG.write_rgb(p, np.full((H, W, 3), 7, np.uint8))
    raises_naming(BopFormatError, lambda: sp.depth(0, 0), "000000.png", "3 channels")
    IMG.write_rgb(p, np.full((H, W), 7, np.uint8))
    raises_naming(BopFormatError, lambda: sp.depth(0, 0), "000000.png", "16-bit")
    IMG.write_depth(p, np.full((H // 2, W), 500.0))
    raises_naming(BopFormatError, lambda: sp.depth(0, 0), "000000.png", f"{W}x{H // 2}")


def _write_cam(ds, entry):
    p = ds / "test" / "000000" / "scene_camera.json"
    p.write_text(json.dumps({"0": entry}))
    return p


@pytest.mark.parametrize(
    "Kbad, needle",
    [
        ([200, 0, 79.5, 0, 200, 59.5, 0, 0, 0], "cam_K"),  # singular: last row zero
        ([200, 0, 79.5, 0, 0, 59.5, 0, 0, 1], "focal"),  # fy = 0
        ([200, 0, 79.5, 200, 200, 59.5, 0, 0, 1], "cam_K"),  # not upper-triangular
    ],
)
def test_load_scene_camera_rejects_singular_or_malformed_intrinsics(ds, Kbad, needle):
    p = _write_cam(ds, {"cam_K": Kbad, "depth_scale": 1.0})
    raises_naming(BopFormatError, lambda: load_scene_camera(p), "scene_camera.json", "im 0", needle)


def test_validate_camera_rejects_intrinsics_that_do_not_match_the_image(ds):
    raises_naming(
        BopFormatError, lambda: validate_camera(K, 100, 50, "cam.json: im 0"), "cam.json: im 0", "cam_K", "100x50"
    )
    validate_camera(K, W, H, "ok")  # the good camera passes
    for w, h in ((W // 2, H // 2), (W // 4, H // 4)):  # K of an image 2x / 4x this size
        raises_naming(BopFormatError, lambda: validate_camera(K, w, h, "c"), f"{w}x{h}", "does not match")
    # A cropped image with a correctly adjusted K: principal point far from the centre but inside the image.
    crop = K.copy()
    crop[0, 2], crop[1, 2] = 0.15 * W, 0.97 * H
    validate_camera(crop, W, H, "crop")
    validate_camera(K, 2 * W, 2 * H, "half-size K")  # cx at W/4: looks like a crop, accepted
    for cx, cy in ((0.09 * W, H / 2), (0.91 * W, H / 2), (-1.0, H / 2), (W / 2, H + 0.0), (W / 2, -0.5)):
        bad = K.copy()
        bad[0, 2], bad[1, 2] = cx, cy
        raises_naming(BopFormatError, lambda: validate_camera(bad, W, H, "c"), "cam_K", "principal point")
    _write_cam(ds, {"cam_K": [200, 0, 325.0, 0, 200, 250.0, 0, 0, 1], "depth_scale": 1.0})
    raises_naming(
        BopFormatError, lambda: BopDataset(ds).split("test").rgb(0, 0), "scene_camera.json", "principal point"
    )


def test_split_depth_rejects_missing_depth_scale_and_eval_turns_off_vsd(ds):
    _write_cam(ds, {"cam_K": K.reshape(9).tolist()})
    sp = BopDataset(ds).split("test")
    Kr, scale = sp.camera(0, 0)  # RGB-only use (refinement) still works
    assert np.array_equal(Kr, K) and scale is None
    assert sp.rgb(0, 0).shape == (H, W, 3)
    raises_naming(BopFormatError, lambda: sp.depth(0, 0), "scene_camera.json", "im 0", "depth_scale")
    # eval with vsd="auto" says why VSD is off instead of guessing a scale
    from scflow.eval import evaluate_detailed

    with pytest.warns(RuntimeWarning, match="depth_scale"):
        res = evaluate_detailed(ds, "test", [PoseEstimate(0, 0, 1, 1.0, R0, T0)], vsd="auto")
    assert res.report["meta"]["vsd"] is False


@pytest.mark.parametrize("value", [0.0, -1.0, "x"])
def test_load_scene_camera_rejects_non_positive_or_non_numeric_depth_scale(ds, value):
    p = _write_cam(ds, {"cam_K": K.reshape(9).tolist(), "depth_scale": value})
    raises_naming(BopFormatError, lambda: load_scene_camera(p), "scene_camera.json", "depth_scale")


# ---------------------------------------------------------------------------------------------- 46-49 layout


def test_eval_and_refine_reject_an_empty_split(ds, tmp_path, capsys):
    (ds / "empty").mkdir()
    (ds / "empty" / "000000").mkdir()  # a scene folder with nothing in it
    res = write_csv(tmp_path / "r.csv", [est_line()])
    cli_error(["eval", ds, "--split", "empty", "--results", res, "--out", tmp_path / "o.json"], capsys, "empty")
    (ds / "empty" / "000000").rmdir()
    cli_error(
        ["eval", ds, "--split", "empty", "--results", res, "--out", tmp_path / "o.json"],
        capsys,
        "empty",
        "no scene folders",
    )
    cli_error(
        ["refine", ds, "--split", "empty", "--init", res, "--out", tmp_path / "o.csv"],
        capsys,
        "empty",
        "no scene folders",
    )
    assert not (tmp_path / "o.json").exists()


def test_eval_and_split_reject_a_split_name_escaping_the_dataset_root(ds, tmp_path, capsys):
    make_dataset(tmp_path / "other")
    res = write_csv(tmp_path / "r.csv", [est_line()])
    for name in ("../other/test", "..", "/etc", "test/../../other/test"):
        cli_error(["eval", ds, "--split", name, "--results", res, "--out", tmp_path / "o.json"], capsys, "split")
        raises_naming(BopFormatError, lambda: BopDataset(ds).split(name), "split")


def test_dataset_rejects_a_models_folder_escaping_the_dataset_root(ds, tmp_path):
    for name in ("../x", "/tmp", "a/../../b"):
        raises_naming(BopFormatError, lambda: BopDataset(ds, models_subdir=name), "models folder")


def test_split_rejects_out_of_range_or_non_integer_ids_in_paths(ds):
    sp = BopDataset(ds).split("test")
    for bad in (-1, 10**7, 1.5, True, "../0"):
        with pytest.raises(BopFormatError):
            sp.rgb(0, bad)
        with pytest.raises(BopFormatError):
            sp.scene_dir(bad)
    with pytest.raises(BopFormatError):
        sp.mask(0, 0, -3)


# ---------------------------------------------------------------------------------------------- 50-53 init poses


def _problems(t, R=np.eye(3), hw=(H, W)):
    import torch

    from scflow.refine import instance_problems

    V, _ = box_arrays()
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return instance_problems(
        torch.as_tensor(V[None], dtype=torch.float64),
        torch.as_tensor(T[None]),
        torch.as_tensor(K[None]),
        torch.tensor([hw]),
    )[0]


def test_instance_problems_flags_behind_outside_tiny_or_nan_init_poses():
    assert _problems(T0) is None
    assert "behind the camera" in _problems([0, 0, -500.0])
    assert "behind the camera" in _problems([0, 0, 5.0])  # straddles the camera plane
    assert "outside" in _problems([5000.0, 0, 500.0])
    assert "px" in _problems([0, 0, 50000.0])  # the box is ~0.1 px: a few pixels at most
    assert "NaN" in _problems([0, float("nan"), 500.0])


# ---------------------------------------------------------------------------------------------- 54-59 refine


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    import torch

    from scflow.checkpoint import save_checkpoint
    from scflow.config import get_preset
    from scflow.model.scflow import SCFlow

    torch.manual_seed(0)
    cfg, _ = get_preset("tiny", object_ids=(1,))
    stem = tmp_path_factory.mktemp("ckpt") / "tiny"
    save_checkpoint(stem, SCFlow(cfg), cfg, {"object_ids": [1], "diameters": [54.0], "symmetric": [False]})
    return stem


def test_refine_rejects_an_init_row_for_an_image_not_in_the_split(ds, tmp_path, tiny_ckpt, capsys):
    res = write_csv(tmp_path / "r.csv", [est_line(), est_line(im=7)])
    cli_error(
        [
            "refine",
            ds,
            "--init",
            res,
            "--out",
            tmp_path / "o.csv",
            "--checkpoint",
            tiny_ckpt,
            "--device",
            "cpu",
            "--no-progress",
        ],
        capsys,
        "r.csv",
        "image 7",
    )
    assert not (tmp_path / "o.csv").exists()


def test_refine_rejects_a_truncated_checkpoint_naming_its_weights_file(ds, tmp_path, tiny_ckpt, capsys):
    import shutil

    stem = tmp_path / "cut"
    shutil.copy(str(tiny_ckpt) + ".json", str(stem) + ".json")
    data = Path(str(tiny_ckpt) + ".safetensors").read_bytes()
    Path(str(stem) + ".safetensors").write_bytes(data[: len(data) // 2])
    res = write_csv(tmp_path / "r.csv", [est_line()])
    cli_error(
        ["refine", ds, "--init", res, "--out", tmp_path / "o.csv", "--checkpoint", stem, "--device", "cpu"],
        capsys,
        "cut.safetensors",
    )


def test_refine_rejects_a_checkpoint_of_another_architecture(ds, tmp_path, tiny_ckpt, capsys):
    import shutil

    stem = tmp_path / "arch"
    doc = json.loads(Path(str(tiny_ckpt) + ".json").read_text())
    doc["arch"] = "raft"
    Path(str(stem) + ".json").write_text(json.dumps(doc))
    shutil.copy(str(tiny_ckpt) + ".safetensors", str(stem) + ".safetensors")
    res = write_csv(tmp_path / "r.csv", [est_line()])
    cli_error(
        ["refine", ds, "--init", res, "--out", tmp_path / "o.csv", "--checkpoint", stem, "--device", "cpu"],
        capsys,
        "arch.json",
        "architecture",
    )


def test_refine_rejects_untrained_objects_unless_class_agnostic(ds, tmp_path, tiny_ckpt, capsys):
    """A per-class checkpoint refuses an object it was not trained on; a class-agnostic one (tiny_ckpt) refines
    it as a novel object, with a note."""
    import torch

    from scflow.checkpoint import save_checkpoint
    from scflow.config import get_preset
    from scflow.model.scflow import SCFlow

    torch.manual_seed(0)
    cfg, _ = get_preset("tiny", object_ids=(1,), class_agnostic=False)
    per_class = tmp_path / "per_class"
    save_checkpoint(per_class, SCFlow(cfg), cfg, {"object_ids": [1], "diameters": [54.0], "symmetric": [False]})
    save_ply(box_mesh(), ds / "models" / "obj_000009.ply")
    res = write_csv(tmp_path / "r.csv", [est_line(obj=9)])
    cli_error(
        [
            "refine",
            ds,
            "--init",
            res,
            "--out",
            tmp_path / "o.csv",
            "--checkpoint",
            per_class,
            "--device",
            "cpu",
            "--no-progress",
        ],
        capsys,
        "[9]",
        "not trained",
        "per-class",
    )
    assert not (tmp_path / "o.csv").exists()
    code, _, err = run_cli(
        [
            "refine",
            ds,
            "--init",
            res,
            "--out",
            tmp_path / "o.csv",
            "--checkpoint",
            tiny_ckpt,
            "--device",
            "cpu",
            "--no-progress",
            "--iters",
            "1",
        ],
        capsys,
    )
    assert code == 0 and "not trained on object(s) [9]; it is class-agnostic" in err, err
    assert len(read_results_csv(tmp_path / "o.csv")) == 1


def test_refine_rejects_a_checkpoint_that_does_not_exist(ds, tmp_path, capsys):
    res = write_csv(tmp_path / "r.csv", [est_line()])
    cli_error(
        [
            "refine",
            ds,
            "--init",
            res,
            "--out",
            tmp_path / "o.csv",
            "--checkpoint",
            tmp_path / "no_ckpt",
            "--device",
            "cpu",
        ],
        capsys,
        "no_ckpt",
    )


@pytest.mark.parametrize("opt, val", [("--iters", "0"), ("--cycles", "0"), ("--batch-size", "0")])
def test_refine_rejects_zero_iters_cycles_or_batch_size(ds, tmp_path, tiny_ckpt, capsys, opt, val):
    res = write_csv(tmp_path / "r.csv", [est_line()])
    cli_error(
        [
            "refine",
            ds,
            "--init",
            res,
            "--out",
            tmp_path / "o.csv",
            "--checkpoint",
            tiny_ckpt,
            "--device",
            "cpu",
            "--no-progress",
            opt,
            val,
        ],
        capsys,
        opt,
    )


def test_eval_rejects_a_csv_object_missing_from_the_models(ds, tmp_path, capsys):
    res = write_csv(tmp_path / "r.csv", [est_line(), est_line(obj=5)])
    cli_error(
        ["eval", ds, "--results", res, "--out", tmp_path / "o.json", "--vsd", "off"], capsys, "r.csv:3", "object 5"
    )


def test_refine_passes_through_unusable_pose_end_to_end(ds, tmp_path, tiny_ckpt, capsys):
    """The documented pass-through: an unusable row is written unchanged, with one warning line for it."""
    rows = [est_line(), est_line(obj=1, t=[0, 0, -400.0], score=0.3)]
    res = write_csv(tmp_path / "r.csv", rows)
    code, out, err = run_cli(
        [
            "refine",
            ds,
            "--init",
            res,
            "--out",
            tmp_path / "o.csv",
            "--checkpoint",
            tiny_ckpt,
            "--device",
            "cpu",
            "--no-progress",
            "--iters",
            "1",
        ],
        capsys,
    )
    assert code == 0, err
    got = read_results_csv(tmp_path / "o.csv")
    assert len(got) == 2 and np.array_equal(got[1].t, [0, 0, -400.0]) and got[1].score == 0.3
    warn = [ln for ln in err.splitlines() if "row 2" in ln]
    assert len(warn) == 1 and "behind the camera" in warn[0] and "r.csv" in warn[0]


# ---------------------------------------------------------------------------------------------- real process


def test_subprocess_one_line_no_traceback(ds, tmp_path):
    """`python -m scflow` end to end: exit 2, one stderr line, no traceback."""
    res = write_csv(tmp_path / "r.csv", [est_line(), "1,2,3"])
    p = subprocess.run(
        [sys.executable, "-m", "scflow", "eval", str(ds), "--results", str(res), "--out", str(tmp_path / "o.json")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 2, p.stderr
    assert "Traceback" not in p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "r.csv:3" in lines[0] and lines[0].startswith("scflow eval: error:")


def test_errors_are_typed():
    assert issubclass(BopFormatError, InputError) and issubclass(MeshError, InputError)
    assert issubclass(CheckpointError, ScflowError) and issubclass(InputError, ValueError)
    e = BopFormatError("f.csv:3", "bad")
    assert str(e) == "f.csv:3: bad" and e.where == "f.csv:3"


def test_written_results_cannot_hold_nan(tmp_path):
    e = PoseEstimate(0, 0, 1, 1.0, R0, np.array([0, np.nan, 500.0]), 0.1)
    raises_naming(InputError, lambda: write_results_csv(tmp_path / "x.csv", [e]), "x.csv", "estimate 0", "nan")
    assert not (tmp_path / "x.csv").exists()
    assert math.isfinite(read_results_csv(write_csv(tmp_path / "y.csv", [est_line()]))[0].time)


def test_refine_and_eval_refuse_an_output_path_that_is_a_directory_before_any_work(tmp_path, capsys):
    # `scflow refine ... --out DIR` used to run the whole refinement and then die with an IsADirectoryError
    # traceback; now both commands check their output paths first and exit 2 naming the path.
    from scflow.assets import demo_dataset_dir
    from scflow.cli import main

    ds = demo_dataset_dir()
    init = tmp_path / "init.csv"
    assert main(["perturb", str(ds), "--split", "test", "--out", str(init), "--seed", "1"]) == 0
    busy = tmp_path / "a_folder"
    busy.mkdir()
    capsys.readouterr()
    assert (
        main(
            [
                "refine",
                str(ds),
                "--split",
                "test",
                "--init",
                str(init),
                "--out",
                str(busy),
                "--checkpoint",
                "demo",
                "--no-progress",
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert "a_folder" in err and "is a directory" in err and len(err.strip().splitlines()) == 1
    assert main(["eval", str(ds), "--split", "test", "--results", str(init), "--out", str(busy)]) == 2
    assert (
        main(
            [
                "eval",
                str(ds),
                "--split",
                "test",
                "--results",
                str(init),
                "--out",
                str(tmp_path / "r.json"),
                "--errors",
                str(busy),
            ]
        )
        == 2
    )
    assert not (tmp_path / "r.json").exists()

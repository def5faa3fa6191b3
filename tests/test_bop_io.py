"""BOP JSON, models_info + symmetries, scene files, images, results CSV and the dataset reader."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from scflow.bop.dataset import BopDataset, GtInstance
from scflow.bop.images import read_depth, read_mask, read_rgb, write_depth, write_mask, write_rgb
from scflow.bop.jsonio import load_json, save_json
from scflow.bop.models import (
    ModelInfo,
    is_symmetric,
    load_models,
    load_models_info,
    model_path,
    save_models_info,
    symmetry_transformations,
)
from scflow.bop.results import PoseEstimate, read_results_csv, write_results_csv
from scflow.bop.scene import (
    Target,
    load_scene_camera,
    load_scene_gt,
    load_scene_gt_info,
    load_test_targets,
    save_scene_camera,
    save_scene_gt,
    save_scene_gt_info,
    save_test_targets,
)
from scflow.errors import BopFormatError


def test_json_int_keys_and_bop_layout(tmp_path):
    save_json(tmp_path / "a.json", {10: [1, 2], 2: {"b": 1, "a": np.float32(0.5)}})
    text = (tmp_path / "a.json").read_text()
    assert text.splitlines() == ["{", '  "2": {"a": 0.5, "b": 1},', '  "10": [1, 2]', "}"]
    assert load_json(tmp_path / "a.json") == {2: {"a": 0.5, "b": 1}, 10: [1, 2]}
    assert load_json(tmp_path / "a.json", keys_to_int=False) == {"2": {"a": 0.5, "b": 1}, "10": [1, 2]}
    (tmp_path / "bad.json").write_text('{\n  "1": [1, 2,\n}')
    with pytest.raises(BopFormatError, match=r"bad.json:3: invalid JSON"):
        load_json(tmp_path / "bad.json")
    with pytest.raises(BopFormatError, match="not found"):
        load_json(tmp_path / "none.json")


def _rz(deg):
    return Rotation.from_euler("z", deg, degrees=True).as_matrix()


def test_models_info_roundtrip_and_errors(tmp_path):
    S = np.eye(4)
    S[:3, :3] = _rz(180)
    S[:3, 3] = [0, 0, 5]
    infos = {
        1: ModelInfo(100.0, np.array([-1.0, -2, -3]), np.array([2.0, 4, 6])),
        7: ModelInfo(50.0, np.zeros(3), np.ones(3), [S], [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]),
    }
    save_models_info(tmp_path / "models_info.json", infos)
    raw = json.loads((tmp_path / "models_info.json").read_text())
    assert set(raw["1"]) == {"diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z"}
    back = load_models_info(tmp_path / "models_info.json")
    np.testing.assert_allclose(back[7].symmetries_discrete[0], S)
    assert back[1].min.tolist() == [-1, -2, -3] and back[7].diameter == 50.0
    assert not is_symmetric(back[1]) and is_symmetric(back[7])
    for bad, msg in [
        ({"1": {"min_x": 0}}, "diameter"),
        ({"1": {"diameter": -3}}, "positive"),
        ({"1": {"diameter": 3, "symmetries_discrete": [[1, 2]]}}, "16 numbers"),
        ({"1": {"diameter": 3, "symmetries_continuous": [{"axis": [0, 0, 1]}]}}, "offset"),
        ({"x": {"diameter": 3}}, "object id"),
    ]:
        (tmp_path / "b.json").write_text(json.dumps(bad))
        with pytest.raises(BopFormatError, match=msg):
            load_models_info(tmp_path / "b.json")


def test_symmetry_transformations_match_toolkit_rules():
    assert len(symmetry_transformations({})) == 1
    S = np.eye(4)
    S[:3, :3] = _rz(180)
    S[:3, 3] = [1.0, 2.0, 3.0]
    disc = symmetry_transformations({"symmetries_discrete": [S.reshape(-1).tolist()]})
    assert len(disc) == 2
    np.testing.assert_array_equal(disc[0]["R"], np.eye(3))
    assert disc[1]["t"].shape == (3, 1) and disc[1]["t"].ravel().tolist() == [1, 2, 3]
    axis, off = np.array([1.0, 2.0, 2.0]), np.array([5.0, -1.0, 0.5])
    cont = {"symmetries_continuous": [{"axis": axis.tolist(), "offset": off.tolist()}]}
    tr = symmetry_transformations(cont, 0.01)
    n = math.ceil(math.pi / 0.01)
    assert n == 315 and len(tr) == n
    for i in (0, 1, 100, 314):  # independent construction: scipy rotvec, t = offset - R offset
        R = Rotation.from_rotvec(axis / 3.0 * i * 2 * math.pi / n).as_matrix()
        np.testing.assert_allclose(tr[i]["R"], R, atol=1e-12)
        np.testing.assert_allclose(tr[i]["t"].ravel(), off - R @ off, atol=1e-12)
    assert len(symmetry_transformations(cont, 0.1)) == 32
    both = symmetry_transformations({**cont, "symmetries_discrete": [S.reshape(-1).tolist()]}, 0.01)
    assert len(both) == 2 * n
    Rc = tr[7]["R"]
    np.testing.assert_allclose(both[n + 7]["R"], Rc @ S[:3, :3], atol=1e-12)
    np.testing.assert_allclose(both[n + 7]["t"].ravel(), Rc @ S[:3, 3] + tr[7]["t"].ravel(), atol=1e-12)
    info = ModelInfo(1.0, np.zeros(3), np.ones(3), [S], [])
    np.testing.assert_allclose(symmetry_transformations(info)[1]["R"], S[:3, :3])


def test_scene_files_roundtrip(tmp_path):
    K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])
    save_scene_camera(tmp_path / "c.json", {3: {"cam_K": K, "depth_scale": 0.1}})
    cam = load_scene_camera(tmp_path / "c.json")
    np.testing.assert_array_equal(cam[3]["cam_K"], K)
    assert cam[3]["depth_scale"] == 0.1
    R = _rz(30)
    save_scene_gt(tmp_path / "g.json", {3: [{"obj_id": 5, "cam_R_m2c": R, "cam_t_m2c": [1.0, 2.0, 800.0]}]})
    gt = load_scene_gt(tmp_path / "g.json")
    np.testing.assert_allclose(gt[3][0]["cam_R_m2c"], R, atol=1e-15)
    assert gt[3][0]["obj_id"] == 5 and gt[3][0]["cam_t_m2c"].shape == (3,)
    save_scene_gt_info(
        tmp_path / "i.json",
        {3: [{"bbox_obj": [1, 2, 3, 4], "bbox_visib": [-1, -1, -1, -1], "px_count_all": 10, "visib_fract": 0.5}]},
    )
    assert load_scene_gt_info(tmp_path / "i.json")[3][0]["bbox_obj"].tolist() == [1, 2, 3, 4]
    save_test_targets(tmp_path / "t.json", [Target(1, 3, 5, 2)])
    assert load_test_targets(tmp_path / "t.json") == [Target(1, 3, 5, 2)]
    (tmp_path / "bad.json").write_text(json.dumps({"3": [{"obj_id": 1, "cam_R_m2c": [2] * 9, "cam_t_m2c": [0, 0, 1]}]}))
    with pytest.raises(BopFormatError, match="im 3 gt 0.*cam_R_m2c.*rotation"):
        load_scene_gt(tmp_path / "bad.json")
    (tmp_path / "bad.json").write_text(json.dumps({"3": {"cam_K": [1, 2]}}))
    with pytest.raises(BopFormatError, match="im 3.*cam_K.*9 numbers"):
        load_scene_camera(tmp_path / "bad.json")


def test_images_roundtrip(tmp_path):
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (6, 8, 3), dtype=np.uint8)
    write_rgb(tmp_path / "a.png", rgb)
    np.testing.assert_array_equal(read_rgb(tmp_path / "a.png"), rgb)
    smooth = np.full((16, 16, 3), (200, 30, 90), np.uint8)
    write_rgb(tmp_path / "a.jpg", smooth)
    assert np.abs(read_rgb(tmp_path / "a.jpg").astype(int) - smooth).max() <= 3
    write_rgb(tmp_path / "g.png", rgb[:, :, 0])
    np.testing.assert_array_equal(read_rgb(tmp_path / "g.png"), np.repeat(rgb[:, :, :1], 3, 2))
    depth = rng.uniform(300, 2000, (5, 7)).astype(np.float32)
    depth[0, 0] = 0
    write_depth(tmp_path / "d.png", depth, 0.1)
    back = read_depth(tmp_path / "d.png", 0.1)
    assert back.dtype == np.float32 and np.abs(back - depth).max() <= 0.05 + 1e-4 and back[0, 0] == 0
    mask = rng.random((5, 7)) > 0.5
    write_mask(tmp_path / "m.png", mask)
    np.testing.assert_array_equal(read_mask(tmp_path / "m.png"), mask)
    (tmp_path / "bad.png").write_bytes(b"\x89PNG broken")
    with pytest.raises(BopFormatError, match="bad.png"):
        read_rgb(tmp_path / "bad.png")
    with pytest.raises(Exception, match="16 bits"):
        write_depth(tmp_path / "x.png", np.full((2, 2), 7000.0), 0.1)


def _est(scene=1, im=2, obj=3, score=0.9, deg=20.0, t=(10.0, -5.0, 700.0), time=0.25):
    return PoseEstimate(scene, im, obj, score, _rz(deg), np.array(t), time)


def test_results_roundtrip_exact(tmp_path):
    ests = [_est(), _est(obj=4, deg=1e-7, t=(1 / 3, 2e-9, 1234.5678901234)), _est(im=3, time=-1)]
    write_results_csv(tmp_path / "r.csv", ests)
    assert (tmp_path / "r.csv").read_text().splitlines()[0] == "scene_id,im_id,obj_id,score,R,t,time"
    back = read_results_csv(tmp_path / "r.csv")
    assert len(back) == 3
    for a, b in zip(ests, back):
        assert (a.scene_id, a.im_id, a.obj_id, a.score, a.time) == (b.scene_id, b.im_id, b.obj_id, b.score, b.time)
        np.testing.assert_array_equal(a.R, b.R)
        np.testing.assert_array_equal(a.t, b.t)
    # header is optional
    lines = (tmp_path / "r.csv").read_text().splitlines()[1:]
    (tmp_path / "n.csv").write_text("\n".join(lines) + "\n")
    assert len(read_results_csv(tmp_path / "n.csv")) == 3


def _line(R="1 0 0 0 1 0 0 0 1", t="0 0 500", time="0.1", ids="1,2,3", score="0.5"):
    return f"{ids},{score},{R},{t},{time}"


@pytest.mark.parametrize(
    "lines, msg",
    [
        ([_line(), "1,2,3,0.5,1 0 0 0 1 0 0 0 1,0 0 500"], r"r.csv:3: expected 7"),
        ([_line(ids="1,x,3")], r"r.csv:2: im_id 'x' is not an integer"),
        ([_line(score="abc")], r"r.csv:2: score .* non-number"),
        ([_line(t="0 nan 500")], r"r.csv:2: t has NaN"),
        ([_line(R="1 0 0 0 1 0 0 0")], r"r.csv:2: R must have 9"),
        ([_line(R="1 0.1 0 0 1 0 0 0 1")], r"r.csv:2: R is not orthonormal"),
        ([_line(R="-1 0 0 0 1 0 0 0 1")], r"r.csv:2: R has determinant -1"),
        ([_line(), _line(ids="1,2,4", time="0.2")], r"r.csv:3: time 0.2 differs .* line 2"),
        ([_line(), _line(ids="1,2,4"), _line()], r"r.csv:4: duplicate of line 2"),
        ([_line(t="0.01 0.02 0.7"), _line(ids="1,2,4", t="0 0 -0.5")], r"r.csv: every translation .* metres"),
    ],
)
def test_results_errors(tmp_path, lines, msg):
    (tmp_path / "r.csv").write_text("scene_id,im_id,obj_id,score,R,t,time\n" + "\n".join(lines) + "\n")
    with pytest.raises(BopFormatError, match=msg):
        read_results_csv(tmp_path / "r.csv")


def test_results_time_tolerance_is_1ms(tmp_path):
    (tmp_path / "r.csv").write_text(_line(time="0.1") + "\n" + _line(ids="1,2,4", time="0.1009") + "\n")
    assert len(read_results_csv(tmp_path / "r.csv")) == 2


def _make_dataset(root, with_targets=False):
    import trimesh

    from scflow.mesh import Mesh, save_ply

    tm = trimesh.creation.box((40, 50, 60))
    for oid in (1, 2):
        save_ply(Mesh(np.asarray(tm.vertices, np.float32), np.asarray(tm.faces)), model_path(root / "models", oid))
    save_models_info(
        root / "models" / "models_info.json",
        {
            i: ModelInfo(float(np.sqrt(40**2 + 50**2 + 60**2)), np.array([-20.0, -25, -30]), np.array([40.0, 50, 60]))
            for i in (1, 2)
        },
    )
    K = np.array([[500.0, 0, 32], [0, 500, 24], [0, 0, 1]])
    rng = np.random.default_rng(0)
    for sid, ext in ((1, ".png"), (4, ".jpg")):
        sdir = root / "test" / f"{sid:06d}"
        save_scene_camera(sdir / "scene_camera.json", {i: {"cam_K": K, "depth_scale": 0.1} for i in (0, 5)})
        gt = {
            i: [
                {"obj_id": 1, "cam_R_m2c": _rz(10 * i), "cam_t_m2c": [0, 0, 600 + i]},
                {"obj_id": 2, "cam_R_m2c": np.eye(3), "cam_t_m2c": [5, 5, 700]},
                {"obj_id": 1, "cam_R_m2c": np.eye(3), "cam_t_m2c": [-5, 5, 800]},
            ]
            for i in (0, 5)
        }
        save_scene_gt(sdir / "scene_gt.json", gt)
        save_scene_gt_info(sdir / "scene_gt_info.json", {i: [{"visib_fract": 0.5}] * 3 for i in (0, 5)})
        for i in (0, 5):
            write_rgb(sdir / "rgb" / f"{i:06d}{ext}", rng.integers(0, 256, (48, 64, 3), dtype=np.uint8))
            write_depth(sdir / "depth" / f"{i:06d}.png", np.full((48, 64), 600.0 + i), 0.1)
            for g in range(3):
                m = np.zeros((48, 64), bool)
                m[g : g + 10, :20] = True
                write_mask(sdir / "mask" / f"{i:06d}_{g:06d}.png", m)
                write_mask(sdir / "mask_visib" / f"{i:06d}_{g:06d}.png", m[:, ::-1])
    if with_targets:
        save_test_targets(root / "test_targets_bop19.json", [Target(1, 5, 1, 1), Target(9, 0, 1, 1)])
    # a split with only images and cameras
    odir = root / "test_nogt" / "000002"
    save_scene_camera(odir / "scene_camera.json", {7: {"cam_K": K, "depth_scale": 1.0}})
    write_rgb(odir / "gray" / "000007.png", np.full((48, 64), 77, np.uint8))


def test_dataset_reader(tmp_path):
    _make_dataset(tmp_path)
    ds = BopDataset(tmp_path)
    assert sorted(ds.models_info) == [1, 2] and ds.models_dir == tmp_path / "models"
    meshes = load_models(ds.models_dir)
    assert sorted(meshes) == [1, 2] and meshes[1].diameter == pytest.approx(ds.models_info[1].diameter)
    sp = ds.split("test")
    assert sp.scene_ids == [1, 4] and sp.image_ids(4) == [0, 5]
    K, scale = sp.camera(4, 5)
    assert K[0, 0] == 500 and scale == 0.1
    gts = sp.gt(4, 5)
    assert [g.obj_id for g in gts] == [1, 2, 1] and [g.gt_id for g in gts] == [0, 1, 2]
    assert isinstance(gts[0], GtInstance) and gts[0].t.tolist() == [0, 0, 605]
    np.testing.assert_allclose(gts[0].R, _rz(50), atol=1e-15)
    assert len(sp.gt_info(1, 0)) == 3
    assert sp.rgb(1, 0).shape == (48, 64, 3) and sp.rgb(4, 5).dtype == np.uint8  # png and jpg
    np.testing.assert_allclose(sp.depth(1, 5), 605.0, atol=1e-3)
    assert sp.mask(1, 0, 2)[2:12, :20].all() and sp.mask(1, 0, 2).sum() == 200
    assert sp.mask_visib(1, 0, 2)[2:12, -20:].all()
    tg = sp.targets()
    assert len(tg) == 2 * 2 * 2 and Target(4, 5, 1, 2) in tg and Target(1, 0, 2, 1) in tg
    nogt = ds.split("test_nogt")
    assert nogt.scene_ids == [2] and nogt.image_ids(2) == [7]
    assert (nogt.rgb(2, 7) == 77).all() and not nogt.has_gt(2)
    with pytest.raises(BopFormatError, match="scene_gt.json"):
        nogt.gt(2, 7)
    with pytest.raises(BopFormatError, match="scene_gt.json"):
        nogt.targets()


def test_dataset_errors_and_targets_file(tmp_path):
    _make_dataset(tmp_path, with_targets=True)
    ds = BopDataset(tmp_path)
    assert ds.split("test").targets() == [Target(1, 5, 1, 1)]  # scene 9 is not in this split
    for bad in ("../test", "/etc", "a/b", ".."):
        with pytest.raises(BopFormatError, match="plain folder name"):
            ds.split(bad)
    with pytest.raises(BopFormatError, match="split 'val' not found.*test, test_nogt"):
        ds.split("val")
    sp = ds.split("test")
    with pytest.raises(BopFormatError, match="id must be"):
        sp.camera(-1, 0)
    with pytest.raises(BopFormatError, match="scene 3 not found"):
        sp.camera(3, 0)
    with pytest.raises(BopFormatError, match="scene_camera.json: no entry for image 9"):
        sp.camera(1, 9)
    with pytest.raises(BopFormatError, match="mask/000000_000007.png: image file not found"):
        sp.mask(1, 0, 7)
    (tmp_path / "test" / "000001" / "rgb" / "000005.png").unlink()
    with pytest.raises(BopFormatError, match="000005.png.*not found"):
        sp.rgb(1, 5)
    with pytest.raises(BopFormatError, match="not found"):
        BopDataset(tmp_path / "missing")

"""The pixel convention of a dataset's K (docs/bop.md, "Pixel convention"): closed forms for where a point on
the optical axis lands, the dataset setting (scflow.json, BopDataset argument, open_sources), and scflow's
renderer putting a symmetric object's silhouette centroid there."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import trimesh

from scflow.bop.dataset import BopDataset, opencv_intrinsics
from scflow.bop.scene import save_scene_camera
from scflow.errors import BopFormatError, InputError

W, H = 128, 96
K_STORED = np.array([[520.0, 0.0, W / 2], [0.0, 510.0, H / 2], [0.0, 0.0, 1.0]])  # BlenderProc-style cx = W/2


def _project(K, X):
    x = np.asarray(X, np.float64) @ np.asarray(K).T
    return x[:, :2] / x[:, 2:]


def test_a_point_on_the_optical_axis_lands_where_each_convention_says():
    axis = [[0.0, 0.0, 300.0], [0.0, 0.0, 1234.5]]
    np.testing.assert_array_equal(_project(opencv_intrinsics(K_STORED, "opencv"), axis), [[W / 2, H / 2]] * 2)
    np.testing.assert_array_equal(
        _project(opencv_intrinsics(K_STORED, "corner"), axis), [[W / 2 - 0.5, H / 2 - 0.5]] * 2
    )
    # Every point moves by the same half pixel (the conversion is a translation of the image plane).
    X = np.random.default_rng(0).uniform([-80, -60, 300], [80, 60, 900], (50, 3))
    np.testing.assert_allclose(
        _project(opencv_intrinsics(K_STORED, "corner"), X) - _project(K_STORED, X), -0.5, atol=1e-12
    )
    K = K_STORED.copy()
    opencv_intrinsics(K, "corner")
    np.testing.assert_array_equal(K, K_STORED)  # the input is not modified
    with pytest.raises(InputError, match="pixel_convention"):
        opencv_intrinsics(K_STORED, "center")


def _dataset(root, settings=None, splits=("train_pbr", "test")):
    for s in splits:
        d = root / s / "000000"
        d.mkdir(parents=True)
        save_scene_camera(d / "scene_camera.json", {0: {"cam_K": K_STORED, "depth_scale": 1.0}})
    if settings is not None:
        (root / "scflow.json").write_text(json.dumps(settings))
    return root


def _cx_cy(ds, split):
    K, _ = ds.split(split).camera(0, 0)
    return float(K[0, 2]), float(K[1, 2])


def test_dataset_setting_file_argument_and_open_sources(tmp_path):
    from scflow.data import open_sources

    c, o = (W / 2 - 0.5, H / 2 - 0.5), (W / 2, H / 2)
    plain = BopDataset(_dataset(tmp_path / "plain"))
    assert plain.split("test").pixel_convention == "opencv" and _cx_cy(plain, "train_pbr") == o
    np.testing.assert_array_equal(plain.split("test").camera(0, 0)[0], K_STORED)  # default: K as stored

    every = _dataset(tmp_path / "every", {"pixel_convention": "corner"})
    assert _cx_cy(BopDataset(every), "train_pbr") == c and _cx_cy(BopDataset(every), "test") == c
    assert _cx_cy(BopDataset(every, pixel_convention="opencv"), "test") == o  # the argument wins

    per_split = _dataset(tmp_path / "per_split", {"pixel_convention": {"train_pbr": "corner"}})
    ds = BopDataset(per_split)
    assert (ds.split("train_pbr").pixel_convention, ds.split("test").pixel_convention) == ("corner", "opencv")
    assert _cx_cy(ds, "train_pbr") == c and _cx_cy(ds, "test") == o
    # scene_camera() keeps the stored numbers; only camera() converts.
    np.testing.assert_array_equal(ds.split("train_pbr").scene_camera(0)[0]["cam_K"], K_STORED)
    assert _cx_cy(BopDataset(tmp_path / "plain", pixel_convention={"test": "corner"}), "test") == c

    _, sources = open_sources([tmp_path / "plain", per_split], "train_pbr")
    assert [s.split.pixel_convention for s in sources] == ["opencv", "corner"]
    _, sources = open_sources([tmp_path / "plain", per_split], "train_pbr", pixel_convention="opencv")
    assert [s.split.pixel_convention for s in sources] == ["opencv", "opencv"]
    _, sources = open_sources([tmp_path / "plain"], "test", pixel_convention="corner")
    assert tuple(sources[0].split.camera(0, 0)[0][:2, 2]) == c


@pytest.mark.parametrize(
    "settings, match",
    [
        ({"pixel_convention": "center"}, "pixel_convention must be one of"),
        ({"pixel_convention": {"train_pbr": "Corner"}}, "pixel_convention must be one of"),
        ({"pixel_conventon": "corner"}, "unknown key"),
        (["corner"], "must hold a JSON object"),
    ],
)
def test_bad_settings_name_the_file(tmp_path, settings, match):
    root = _dataset(tmp_path / "ds", settings)
    with pytest.raises(BopFormatError, match=match) as e:
        BopDataset(root)
    assert str(root / "scflow.json") in str(e.value)


def test_bad_argument_is_refused(tmp_path):
    with pytest.raises(InputError, match="pixel_convention must be one of"):
        BopDataset(_dataset(tmp_path / "ds"), pixel_convention="centre")


def _centroid(mask: np.ndarray, s: int = 1) -> tuple[float, float]:
    """Centroid (u, v) of a mask's pixel centres, in the OpenCV coordinates of an image s times coarser
    (hi-res pixel centre u_s is the coarse point (u_s + 0.5) / s - 0.5)."""
    ii, jj = np.nonzero(mask)
    return (jj.mean() + 0.5) / s - 0.5, (ii.mean() + 0.5) / s - 0.5


@pytest.mark.parametrize("cx, cy", [(W / 2, H / 2), (61.3, 47.8)])
def test_rendered_silhouette_centroid_of_an_object_on_the_axis(tmp_path, cx, cy):
    """A sphere centred on the optical axis, rendered by scflow's renderer with the K a split's camera()
    gives: its silhouette centroid is (cx, cy) for an "opencv" split and (cx - 0.5, cy - 0.5) for a "corner"
    one, in OpenCV pixel-centre coordinates. cx = W/2 (BlenderProc's K) makes the silhouettes exactly
    symmetric about the centre; for a fractional principal point the render is 4x supersampled, which takes
    the lattice error of the centroid from ~0.05 px (1x) to ~0.003 px."""
    from scflow.mesh import Mesh
    from scflow.render import create_renderer

    torch.set_num_threads(1)
    tm = trimesh.creation.icosphere(subdivisions=3, radius=20.0)
    mesh = Mesh(
        np.asarray(tm.vertices, np.float32), np.asarray(tm.faces, np.int64), np.asarray(tm.vertex_normals, np.float32)
    )
    r = create_renderer("torch")
    r.add_mesh(1, mesh)
    T = torch.eye(4)[None]
    T[0, 2, 3] = 400.0
    stored = K_STORED.copy()
    stored[0, 2], stored[1, 2] = cx, cy
    exact = cx == W / 2
    s = 1 if exact else 4
    up = np.array([[s, 0, (s - 1) / 2], [0, s, (s - 1) / 2], [0, 0, 1]])  # coarse -> s-times finer image
    for convention, want in (("opencv", (cx, cy)), ("corner", (cx - 0.5, cy - 0.5))):
        root = tmp_path / convention
        d = root / "test" / "000000"
        d.mkdir(parents=True)
        save_scene_camera(d / "scene_camera.json", {0: {"cam_K": stored, "depth_scale": 1.0}})
        (root / "scflow.json").write_text(json.dumps({"pixel_convention": convention}))
        K, _ = BopDataset(root).split("test").camera(0, 0)
        Kt = torch.as_tensor(up @ K, dtype=torch.float32)[None]
        mask = r.render([1], T, Kt, (H * s, W * s), xyz=False).mask[0].numpy()
        assert 1500 * s * s < mask.sum() < 2500 * s * s  # a disk of radius ~26 px
        got = _centroid(mask, s)
        np.testing.assert_allclose(got, want, atol=1e-6 if exact else 0.02)

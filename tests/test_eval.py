"""End-to-end checks of scflow.eval on small hand-built BOP datasets (poses with known errors)."""

import csv
import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from scflow.bop.results import PoseEstimate, write_results_csv
from scflow.errors import InputError
from scflow.eval import evaluate, evaluate_detailed
from scflow.eval import report as REP
from scflow.eval.api import read_ply_vertices

W, H = 160, 120
K = np.array([[300.0, 0.0, 79.5], [0.0, 300.0, 59.5], [0.0, 0.0, 1.0]])
BOX = (40.0, 30.0, 20.0)
BOX_D = math.sqrt(40.0**2 + 30.0**2 + 20.0**2)


def _box():
    sx, sy, sz = (s / 2 for s in BOX)
    V = np.array([[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)])
    F = [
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
    ]
    return V, np.array(F)


def _cylinder(r=15.0, h=40.0, n=48):
    a = 2 * np.pi * np.arange(n) / n
    ring = np.c_[r * np.cos(a), r * np.sin(a)]
    V = np.vstack([np.c_[ring, np.full(n, -h / 2)], np.c_[ring, np.full(n, h / 2)], [[0, 0, -h / 2], [0, 0, h / 2]]])
    F = []
    for i in range(n):
        j = (i + 1) % n
        F += [[i, j, n + j], [i, n + j, n + i], [2 * n, j, i], [2 * n + 1, n + i, n + j]]
    return V, np.array(F)


def _fix_winding(V, F):
    """Orient faces outward (normal away from the centroid) so the renderer's culling is right."""
    c = V.mean(0)
    out = []
    for f in F:
        a, b, d = V[f]
        if np.dot(np.cross(b - a, d - a), (a + b + d) / 3 - c) < 0:
            f = f[[0, 2, 1]]
        out.append(f)
    return np.array(out)


def _write_ply(path, V, F):
    F = _fix_winding(V, F)
    N = V / np.maximum(np.linalg.norm(V, axis=1, keepdims=True), 1e-9)
    lines = [
        "ply",
        "format ascii 1.0",
        f"element vertex {len(V)}",
        "property float x",
        "property float y",
        "property float z",
        "property float nx",
        "property float ny",
        "property float nz",
        f"element face {len(F)}",
        "property list uchar int vertex_indices",
        "end_header",
    ]
    lines += [" ".join(f"{x:.6f}" for x in (*v, *n)) for v, n in zip(V, N)]
    lines += ["3 " + " ".join(str(int(i)) for i in f) for f in F]
    path.write_text("\n".join(lines) + "\n")


def _diameter(V):
    return float(np.sqrt(((V[:, None] - V[None]) ** 2).sum(-1)).max())


def _info(V, **sym):
    lo, hi = V.min(0), V.max(0)
    d = {
        "diameter": _diameter(V),
        "min_x": lo[0],
        "min_y": lo[1],
        "min_z": lo[2],
        "size_x": hi[0] - lo[0],
        "size_y": hi[1] - lo[1],
        "size_z": hi[2] - lo[2],
    }
    d.update(sym)
    return {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in d.items()}


def _R(rotvec):
    return Rotation.from_rotvec(rotvec).as_matrix()


def make_dataset(root, images, depth=False, targets=None, models=None):
    """images: {im_id: [(obj_id, R, t, visib_fract), ...]} in scene 1 of split 'test'."""
    mdir = root / "models"
    mdir.mkdir(parents=True)
    models = models or {1: _box(), 2: _cylinder()}
    infos = {}
    for o, (V, F) in models.items():
        _write_ply(mdir / f"obj_{o:06d}.ply", V, F)
        sym = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]} if o == 2 else {}
        infos[str(o)] = _info(read_ply_vertices(mdir / f"obj_{o:06d}.ply"), **sym)
    (mdir / "models_info.json").write_text(json.dumps(infos))
    sdir = root / "test" / "000001"
    sdir.mkdir(parents=True)
    cam = {str(i): {"cam_K": K.ravel().tolist(), "depth_scale": 0.1} for i in images}
    gt = {
        str(i): [
            {"obj_id": o, "cam_R_m2c": np.asarray(R).ravel().tolist(), "cam_t_m2c": list(map(float, t))}
            for o, R, t, _ in insts
        ]
        for i, insts in images.items()
    }
    info = {
        str(i): [{"visib_fract": v, "px_count_all": 100, "px_count_visib": int(100 * v)} for *_, v in insts]
        for i, insts in images.items()
    }
    (sdir / "scene_camera.json").write_text(json.dumps(cam))
    (sdir / "scene_gt.json").write_text(json.dumps(gt))
    (sdir / "scene_gt_info.json").write_text(json.dumps(info))
    (root / "camera.json").write_text(
        json.dumps({"width": W, "height": H, "fx": 300.0, "fy": 300.0, "cx": 79.5, "cy": 59.5, "depth_scale": 0.1})
    )
    if targets is not None:
        (root / "test_targets_bop19.json").write_text(json.dumps(targets))
    if depth:
        import torch

        from scflow.bop.images import write_depth
        from scflow.bop.models import load_models
        from scflow.render import create_renderer

        ren = create_renderer("auto")
        for o, m in load_models(mdir).items():
            ren.add_mesh(o, m)
        (sdir / "depth").mkdir()
        for i, insts in images.items():
            poses = np.stack(
                [
                    np.block([[np.asarray(R), np.asarray(t, float)[:, None]], [np.zeros((1, 3)), 1]])
                    for _, R, t, _ in insts
                ]
            )
            d = ren.render(
                [o for o, *_ in insts],
                torch.as_tensor(poses, dtype=torch.float32),
                torch.as_tensor(np.repeat(K[None], len(insts), 0), dtype=torch.float32),
                (H, W),
            ).depth.numpy()
            d = np.where(d > 0, d, np.inf).min(0)
            write_depth(sdir / "depth" / f"{i:06d}.png", np.where(np.isfinite(d), d, 0), 0.1)
    return root


def _est(im, o, R, t, score=1.0):
    return PoseEstimate(1, im, o, score, np.asarray(R, float), np.asarray(t, float), -1.0)


R0 = _R([0.3, -0.2, 0.1])
SCENE = {
    0: [(1, R0, [-30.0, 0.0, 500.0], 0.9), (2, _R([1.2, 0.4, 0.0]), [35.0, 5.0, 520.0], 0.8)],
    1: [(1, _R([0.0, 0.5, 0.2]), [0.0, -20.0, 480.0], 0.7)],
}


# --------------------------------------------------------------------------------------------------- tests
def test_perfect_estimates_score_one_including_vsd(tmp_path):
    root = make_dataset(tmp_path / "ds", SCENE, depth=True)
    ests = [_est(i, o, R, t) for i, insts in SCENE.items() for o, R, t, _ in insts]
    rep = evaluate(root, "test", ests, vsd=True)
    ov = rep["overall"]
    for k in ("add_0.05d", "add_0.1d", "add_0.2d", "add_0.5d", "ar_mssd", "ar_mspd", "ar_vsd", "ar", "acc_5deg_5cm"):
        assert ov[k] == 1.0, k
    assert ov["n_targets"] == 3 and rep["per_object"]["1"]["n_targets"] == 2
    assert ov["auc_add"] == 1.0 and ov["te_median_mm"] == 0.0
    assert rep["meta"]["symmetric_obj_ids"] == [2]


def test_known_errors_shift_and_symmetry_rotation(tmp_path):
    root = make_dataset(tmp_path / "ds", SCENE)
    (o1, R1, t1, _), (o2, R2, t2, _) = SCENE[0]
    ests = [
        _est(0, 1, R1, np.add(t1, [6.0, 0.0, 8.0])),  # pure 10 mm shift
        _est(0, 2, R2 @ _R([0, 0, 0.7]), t2),
    ]  # spin about the cylinder's symmetry axis
    # image 1 has no estimate: a miss
    res = evaluate_detailed(root, "test", ests, vsd=False)
    rows = {(r.im_id, r.obj_id): r for r in res.rows}
    e = rows[(0, 1)].errors
    assert e["add"] == pytest.approx(10.0, abs=1e-9) and e["te"] == pytest.approx(10.0, abs=1e-12)
    assert e["re"] == pytest.approx(0.0, abs=1e-5) and e["mssd"] == pytest.approx(10.0, abs=1e-9)
    c = rows[(0, 2)].errors
    assert c["add"] > 10.0 and c["mssd"] < 0.05 and c["adds"] < 1.0 and c["re"] == pytest.approx(math.degrees(0.7))
    assert rows[(1, 1)].errors is None
    per = res.report["per_object"]
    # obj 1: 10 mm vs d = 53.85 -> miss at 0.05d (2.7) and 0.1d (5.4), hit at 0.2d (10.8); one of 2 targets.
    assert (per["1"]["add_0.05d"], per["1"]["add_0.1d"], per["1"]["add_0.2d"], per["1"]["add_0.5d"]) == (0, 0, 0.5, 0.5)
    assert per["2"]["add_0.05d"] == 1.0  # ADD-S of the spin is < 1 mm
    assert res.report["overall"]["add_0.2d"] == pytest.approx((0.5 + 1.0) / 2)  # mean over objects
    # MSSD recall over all 3 targets: obj 1 (10/53.85 = 0.186 d) at th 0.2..0.5 (7/10), obj 2 at all.
    assert res.report["overall"]["ar_mssd"] == pytest.approx((7 + 10) / 30)
    assert res.report["overall"]["ar"] is None and res.report["overall"]["ar_vsd"] is None
    # AUC (0-100 mm) of obj 1: errors 10 and inf -> (90/100 + 0) / 2.
    assert per["1"]["auc_add"] == pytest.approx(0.45)
    assert per["1"]["te_median_mm"] == pytest.approx(10.0) and per["1"]["n_with_estimate"] == 1


def test_greedy_matching_two_instances_swapped_scores(tmp_path):
    R = _R([0.1, 0.2, 0.3])
    img = {0: [(1, R, [0.0, 0.0, 500.0], 0.9), (1, R, [8.0, 0.0, 500.0], 0.8)]}
    targets = [{"scene_id": 1, "im_id": 0, "obj_id": 1, "inst_count": 2}]
    root = make_dataset(tmp_path / "ds", img, targets=targets)
    p = [5.0, 0.0, 500.0]  # 5 mm from GT0, 3 mm from GT1
    q = [9.5, 0.0, 500.0]  # 9.5 mm from GT0, 1.5 mm from GT1; threshold 0.1 d = 5.39 mm
    first = evaluate(root, "test", [_est(0, 1, R, p, 0.9), _est(0, 1, R, q, 0.5)], vsd=False)
    assert first["per_object"]["1"]["add_0.1d"] == 0.5  # p takes GT1, q is too far from GT0
    swapped = evaluate(root, "test", [_est(0, 1, R, p, 0.5), _est(0, 1, R, q, 0.9)], vsd=False)
    assert swapped["per_object"]["1"]["add_0.1d"] == 1.0  # q takes GT1, p takes GT0 (5 < 5.39)


def test_inst_count_limits_estimates_and_valid_gts(tmp_path):
    R = _R([0.1, 0.2, 0.3])
    # Two instances, inst_count 1: only the more visible GT (gt 1) is a target, only the top-score estimate counts.
    img = {0: [(1, R, [-40.0, 0.0, 500.0], 0.3), (1, R, [40.0, 0.0, 500.0], 0.95)]}
    targets = [{"scene_id": 1, "im_id": 0, "obj_id": 1, "inst_count": 1}]
    root = make_dataset(tmp_path / "ds", img, targets=targets)
    on_hidden = _est(0, 1, R, [-40.0, 0.0, 500.0], 0.9)
    on_visible = _est(0, 1, R, [40.0, 0.0, 500.0], 0.8)
    res = evaluate_detailed(root, "test", [on_hidden, on_visible], vsd=False)
    assert res.report["overall"]["n_targets"] == 1
    assert res.report["overall"]["add_0.5d"] == 0.0  # the second estimate is never evaluated
    assert [r.gt_id for r in res.rows] == [1]
    # No match: ERRORS gives the best-scoring estimate's errors (80 mm off).
    assert res.rows[0].errors["te"] == pytest.approx(80.0) and not res.rows[0].matched
    res2 = evaluate_detailed(root, "test", [on_hidden, _est(0, 1, R, [40.0, 0.0, 500.0], 0.95)], vsd=False)
    assert res2.report["overall"]["add_0.05d"] == 1.0 and res2.rows[0].matched


def test_results_rows_outside_the_dataset_name_the_row(tmp_path):
    root = make_dataset(tmp_path / "ds", SCENE)
    (o, R, t, _) = SCENE[0][0]
    bad_im = tmp_path / "bad_im.csv"
    write_results_csv(bad_im, [_est(0, 1, R, t), _est(7, 1, R, t), _est(3, 1, R, t)])
    with pytest.raises(InputError, match=r"bad_im\.csv:3: image 7 is not in scene 1"):
        evaluate(root, "test", bad_im, vsd=False)
    bad_obj = tmp_path / "bad_obj.csv"
    write_results_csv(bad_obj, [_est(0, 1, R, t), _est(0, 1, R, t, 0.5), _est(0, 9, R, t)])
    with pytest.raises(InputError, match=r"bad_obj\.csv:4: object 9"):
        evaluate(root, "test", bad_obj, vsd=False)
    bad_scene = tmp_path / "bad_scene.csv"
    write_results_csv(bad_scene, [PoseEstimate(4, 0, 1, 1.0, R, np.asarray(t), -1.0)])
    with pytest.raises(InputError, match=r"bad_scene\.csv:2: scene 4"):
        evaluate(root, "test", bad_scene, vsd=False)


def test_cli_writes_report_errors_and_plots(tmp_path, capsys):
    from scflow.cli import main

    root = make_dataset(tmp_path / "ds", SCENE, depth=True)
    (o, R, t, _) = SCENE[0][0]
    res_csv = tmp_path / "m_ds-test.csv"
    write_results_csv(res_csv, [_est(0, 1, R, np.add(t, [0.0, 3.0, 4.0]), 0.7)])
    out, err_csv, plots = tmp_path / "REPORT.json", tmp_path / "ERRORS.csv", tmp_path / "plots"
    rc = main(
        [
            "eval",
            str(root),
            "--split",
            "test",
            "--results",
            str(res_csv),
            "--out",
            str(out),
            "--errors",
            str(err_csv),
            "--plots",
            str(plots),
        ]
    )
    assert rc == 0
    rep = json.loads(out.read_text())
    for k in (
        "add_0.05d",
        "add_0.1d",
        "add_0.2d",
        "add_0.5d",
        "auc_add",
        "ar_mssd",
        "ar_mspd",
        "ar_vsd",
        "ar",
        "re_median_deg",
        "te_median_mm",
        "n_targets",
    ):
        assert k in rep["overall"] and k in rep["per_object"]["1"], k
    assert rep["overall"]["n_targets"] == 3
    assert 0.0 < rep["overall"]["ar_vsd"] < 1.0 / 3 + 1e-9  # one of three targets has an estimate
    with open(err_csv) as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == [
        "scene_id",
        "im_id",
        "obj_id",
        "add",
        "adds",
        "re",
        "te",
        "proj",
        "mssd",
        "mspd",
        "gt_id",
        "est_id",
        "status",
    ]
    assert len(rows) == 3
    assert float(rows[0]["te"]) == pytest.approx(5.0) and rows[1]["add"] == "" and rows[2]["mspd"] == ""
    assert [(r["est_id"], r["status"]) for r in rows] == [("0", "matched"), ("", "unmatched"), ("", "unmatched")]
    assert rep["overall"]["n_unmatched"] == 2 and rep["overall"]["n_with_estimate"] == 1
    assert sorted(p.name for p in plots.iterdir()) == ["add.png", "mspd.png", "mssd.png"]
    printed = capsys.readouterr().out
    assert "Avg." in printed and "MSSD" in printed
    # A bad row exits with 2 and one line naming it.
    write_results_csv(res_csv, [_est(5, 1, R, t)])
    assert main(["eval", str(root), "--results", str(res_csv), "--out", str(out), "--vsd", "off"]) == 2
    assert "m_ds-test.csv:2" in capsys.readouterr().err


def test_targets_without_file_are_every_gt_instance(tmp_path):
    R = _R([0.1, 0.2, 0.3])
    img = {0: [(1, R, [-40.0, 0.0, 500.0], 0.0), (1, R, [40.0, 0.0, 500.0], 0.5)]}
    root = make_dataset(tmp_path / "ds", img)
    rep = evaluate(root, "test", [_est(0, 1, R, [-40.0, 0.0, 500.0])], vsd=False)
    assert rep["overall"]["n_targets"] == 2 and rep["overall"]["add_0.1d"] == 0.5


def test_auc_closed_forms():
    assert REP.auc([0.0, 50.0, 100.0, math.inf]) == pytest.approx((1.0 + 0.5 + 0 + 0) / 4)
    assert REP.auc([]) == 0.0
    # VOCap exceeds the exact area by (largest error below 100) / (100 n).
    e = [10.0, 30.0, 70.0, 150.0]
    assert REP.auc_vocap(e) == pytest.approx(REP.auc(e) + 70.0 / (100 * 4))


def test_ply_vertices_are_float64_as_written(tmp_path):
    p = tmp_path / "m.ply"
    p.write_text(
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
        "element face 0\nproperty list uchar int vertex_indices\nend_header\n0.1 0.2 0.3\n1.5 -2 3e1\n"
    )
    v = read_ply_vertices(p)
    assert v.dtype == np.float64 and v[0, 0] == 0.1 and v[1, 2] == 30.0


def test_1000_targets_of_1000_vertex_models_exact_with_the_symmetry_shortcut(tmp_path):
    """The benchmark-sized case: 1000 targets of 1000-vertex models, one with a continuous symmetry (315
    discretised rotations), whose MSSD / MSPD use the probe-bounded search over symmetries (the shortcut that
    keeps this case fast): every target is evaluated and the shortcut gives the full search's errors."""
    from scflow.bop.models import load_models_info, symmetry_transformations
    from scflow.eval import metrics as M

    rng = np.random.default_rng(0)
    a = rng.uniform(0, 2 * np.pi, 1000)
    V = np.c_[30 * np.cos(a), 30 * np.sin(a), rng.uniform(-40, 40, 1000)]
    F = np.array([[0, 1, 2]])
    images = {}
    ests = []
    for i in range(500):  # 2 objects per image (one with a continuous symmetry) = 1000 targets
        insts = []
        for o in (1, 2):
            R = Rotation.random(random_state=i * 2 + o).as_matrix()
            t = np.array([rng.uniform(-50, 50), rng.uniform(-50, 50), rng.uniform(400, 800)])
            insts.append((o, R, t, 1.0))
            ests.append(_est(i, o, _R(rng.normal(size=3) * 0.05) @ R, t + rng.normal(size=3) * 5))
        images[i] = insts
    root = make_dataset(tmp_path / "ds", images, models={1: (V, F), 2: (V, F)})
    res = evaluate_detailed(root, "test", ests, vsd=False)
    assert res.report["overall"]["n_targets"] == 1000 and len(res.rows) == 1000
    assert all(r.errors is not None and all(math.isfinite(v) for v in r.errors.values()) for r in res.rows)
    pts = read_ply_vertices(root / "models" / "obj_000002.ply")
    syms = M.stack_symmetries(symmetry_transformations(load_models_info(root / "models" / "models_info.json")[2]))
    assert len(pts) == 1000 and len(syms) == 315
    gt = {(i, o): (R, t) for i, insts in images.items() for o, R, t, _ in insts}
    for r in [r for r in res.rows if r.obj_id == 2][::25]:  # 20 targets of the symmetric object
        e = ests[r.est_id]
        R_g, t_g = gt[(r.im_id, 2)]
        assert r.errors["mssd"] == pytest.approx(M.mssd(e.R, e.t, R_g, t_g, pts, syms), rel=1e-12)
        assert r.errors["mspd"] == pytest.approx(M.mspd(e.R, e.t, R_g, t_g, K, pts, syms), rel=1e-12)


def test_vsd_of_a_rendered_depth_against_itself_is_zero():
    import torch

    from scflow.bop.models import load_models
    from scflow.eval import bop19, metrics as M
    from scflow.render import create_renderer

    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        root = make_dataset(Path(d) / "ds", {0: SCENE[0]})
        meshes = load_models(root / "models")
    ren = create_renderer("auto")
    for o, m in meshes.items():
        ren.add_mesh(o, m)
    o, R, t, _ = SCENE[0][1]
    T = torch.eye(4)
    T[:3, :3], T[:3, 3] = torch.as_tensor(R), torch.as_tensor(t)
    depth = ren.render([o], T[None], torch.as_tensor(K, dtype=torch.float32)[None], (H, W)).depth[0].numpy()
    assert (depth > 0).sum() > 200
    assert M.vsd(depth, depth, depth, K, 15.0, bop19.VSD_TAUS, 30.0) == [0.0] * 10
    # The same depth as the test image but the estimate 20 mm deeper: every pixel differs by >= 20 mm
    # (> 0.5 * d for d = 30 mm) -> error 1 wherever both are visible.
    deeper = np.where(depth > 0, depth + 20.0, 0).astype(np.float32)
    assert M.vsd(depth, deeper, depth, K, 25.0, [0.5], 30.0) == [1.0]

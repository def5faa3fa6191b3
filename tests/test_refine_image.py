"""`scflow refine --image`: one image, a camera, meshes and initial poses in JSON, no BOP folder; end to end
through the CLI with the shipped demo refiner on small synthetic images (`scflow.synth` of the demo objects).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from scflow.assets import demo_models_dir

NAMES = {1: "soccerball", 2: "mug", 3: "bunny", 4: "lego", 5: "torus", 6: "can", 7: "rock"}
W, H = 320, 240
N_IMAGES, OBJECTS = 4, 4
# Initial poses: each GT instance perturbed by three draws of each protocol (scflow.protocols), so every CLI
# call refines 4 objects x 6 = 24 instances and the accuracy test sees 48 per protocol.
DRAWS = (("detector", 0), ("detector", 1), ("detector", 2), ("paper", 0), ("paper", 1), ("paper", 2))
# Bars on the median ADD(-S)/diameter, refined / initial, over those 48 instances (1 cycle, 3 iterations).
# Measured with the 64 px demo refiner of session 4 on this data (synth seed 0): detector 0.747, paper 0.699;
# over synth seeds 0-5 (same sizes): detector 0.66-1.02, paper 0.68-0.88; on 114 instances of 640x480 images
# with 4-6 objects: detector 0.955, paper 0.796. The 192 px refiner of session 5 passes the same bars.
MAX_RATIO = {"detector": 0.90, "paper": 0.95}


def run_cli(argv, capsys):
    from scflow.cli import main

    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def cli_error(argv, capsys, *needles) -> str:
    """Assert exit 2 and exactly one stderr line holding every needle."""
    code, out, err = run_cli(argv, capsys)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2, (code, out, err)
    assert "Traceback" not in err and len(lines) == 1, err
    for n in needles:
        assert str(n) in lines[0], (n, lines[0])
    return lines[0]


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """(split, models_info) of N_IMAGES synthetic W x H images of OBJECTS demo objects each."""
    import torch

    from scflow.bop.dataset import BopDataset
    from scflow.synth import synthesize

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("synth") / "data"
    synthesize(
        demo_models_dir(),
        root,
        split="test",
        n_images=N_IMAGES,
        seed=0,
        objects_per_image=(OBJECTS, OBJECTS),
        width=W,
        height=H,
        progress=False,
    )
    ds = BopDataset(root)
    return ds.split("test"), ds.models_info


@pytest.fixture(scope="module")
def initial(scenes):
    """{(protocol, seed): [PoseEstimate]} of the whole split (scene / image / GT order)."""
    from scflow.protocols import perturbed_initial_poses

    split, info = scenes
    return {d: perturbed_initial_poses(split, d[0], d[1], info) for d in DRAWS}


def write_inputs(d: Path, split, initial, im: int, draws=DRAWS):
    """image.png, camera.json, init.json (R/t in mm) of image `im` in d -> (argv of the inputs, [(draw, gt)])."""
    import shutil

    d.mkdir(parents=True, exist_ok=True)
    shutil.copy(split.rgb_path(0, im), d / "image.png")
    K = split.camera(0, im)[0]
    (d / "camera.json").write_text(json.dumps({"K": K.tolist(), "resolution": [H, W]}))
    gts = split.gt(0, im)
    first = sum(len(split.gt(0, i)) for i in split.image_ids(0) if i < im)
    entries, which = [], []
    for draw in draws:
        for k, g in enumerate(gts):
            e = initial[draw][first + k]
            assert (e.im_id, e.obj_id) == (im, g.obj_id)
            entries.append({"label": NAMES[g.obj_id], "R": e.R.tolist(), "t": e.t.tolist()})
            which.append((draw, g))
    (d / "init.json").write_text(json.dumps(entries))
    argv = ["refine", "--image", d / "image.png", "--camera", d / "camera.json", "--init", d / "init.json"]
    for o in sorted({g.obj_id for g in gts}):
        argv += ["--mesh", f"{NAMES[o]}={demo_models_dir() / f'obj_{o:06d}.ply'}"]
    return argv, which


def read_out(path: Path) -> list[dict]:
    return json.loads(Path(path).read_text())


def test_json_camera_and_fx_fy_cx_cy_give_the_same_output(scenes, initial, tmp_path, capsys):
    from scipy.spatial.transform import Rotation

    split, _ = scenes
    argv, which = write_inputs(tmp_path, split, initial, 0, draws=DRAWS[:1])
    # One thread for both: `--threads auto` follows the machine's load, and another thread count rounds the
    # float32 network differently (~1e-7), which is not what this test is about.
    argv += ["--threads", "1"]
    code, _, err = run_cli(argv + ["--out", tmp_path / "a.json"], capsys)
    assert code == 0, err
    assert "refined 4 of 4 objects" in err
    K = split.camera(0, 0)[0]
    cam = ",".join(repr(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    i = argv.index("--camera")
    code, _, err = run_cli(argv[: i + 1] + [cam] + argv[i + 2 :] + ["--out", tmp_path / "b.json"], capsys)
    assert code == 0, err
    a, b = read_out(tmp_path / "a.json"), read_out(tmp_path / "b.json")
    assert [e["label"] for e in a] == [NAMES[g.obj_id] for _, g in which]
    assert a == b
    for e, (_, g) in zip(a, which):
        assert set(e) == {"label", "R", "t", "R_init", "t_init", "TWO", "confidence", "status"}
        assert e["status"] == "refined" and 0.0 <= e["confidence"] <= 1.0
        # t (mm) moved from t_init; TWO is the refined pose in HappyPose's form (xyzw, metres).
        assert np.allclose(np.array(e["TWO"][1]) * 1000.0, e["t"])
        assert np.allclose(Rotation.from_quat(e["TWO"][0]).as_matrix(), e["R"], atol=1e-9)


def test_refined_poses_are_rotations_and_closer_to_the_gt(scenes, initial, tmp_path, capsys):
    """ADD(-S)/d (scflow.eval.metrics.add_s, ADD-S for the symmetric can) over 4 images x 4 objects x 3 draws
    per protocol, refined in one CLI call per image."""
    from scflow.bop.models import is_symmetric
    from scflow.eval.metrics import add_s
    from scflow.mesh import load_mesh

    split, info = scenes
    pts = {o: load_mesh(demo_models_dir() / f"obj_{o:06d}.ply").vertices.astype(np.float64) for o in NAMES}
    err_of: dict[str, list] = {p: [] for p, _ in DRAWS}
    for im in split.image_ids(0):
        argv, which = write_inputs(tmp_path / f"im{im}", split, initial, im)
        code, _, err = run_cli(argv + ["--out", tmp_path / f"im{im}" / "out.json"], capsys)
        assert code == 0, err
        out = read_out(tmp_path / f"im{im}" / "out.json")
        assert len(out) == len(which) == len(DRAWS) * OBJECTS
        for e, ((proto, _), g) in zip(out, which):
            assert e["status"] == "refined", e["status"]
            R, t = np.array(e["R"]), np.array(e["t"])
            assert np.abs(R @ R.T - np.eye(3)).max() < 1e-6 and abs(np.linalg.det(R) - 1) < 1e-6
            assert np.all(np.isfinite(t)) and t[2] > 0
            mi = info[g.obj_id]
            sym = is_symmetric(mi)
            before = add_s(np.array(e["R_init"]), np.array(e["t_init"]), g.R, g.t, pts[g.obj_id], sym)
            after = add_s(R, t, g.R, g.t, pts[g.obj_id], sym)
            err_of[proto].append((before / mi.diameter, after / mi.diameter))
    msgs = []
    for proto, vals in err_of.items():
        b, a = np.array(vals).T
        ratio = float(np.median(a) / np.median(b))
        msgs.append(
            f"{proto}: median ADD(-S)/d {np.median(b):.3f} -> {np.median(a):.3f} (ratio {ratio:.3f}, "
            f"bar {MAX_RATIO[proto]}) on {len(b)} instances, {np.mean(a < b):.0%} improved"
        )
    print("; ".join(msgs))
    for proto, msg in zip(err_of, msgs):
        b, a = np.array(err_of[proto]).T
        assert np.median(a) / np.median(b) <= MAX_RATIO[proto], msg


def test_viz_writes_an_overlay_of_the_image_size(scenes, initial, tmp_path, capsys):
    from PIL import Image

    split, _ = scenes
    argv, _ = write_inputs(tmp_path, split, initial, 1, draws=DRAWS[:1])
    # One more instance, outside the image: written unchanged, with a warning, and drawn nowhere.
    entries = json.loads((tmp_path / "init.json").read_text())
    entries.append(dict(entries[0], t=[3000.0, 0.0, 600.0]))
    (tmp_path / "init.json").write_text(json.dumps(entries))
    code, _, err = run_cli(argv + ["--out", tmp_path / "out.json", "--viz", tmp_path / "viz" / "overlay.png"], capsys)
    assert code == 0, err
    out = read_out(tmp_path / "out.json")
    assert [e["status"] for e in out[:-1]] == ["refined"] * OBJECTS
    assert out[-1]["status"].startswith("unchanged: projects outside the 320x240 image")
    assert out[-1]["R"] == out[-1]["R_init"] == entries[-1]["R"] and out[-1]["t"] == [3000.0, 0.0, 600.0]
    assert f"init.json: entry {OBJECTS + 1}" in err and "refined 4 of 5 objects" in err
    pic = np.asarray(Image.open(tmp_path / "viz" / "overlay.png"))
    img = split.rgb(0, 1)
    assert pic.shape == img.shape == (H, W, 3)
    changed = (pic != img).any(axis=2)
    assert 0 < changed.mean() < 0.2  # contours only
    red = (pic[..., 0] > 200) & (pic[..., 1] < 60) & changed
    green = (pic[..., 1] > 200) & (pic[..., 0] < 60) & changed
    assert red.sum() > 50 and green.sum() > 50
    assert sorted(p.name for p in (tmp_path / "viz").iterdir()) == ["overlay.png"]  # no temp file left


def test_two_format_equals_R_t_format(scenes, initial, tmp_path, capsys):
    """HappyPose's "TWO": [[qx, qy, qz, qw], [x, y, z] metres] gives the poses of "R" / "t" (mm)."""
    from scipy.spatial.transform import Rotation

    split, _ = scenes
    argv, _ = write_inputs(tmp_path, split, initial, 2, draws=DRAWS[:1])
    code, _, err = run_cli(argv + ["--out", tmp_path / "rt.json"], capsys)
    assert code == 0, err
    entries = json.loads((tmp_path / "init.json").read_text())
    two = [
        {
            "label": e["label"],
            "TWO": [Rotation.from_matrix(e["R"]).as_quat().tolist(), (np.array(e["t"]) / 1000.0).tolist()],
        }
        for e in entries
    ]
    (tmp_path / "two.json").write_text(json.dumps(two))
    i = argv.index("--init")
    code, _, err = run_cli(
        argv[: i + 1] + [tmp_path / "two.json"] + argv[i + 2 :] + ["--out", tmp_path / "two_out.json"], capsys
    )
    assert code == 0, err
    rt, tw = read_out(tmp_path / "rt.json"), read_out(tmp_path / "two_out.json")
    assert [e["label"] for e in rt] == [e["label"] for e in tw]
    for a, b in zip(rt, tw):
        assert np.allclose(a["R_init"], b["R_init"], atol=1e-9) and np.allclose(a["t_init"], b["t_init"], atol=1e-6)
        assert np.allclose(a["R"], b["R"], atol=1e-5) and np.allclose(a["t"], b["t"], atol=1e-3)
        assert a["status"] == b["status"] == "refined"


# ------------------------------------------------------------------------------------------- bad inputs


@pytest.fixture()
def good(scenes, initial, tmp_path):
    """(argv with --out, out path) of a valid call; out is never created by the failing calls below."""
    split, _ = scenes
    argv, _ = write_inputs(tmp_path / "in", split, initial, 0, draws=DRAWS[:1])
    out = tmp_path / "out.json"
    return argv + ["--out", out], out


def _replace(argv, flag, value):
    i = argv.index(flag)
    return argv[: i + 1] + [value] + argv[i + 2 :]


def _edit_init(argv, tmp_path, fn):
    path = Path(argv[argv.index("--init") + 1])
    entries = json.loads(path.read_text())
    fn(entries)
    bad = tmp_path / "bad_init.json"
    bad.write_text(json.dumps(entries))
    return _replace(argv, "--init", bad), bad


def test_unknown_label(good, tmp_path, capsys):
    argv, out = good

    def edit(entries):
        entries[1]["label"] = "teapot"

    argv, bad = _edit_init(argv, tmp_path, edit)
    cli_error(argv, capsys, bad, "entry 2", "unknown label 'teapot'")
    assert not out.exists()


def test_non_rotation_R(good, tmp_path, capsys):
    argv, out = good

    def edit(entries):
        entries[0]["R"] = (1.5 * np.array(entries[0]["R"])).tolist()

    argv, bad = _edit_init(argv, tmp_path, edit)
    cli_error(argv, capsys, bad, "entry 1", "not a rotation")
    assert not out.exists()


def test_reflection_and_behind_camera(good, tmp_path, capsys):
    argv, out = good
    a, bad = _edit_init(argv, tmp_path, lambda es: es[0].update(R=(-np.array(es[0]["R"])).tolist()))
    cli_error(a, capsys, bad, "determinant")
    a, bad = _edit_init(argv, tmp_path, lambda es: es[2].update(t=[0.0, 0.0, -300.0]))
    cli_error(a, capsys, bad, "entry 3", "z > 0")
    a, bad = _edit_init(argv, tmp_path, lambda es: es[0].update(t=(np.array(es[0]["t"]) / 1000).tolist()))
    cli_error(a, capsys, bad, "looks like metres")
    assert not out.exists()


def test_camera_with_non_positive_focal_length(good, tmp_path, capsys):
    argv, out = good
    cam = json.loads(Path(argv[argv.index("--camera") + 1]).read_text())
    cam["K"][0][0] = 0.0
    bad = tmp_path / "bad_camera.json"
    bad.write_text(json.dumps(cam))
    cli_error(_replace(argv, "--camera", bad), capsys, bad, "focal")
    cli_error(_replace(argv, "--camera", "0,288,159.5,119.5"), capsys, "--camera", "focal")
    cam["K"][0][0] = cam["K"][1][1]
    cam["resolution"] = [480, 640]
    bad.write_text(json.dumps(cam))
    cli_error(_replace(argv, "--camera", bad), capsys, bad, "resolution", "240x320")
    assert not out.exists()


def test_missing_mesh_file(good, tmp_path, capsys):
    argv, out = good
    i = argv.index("--mesh")
    label = argv[i + 1].split("=")[0]
    missing = tmp_path / "nowhere" / "ghost.ply"
    cli_error(argv[: i + 1] + [f"{label}={missing}"] + argv[i + 2 :], capsys, missing, "not found")
    assert not out.exists()


def test_mesh_in_metres(good, tmp_path, capsys):
    from scflow.mesh import load_mesh, save_ply

    argv, out = good
    i = argv.index("--mesh")
    label, path = argv[i + 1].split("=", 1)
    m = load_mesh(path)
    m.vertices = m.vertices / 1000.0
    m.__dict__.pop("diameter", None)
    metres = tmp_path / "in_metres.ply"
    save_ply(m, metres)
    cli_error(argv[: i + 1] + [f"{label}={metres}"] + argv[i + 2 :], capsys, metres, "metres", "--scale 1000")
    assert not out.exists()


def test_out_is_an_existing_directory(good, tmp_path, capsys):
    argv, _ = good
    d = tmp_path / "a_dir"
    d.mkdir()
    cli_error(_replace(argv, "--out", d), capsys, d, "is a directory")
    cli_error(argv + ["--viz", d], capsys, d, "is a directory")
    assert list(d.iterdir()) == []


def test_image_together_with_dataset_dir(good, tmp_path, capsys):
    argv, out = good
    cli_error([argv[0], tmp_path / "ds"] + argv[1:], capsys, tmp_path / "ds", "--image")
    cli_error(argv + ["--split", "val"], capsys, "--split", "--image")
    cli_error(argv + ["--shard", "0/2"], capsys, "--shard")
    # and the options of this mode without --image
    i = argv.index("--image")
    cli_error(argv[:i] + argv[i + 2 :], capsys, "--camera", "--mesh", "only with --image")
    assert not out.exists()


def test_duplicate_labels_and_two_with_R(good, tmp_path, capsys):
    argv, out = good
    i = argv.index("--mesh")
    cli_error(argv + ["--mesh", argv[i + 1]], capsys, "given twice")
    a, bad = _edit_init(argv, tmp_path, lambda es: es[0].update(TWO=[[0, 0, 0, 1], [0, 0, 0.5]]))
    cli_error(a, capsys, bad, "not both")
    assert not out.exists()


def test_per_class_checkpoint_is_refused(good, tmp_path, capsys):
    """Objects are known by label here, so a per-class checkpoint (a pose head per trained id) cannot be used."""
    import torch

    from scflow.checkpoint import save_checkpoint
    from scflow.config import get_preset
    from scflow.model.scflow import SCFlow

    argv, out = good
    torch.manual_seed(0)
    cfg, _ = get_preset("tiny", class_agnostic=False, object_ids=(1, 2))
    ckpt = save_checkpoint(
        tmp_path / "per_class",
        SCFlow(cfg),
        cfg,
        {"object_ids": [1, 2], "diameters": [100.0, 100.0], "symmetric": [False, False]},
    )
    cli_error(argv + ["--checkpoint", ckpt], capsys, "per-class", "class-agnostic")
    assert not out.exists()

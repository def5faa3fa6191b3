"""`scflow perturb`: protocol-noise initial poses as a BOP19 CSV, through the CLI."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from scflow.bop.results import read_results_csv
from scflow.cli import main


@pytest.fixture(scope="module")
def demo():
    """(dataset root, GT rows [(scene, im, obj, R, t)] in split order) of the shipped demo split."""
    from scflow.assets import demo_dataset_dir
    from scflow.bop.dataset import BopDataset

    root = Path(demo_dataset_dir())
    sp = BopDataset(root).split("test")
    gt = [
        (s, im, int(g.obj_id), np.asarray(g.R), np.asarray(g.t).reshape(3))
        for s in sp.scene_ids
        for im in sp.image_ids(s)
        for g in sp.gt(s, im)
    ]
    return root, gt


def perturb(root, out, *extra) -> int:
    return main(["perturb", str(root), "--split", "test", "--out", str(out), *extra])


def offsets(rows, gt) -> tuple[np.ndarray, np.ndarray]:
    """(N,3) translation offsets mm and (N,3) rotation offsets (axis-angle of R0 R_gt^T, deg)."""
    from scipy.spatial.transform import Rotation

    assert [(e.scene_id, e.im_id, e.obj_id) for e in rows] == [g[:3] for g in gt]
    dt = np.stack([e.t - g[4] for e, g in zip(rows, gt)])
    rv = np.stack([Rotation.from_matrix(e.R @ g[3].T).as_rotvec(degrees=True) for e, g in zip(rows, gt)])
    return dt, rv


def test_perturb_is_deterministic_and_differs_per_protocol(demo, tmp_path):
    root, gt = demo
    assert perturb(root, tmp_path / "a.csv", "--seed", "7") == 0
    assert perturb(root, tmp_path / "b.csv", "--seed", "7", "--protocol", "detector") == 0
    assert perturb(root, tmp_path / "c.csv", "--seed", "8") == 0
    assert perturb(root, tmp_path / "d.csv", "--seed", "7", "--protocol", "paper") == 0
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()  # default = detector
    a, c, d = (read_results_csv(tmp_path / f"{n}.csv") for n in "acd")
    assert len(a) == len(gt) and all(e.score == 1.0 and e.time == -1.0 for e in a)
    ta, tc, td = (np.stack([e.t for e in r]) for r in (a, c, d))
    assert not np.allclose(ta, tc) and not np.allclose(ta, td)


@pytest.mark.parametrize("protocol, rot, xy, z", [("detector", 5.0, 5.0, 20.0), ("paper", 15.0, 15.0, 50.0)])
def test_noise_statistics_match_the_protocol(demo, tmp_path, protocol, rot, xy, z):
    """Std of the offsets over the demo split's instances (three seeds pooled: 240) within 30% of the
    protocol's (the paper protocol's bounds, 45 deg / 200 mm / ADD <= diameter, trim its tails a little)."""
    root, gt = demo
    dts, rvs = [], []
    for seed in (0, 1, 2):
        assert perturb(root, tmp_path / f"{seed}.csv", "--protocol", protocol, "--seed", str(seed)) == 0
        dt, rv = offsets(read_results_csv(tmp_path / f"{seed}.csv"), gt)
        dts.append(dt)
        rvs.append(rv)
    dt, rv = np.concatenate(dts), np.concatenate(rvs)
    std_t, std_r = dt.std(0), rv.std(0)
    assert np.all(np.abs(std_t - [xy, xy, z]) < 0.3 * np.array([xy, xy, z])), std_t
    # Small Euler angles compose to a rotation vector whose components are ~ the three angles.
    assert np.all(np.abs(std_r - rot) < 0.3 * rot), std_r
    assert np.all(np.abs(dt.mean(0)) < 3 * np.array([xy, xy, z]) / np.sqrt(len(dt)))  # unbiased


def test_bad_output_paths_exit_2_naming_the_path(demo, tmp_path, capsys):
    root, _ = demo
    (tmp_path / "adir").mkdir()
    (tmp_path / "afile").write_text("x")
    bad = [tmp_path / "adir", tmp_path / "afile" / "sub" / "init.csv"]
    for out in bad:
        assert perturb(root, out) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and str(out) in err[0] and err[0].startswith("scflow perturb: error:"), err
    if os.geteuid() != 0:  # root writes anywhere
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        try:
            assert perturb(root, ro / "new" / "init.csv") == 2
            assert str(ro / "new" / "init.csv") in capsys.readouterr().err
        finally:
            ro.chmod(0o755)
    # A missing parent that can be created is fine; a missing dataset is one line, exit 2, and no output.
    assert perturb(root, tmp_path / "new" / "deeper" / "init.csv") == 0
    assert perturb(tmp_path / "nope", tmp_path / "x.csv") == 2
    assert "nope" in capsys.readouterr().err and not (tmp_path / "x.csv").exists()
    with pytest.raises(SystemExit) as e:
        perturb(root, tmp_path / "y.csv", "--protocol", "gdrnpp")
    assert e.value.code == 2


def test_protocol_noise_names():
    from scflow.errors import InputError
    from scflow.protocols import PROTOCOLS, protocol_noise

    assert protocol_noise("detector") == PROTOCOLS["detector"] == (5.0, 5.0, 20.0)
    assert protocol_noise("paper") == (15.0, 15.0, 50.0)
    for bad in ("PoseCNN", 123, None):  # 123: an old positional seed passed where the protocol now goes
        with pytest.raises(InputError, match="protocol"):
            protocol_noise(bad)

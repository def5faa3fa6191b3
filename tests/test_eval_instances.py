"""Per-target errors (ERRORS.csv, the table's re/te medians, AUC) when an object appears more than once in an
image: each target takes the estimate paired with it (BOP matching on ADD(-S) at 0.1d, then the leftover
estimates greedily), never another instance's estimate; a target left without one is 'unmatched'."""

import csv
import math

import numpy as np
import pytest

from scflow.eval import bop19, evaluate_detailed
from scflow.eval.api import read_ply_vertices
from test_eval import _R, _est, make_dataset

R_A, T_A = _R([0.3, -0.2, 0.1]), np.array([-40.0, 0.0, 500.0])  # GT 0
R_B, T_B = _R([-0.1, 0.4, 0.2]), np.array([40.0, 5.0, 510.0])  # GT 1
TWO = {0: [(1, R_A, T_A, 0.9), (1, R_B, T_B, 0.8)]}
TARGETS = [{"scene_id": 1, "im_id": 0, "obj_id": 1, "inst_count": 2}]


def _off(R, t, deg, mm, axis=(1.0, 2.0, -1.0), direction=(3.0, -1.0, 2.0)):
    """(R @ rot(axis, deg), t + mm * unit(direction)): re = deg, te = mm exactly."""
    a = np.asarray(axis) / np.linalg.norm(axis)
    d = np.asarray(direction) / np.linalg.norm(direction)
    return R @ _R(a * math.radians(deg)), t + mm * d


def _add_mssd(pts, R_e, t_e, R_g, t_g):
    dist = np.linalg.norm(pts @ R_e.T + t_e - (pts @ R_g.T + t_g), axis=1)
    return float(dist.mean()), float(dist.max())


def _csv_rows(path):
    with open(path) as f:
        return {int(r["gt_id"]): r for r in csv.DictReader(f)}


# (deg, mm) off GT 0 and GT 1. 0.1 d = 5.39 mm; ADD >= the shift (the box's vertices are centred), so a
# 6 mm shift is never an ADD(-S)-0.1d match, a 2 mm one with 1 deg is.
CASES = {"neither_within_0.1d": ((4.0, 8.0), (2.0, 6.0)), "one_within_0.1d": ((1.0, 2.0), (3.0, 9.0))}


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("first", [0, 1])
def test_two_instances_each_target_gets_its_own_estimate(tmp_path, case, first):
    (da, ma), (db, mb) = CASES[case]
    root = make_dataset(tmp_path / "ds", TWO, targets=TARGETS)
    pts = read_ply_vertices(root / "models" / "obj_000001.ply")
    ea, eb = _off(R_A, T_A, da, ma), _off(R_B, T_B, db, mb)
    # `first` scores highest and comes first: the old rule gave every target not matched at 0.1d estimate 0.
    ests = [_est(0, 1, *ea, 0.9), _est(0, 1, *eb, 0.4)] if first == 0 else [_est(0, 1, *eb, 0.9), _est(0, 1, *ea, 0.4)]
    res = evaluate_detailed(root, "test", ests, vsd=False)
    rows = {r.gt_id: r for r in res.rows}
    assert sorted(rows) == [0, 1]
    want = {0: (da, ma, ea, R_A, T_A), 1: (db, mb, eb, R_B, T_B)}
    for g, (deg, mm, (Re, te), Rg, tg) in want.items():
        e = rows[g].errors
        assert e["re"] == pytest.approx(deg, abs=1e-6) and e["te"] == pytest.approx(mm, abs=1e-9)
        add, mssd = _add_mssd(pts, Re, te, Rg, tg)
        assert e["add"] == pytest.approx(add, rel=1e-9) and e["ad"] == e["add"]
        assert e["mssd"] == pytest.approx(mssd, rel=1e-6)
        assert ests[rows[g].est_id].t.tolist() == te.tolist()
        assert rows[g].matched == (add < 0.1 * _diam(root))
        assert rows[g].status == ("matched" if rows[g].matched else "paired")
    for scope in (res.report["per_object"]["1"], res.report["overall"]):
        assert scope["re_median_deg"] == pytest.approx((da + db) / 2, abs=1e-6)
        assert scope["te_median_mm"] == pytest.approx((ma + mb) / 2, abs=1e-9)
        assert scope["n_targets"] == 2 and scope["n_with_estimate"] == 2 and scope["n_unmatched"] == 0
    # AUC of ADD(-S) follows the same pairing: mean of (100 - e) / 100 of the two paired errors.
    assert res.report["per_object"]["1"]["auc_add"] == pytest.approx(
        np.mean([(100 - rows[g].errors["ad"]) / 100 for g in (0, 1)])
    )
    # ERRORS.csv: one row per target, the same numbers.
    from scflow.eval import report as REP

    out = tmp_path / "ERRORS.csv"
    REP.write_errors_csv(out, res.rows)
    csv_rows = _csv_rows(out)
    for g in (0, 1):
        for c in REP.ERROR_COLUMNS:
            assert float(csv_rows[g][c]) == rows[g].errors[c], (g, c)
        assert csv_rows[g]["status"] == rows[g].status and int(csv_rows[g]["est_id"]) == rows[g].est_id


def _diam(root):
    import json

    return json.loads((root / "models" / "models_info.json").read_text())["1"]["diameter"]


@pytest.mark.parametrize("near", [0, 1])
def test_one_estimate_for_two_instances_leaves_the_other_unmatched(tmp_path, near):
    root = make_dataset(tmp_path / "ds", TWO, targets=TARGETS)
    Rg, tg = (R_A, T_A) if near == 0 else (R_B, T_B)
    est = _est(0, 1, *_off(Rg, tg, 2.0, 6.0), 0.9)
    res = evaluate_detailed(root, "test", [est], vsd=False)
    rows = {r.gt_id: r for r in res.rows}
    far = 1 - near
    assert rows[near].errors["re"] == pytest.approx(2.0, abs=1e-6)
    assert rows[near].errors["te"] == pytest.approx(6.0, abs=1e-9)
    assert rows[near].est_id == 0 and rows[near].status == "paired"
    assert rows[far].errors is None and rows[far].est_id is None and rows[far].status == "unmatched"
    assert not rows[far].matched
    for scope in (res.report["per_object"]["1"], res.report["overall"]):
        assert scope["re_median_deg"] == pytest.approx(2.0, abs=1e-6)
        assert scope["te_median_mm"] == pytest.approx(6.0, abs=1e-9)
        assert (scope["n_targets"], scope["n_with_estimate"], scope["n_unmatched"]) == (2, 1, 1)
    # The unmatched target counts as a miss (inf) in the AUC, as before.
    assert res.report["per_object"]["1"]["auc_add"] == pytest.approx((100 - rows[near].errors["ad"]) / 200)


def test_cli_errors_csv_with_two_instances(tmp_path, capsys):
    from scflow.bop.results import write_results_csv
    from scflow.cli import main

    root = make_dataset(tmp_path / "ds", TWO, targets=TARGETS)
    ea, eb = _off(R_A, T_A, 4.0, 8.0), _off(R_B, T_B, 2.0, 6.0)
    res_csv = tmp_path / "res.csv"
    write_results_csv(res_csv, [_est(0, 1, *eb, 0.9), _est(0, 1, *ea, 0.4)])
    out, err_csv = tmp_path / "REPORT.json", tmp_path / "errors.csv"
    assert (
        main(
            ["eval", str(root), "--results", str(res_csv), "--out", str(out), "--errors", str(err_csv), "--vsd", "off"]
        )
        == 0
    )
    with open(err_csv) as f:
        header = next(csv.reader(f))
    assert header == [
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
    rows = _csv_rows(err_csv)
    assert float(rows[0]["re"]) == pytest.approx(4.0, abs=1e-6) and float(rows[0]["te"]) == pytest.approx(8.0)
    assert float(rows[1]["re"]) == pytest.approx(2.0, abs=1e-6) and float(rows[1]["te"]) == pytest.approx(6.0)
    assert (rows[0]["est_id"], rows[1]["est_id"]) == ("1", "0")
    assert rows[0]["status"] == rows[1]["status"] == "paired"
    avg = [ln for ln in capsys.readouterr().out.splitlines() if ln.strip().startswith("Avg. ")][0].split()
    assert (float(avg[-2]), float(avg[-1])) == (3.0, 7.0)  # the table's median re (deg), te (mm)


def test_pairing_keeps_the_bop_match_then_hands_out_the_leftovers():
    # A (higher score): 0.12 d to GT0, 0.13 d to GT1 (no 0.1 d match); B: 0.02 d to GT0, 0.4 d to GT1.
    # Matching at 0.1 d: A none, B -> GT0. Leftover A -> GT1 (the only target left), not GT0.
    ad = np.array([[[0.12], [0.13]], [[0.02], [0.4]]])
    g = bop19.TargetGroup(
        0, 0, 1, 2, [0, 1], np.array([True, True]), est_ids=[5, 3], scores=np.array([0.9, 0.5]), errors={"ad": ad}
    )
    pair, hit = bop19.pair_targets(g, "ad", 0.1, ad[:, :, 0])
    assert pair.tolist() == [1, 0] and hit.tolist() == [True, False]
    # An unthresholded greedy pass alone would have given A GT0 and B GT1 (0.4 d) instead.
    # More targets than estimates: the lowest-error one takes it, the other gets -1.
    g1 = bop19.TargetGroup(
        0, 0, 1, 2, [0, 1], np.array([True, True]), est_ids=[0], scores=np.array([0.9]), errors={"ad": ad[:1]}
    )
    pair, hit = bop19.pair_targets(g1, "ad", 0.1, ad[:1, :, 0])
    assert pair.tolist() == [0, -1] and hit.tolist() == [False, False]
    # An invalid GT is never paired.
    g2 = bop19.TargetGroup(
        0, 0, 1, 1, [0, 1], np.array([False, True]), est_ids=[0], scores=np.array([0.9]), errors={"ad": ad[:1]}
    )
    assert bop19.pair_targets(g2, "ad", 0.1, ad[:1, :, 0])[0].tolist() == [-1, 0]
    # No estimates at all.
    g3 = bop19.TargetGroup(0, 0, 1, 2, [0, 1], np.array([True, True]))
    assert bop19.pair_targets(g3, "ad", 0.1, np.zeros((0, 2)))[0].tolist() == [-1, -1]

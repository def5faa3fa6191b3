"""`evaluate(dataset_root, split, estimates, ...) -> report dict`: BOP19 AR plus ADD(-S) accuracies.

Follows the toolkit's eval_calc_errors.py / eval_calc_scores.py (see bop19.py and docs/bop.md): evaluation
models from `models_eval/` when present (else `models/`), vertices read in float64 exactly as the PLY
stores them, top-`inst_count` estimates per object per image, every estimate against every GT instance
of its object, the toolkit's pre-checks, VSD on depth rendered at the full image size with the image's K
(all poses of one image in one render call). The per-target rows (ERRORS.csv, re/te medians, AUC) pair each
target with one estimate of its own (`bop19.pair_targets`, see `_error_rows`).
"""

from __future__ import annotations

import math
import os
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from scflow.errors import BopFormatError, InputError, MeshError
from scflow.eval import bop19, metrics as M
from scflow.eval.report import ErrorRow, build_report, format_table, write_errors_csv, write_plots, write_report_json


def read_ply_vertices(path: str | os.PathLike) -> np.ndarray:
    """(N,3) float64 vertex positions of a PLY exactly as the toolkit's `inout.load_ply` reads them (ASCII
    numbers straight to float64, binary values widened), so point errors match it to the last bit: the
    mesh module's reader (`scflow.mesh.load_ply_vertices`, which parses no faces), with its errors raised as
    BopFormatError naming the file."""
    from scflow.mesh import load_ply_vertices

    try:
        return load_ply_vertices(path)
    except MeshError as err:
        raise BopFormatError(err.where, err.problem) from None


@dataclass
class ObjectModel:
    """What the evaluation needs of one object: float64 vertices (N,3), symmetry set, diameter, `ad` kind."""

    pts: np.ndarray
    syms: M.SymmetrySet
    diameter: float
    symmetric: bool
    probe: np.ndarray | None = None  # vertex subset bounding the MSSD/MSPD search over symmetries


@dataclass
class EvalResult:
    report: dict
    rows: list[ErrorRow]
    groups: list[bop19.TargetGroup]


def _eval_models_subdir(root: Path) -> str:
    return "models_eval" if (root / "models_eval" / "models_info.json").is_file() else "models"


def _result_lines(path: Path) -> list[int]:
    """Line numbers of the estimate rows of a results file, in the order read_results_csv returns them."""
    out = []
    for i, raw in enumerate(path.read_text().splitlines(), start=1):
        line = raw.strip()
        if not line or (not out and i == 1 and line.replace(" ", "").startswith("scene_id")):
            continue
        out.append(i)
    return out


def _check_estimates(ests, split, infos, where_of) -> None:
    scenes = set(split.scene_ids)
    for i, e in enumerate(ests):
        if e.scene_id not in scenes:
            raise InputError(where_of(i), f"scene {e.scene_id} is not in split '{split.name}' of {split.dataset.root}")
        if e.im_id not in split.scene_camera(e.scene_id):
            raise InputError(where_of(i), f"image {e.im_id} is not in scene {e.scene_id} of split '{split.name}'")
        if e.obj_id not in infos:
            raise InputError(where_of(i), f"object {e.obj_id} is not in the dataset's models (known: {sorted(infos)})")


def _image_width(root: Path, split, scene_id: int, im_id: int, cache: dict) -> int:
    """Image width for the MSPD normalisation: root camera.json 'width' (the toolkit's fixed im_size),
    else the width of the image itself."""
    if "camera" not in cache:
        cache["camera"] = None
        cam = root / "camera.json"
        if cam.is_file():
            from scflow.bop.jsonio import load_json

            data = load_json(cam)
            w = data.get("width") if isinstance(data, dict) else None
            cache["camera"] = int(w) if w else None
    if cache["camera"]:
        return cache["camera"]
    key = (scene_id, im_id)
    if key not in cache:
        cache[key] = int(split.rgb(scene_id, im_id).shape[1])
    return cache[key]


def _pose(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t).reshape(3)
    return T


def _bbox(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    rows, cols = np.nonzero(mask.any(1))[0], np.nonzero(mask.any(0))[0]
    if rows.size == 0:
        return None
    return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1


def _render_depths(renderer, obj_ids: list[int], poses: list[np.ndarray], K: np.ndarray, size, chunk: int = 16):
    import torch

    out = []
    for a in range(0, len(obj_ids), chunk):
        ids = obj_ids[a : a + chunk]
        P = torch.as_tensor(np.stack(poses[a : a + chunk]), dtype=torch.float32)
        Kb = torch.as_tensor(np.repeat(K[None], len(ids), 0), dtype=torch.float32)
        out += list(renderer.render(ids, P, Kb, size, xyz=False).depth.cpu().numpy())
    return out


def _vsd_image(renderer, depth_test, K, pairs, models, delta) -> dict:
    """VSD for every (est, gt) pair of one image, rendering each distinct pose once, in one batch.

    pairs: list of (key, obj_id, (R_e, t_e), (R_g, t_g)); returns {key: [10 floats]}."""
    taus = bop19.VSD_TAUS
    poses, ids, index = [], [], {}
    need = []
    for key, obj, pe, pg in pairs:
        diam = models[obj].diameter
        if not M.overlapping_sphere_projections(0.5 * diam, pe[1], pg[1]):
            continue
        need.append((key, obj, pe, pg))
        for p in (pe, pg):
            k = (obj, p[0].tobytes(), np.asarray(p[1]).tobytes())
            if k not in index:
                index[k] = len(poses)
                poses.append(_pose(*p))
                ids.append(obj)
    out = {key: [1.0] * len(taus) for key, *_ in pairs}
    if not need:
        return out
    depths = _render_depths(renderer, ids, poses, K, depth_test.shape)
    dists = [M.depth_to_dist(d, K) for d in depths]
    boxes = [_bbox(d > 0) for d in depths]
    dist_test = M.depth_to_dist(depth_test, K)
    for key, obj, pe, pg in need:
        ie = index[(obj, pe[0].tobytes(), np.asarray(pe[1]).tobytes())]
        ig = index[(obj, pg[0].tobytes(), np.asarray(pg[1]).tobytes())]
        bs = [b for b in (boxes[ie], boxes[ig]) if b is not None]
        if not bs:
            continue  # nothing rendered: empty union -> 1.0
        # Pixels outside both silhouettes are in neither visibility mask: crop without changing the result.
        r0, r1 = min(b[0] for b in bs), max(b[1] for b in bs)
        c0, c1 = min(b[2] for b in bs), max(b[3] for b in bs)
        sl = (slice(r0, r1), slice(c0, c1))
        out[key] = M.vsd_from_dist(dist_test[sl], dists[ie][sl], dists[ig][sl], delta, taus, models[obj].diameter)
    return out


def load_object_models(
    models_dir: Path,
    infos: dict,
    obj_ids: Iterable[int],
    symmetric_obj_ids=None,
    max_sym_disc_step: float = bop19.MAX_SYM_DISC_STEP,
) -> dict[int, ObjectModel]:
    from scflow.bop.models import is_symmetric, model_path, symmetry_transformations

    out = {}
    for o in sorted(set(obj_ids)):
        p = model_path(models_dir, o)
        if not p.is_file():
            raise BopFormatError(str(p), f"model of object {o} not found")
        info = infos[o]
        sym = is_symmetric(info) if symmetric_obj_ids is None else o in set(symmetric_obj_ids)
        pts = read_ply_vertices(p)
        syms = M.stack_symmetries(symmetry_transformations(info, max_sym_disc_step))
        out[o] = ObjectModel(
            pts, syms, float(info.diameter), bool(sym), M.probe_indices(pts) if len(syms) > 8 else None
        )
    return out


def evaluate_detailed(
    dataset_root: str | os.PathLike,
    split: str = "test",
    estimates=None,
    *,
    vsd: bool | str = "auto",
    renderer=None,
    render_backend: str = "auto",
    device: str = "cpu",
    vsd_delta: float | None = None,
    symmetric_obj_ids: Sequence[int] | None = None,
    models_subdir: str | None = None,
    targets=None,
    progress: bool = False,
) -> EvalResult:
    """Evaluate `estimates` (a results CSV path or a list of PoseEstimate) on a BOP split.

    vsd: True, False or "auto" (computed when the first target image has a depth file). renderer: an
    existing Renderer (meshes are added), else one is created with `render_backend`/`device`."""
    from scflow.bop.dataset import BopDataset

    root = Path(dataset_root)
    ds = BopDataset(root, models_subdir=models_subdir or _eval_models_subdir(Path(os.path.abspath(root))))
    sp = ds.split(split)
    infos = ds.models_info
    ests, where_of = _read_estimates(estimates)
    _check_estimates(ests, sp, infos, where_of)

    targets_org = bop19.organize_targets(sp.targets() if targets is None else targets)
    tpath = ds.targets_path if ds.targets_path.is_file() else "targets"
    for (s, i), objs in targets_org.items():
        for o in objs:
            if o not in infos:
                raise BopFormatError(
                    str(tpath), f"target object {o} (scene {s}, im {i}) has no entry in models_info.json"
                )
    models = load_object_models(
        ds.models_dir, infos, {o for objs in targets_org.values() for o in objs}, symmetric_obj_ids
    )
    by_key: dict[tuple[int, int, int], list[int]] = {}
    for i, e in enumerate(ests):
        by_key.setdefault((e.scene_id, e.im_id, e.obj_id), []).append(i)

    if vsd == "auto":
        vsd = _depth_available(sp, targets_org)
    delta = vsd_delta if vsd_delta is not None else (5.0 if root.resolve().name == "itodd" else bop19.VSD_DELTA_MM)
    if vsd and renderer is None:
        from scflow.render import create_renderer

        renderer = create_renderer(render_backend, device)
    if vsd:
        from scflow.bop.models import load_models

        for o, mesh in load_models(ds.models_dir, models).items():
            renderer.add_mesh(o, mesh)

    groups: list[bop19.TargetGroup] = []
    rows: list[ErrorRow] = []
    raw_of: dict[int, dict] = {}  # id(group) -> {(e, g): raw errors}
    width_cache: dict = {}
    items = list(targets_org.items())
    if progress:
        from tqdm import tqdm

        items = tqdm(items, desc="eval", unit="im", file=sys.stderr)
    for (scene_id, im_id), im_targets in items:
        gts = sp.gt(scene_id, im_id)
        K, _ = sp.camera(scene_id, im_id)
        gt_obj = [g.obj_id for g in gts]
        try:
            visib = [float(x["visib_fract"]) for x in sp.gt_info(scene_id, im_id)]
        except (BopFormatError, KeyError):
            visib = None
        valid = bop19.valid_gt_mask(gt_obj, visib, im_targets)
        width = _image_width(ds.root, sp, scene_id, im_id, width_cache)
        img_groups, vsd_pairs = [], []
        for obj_id, inst_count in im_targets.items():
            cand = by_key.get((scene_id, im_id, obj_id), [])
            grp, raw, pairs = _target_group(
                scene_id, im_id, obj_id, inst_count, cand, ests, gts, valid, K, models[obj_id], width, vsd
            )
            vsd_pairs += [((len(img_groups), a, b), *rest) for (a, b), *rest in pairs]
            img_groups.append(grp)
            raw_of[id(grp)] = raw
        if vsd and vsd_pairs:
            depth = sp.depth(scene_id, im_id)
            for (gi, a, b), v in _vsd_image(renderer, depth, K, vsd_pairs, models, delta).items():
                img_groups[gi].errors["vsd"][a, b] = v
        groups += img_groups
    for grp in groups:
        rows += _error_rows(grp, raw_of[id(grp)])
    rows.sort(key=lambda r: (r.scene_id, r.im_id, r.gt_id))
    ar = bop19.average_recalls(groups, with_vsd=bool(vsd))
    meta = {
        "dataset": str(ds.root),
        "split": sp.name,
        "models": ds.models_dir.name,
        "n_estimates": len(ests),
        "vsd": bool(vsd),
        "vsd_delta_mm": delta if vsd else None,
        "symmetric_obj_ids": sorted(o for o, m in models.items() if m.symmetric),
        "add_rule": "BOP greedy matching on error 'ad' (ADD-S if symmetric), e/d < k strict; "
        "accuracy = matched/n_targets",
        "auc_rule": "exact integral over 0-100 mm of fraction(ADD(-S) < th) of the ERRORS.csv estimate, normalised",
        "pairing_rule": (
            "per-target rows (ERRORS.csv, re/te medians, AUC): the estimate the BOP matching on ADD(-S) "
            "at 0.1d assigns, else a leftover estimate (descending score, lowest raw ADD(-S)), one per "
            "target, else unmatched (no errors, not in the medians, n_unmatched)"
        ),
        "overall_rule": "add_*, auc_*, acc_5deg_5cm: mean over objects; ar_*: BOP recalls over all targets",
    }
    return EvalResult(build_report(groups, rows, ar, meta), rows, groups)


def _read_estimates(estimates) -> tuple[list, Callable[[int], str]]:
    """A results CSV path or a list of PoseEstimate -> (estimates, where_of(i): where estimate i came from)."""
    from scflow.bop.results import read_results_csv

    if estimates is None:
        raise InputError("estimates", "no estimates given (a results CSV path or a list of PoseEstimate)")
    if isinstance(estimates, (str, os.PathLike)):
        rpath = Path(estimates)
        ests = read_results_csv(rpath)
        lines = _result_lines(rpath)
        return ests, lambda i: f"{rpath}:{lines[i] if i < len(lines) else '?'}"
    ests = list(estimates)
    return ests, lambda i: f"estimate {i} (scene {ests[i].scene_id}, im {ests[i].im_id}, obj {ests[i].obj_id})"


def _depth_available(sp, targets_org: dict) -> bool:
    """vsd="auto": VSD is computed when the first target image has a usable depth file (else a warning)."""
    if not targets_org:
        return False
    s0, i0 = next(iter(targets_org))
    try:
        sp.depth(s0, i0)
        return True
    except BopFormatError as err:
        warnings.warn(
            f"no usable depth images, VSD (and hence AR) is not computed: {err}", RuntimeWarning, stacklevel=3
        )
        return False


def _target_group(scene_id, im_id, obj_id, inst_count, cand, ests, gts, valid, K, mdl, width, vsd):
    """One object's targets in one image against its top-scored estimates -> (bop19.TargetGroup with the
    ad / mssd / mspd / re,te errors of every (estimate, GT) pair, {(a, b): raw errors}, the (a, b) pairs that
    need VSD with (obj_id, estimate pose, GT pose))."""
    top = [cand[j] for j in bop19.top_estimates([ests[c].score for c in cand], inst_count)]
    gt_ids = [g for g, gt in enumerate(gts) if gt.obj_id == obj_id]
    E, G = len(top), len(gt_ids)
    err = {k: np.zeros((E, G, n)) for k, n in (("ad", 1), ("mssd", 1), ("mspd", 1), ("rete", 2), ("vsd", 10))}
    raw, pairs = {}, []
    for a, ei in enumerate(top):
        e = ests[ei]
        for b, g in enumerate(gt_ids):
            gt = gts[g]
            r = _raw_errors(e.R, e.t, gt.R, gt.t, K, mdl)
            raw[(a, b)] = r
            overlap = M.spheres_overlap(e.t, gt.t, mdl.diameter)
            err["ad"][a, b, 0] = (r["ad"] if overlap else math.inf) / mdl.diameter
            err["mssd"][a, b, 0] = (r["mssd"] if overlap else math.inf) / mdl.diameter
            err["mspd"][a, b, 0] = (640.0 / width) * r["mspd"]
            err["rete"][a, b] = (r["re"], r["te"])
            if vsd:
                pairs.append(((a, b), obj_id, (e.R, e.t), (gt.R, gt.t)))
    grp = bop19.TargetGroup(
        scene_id,
        im_id,
        obj_id,
        inst_count,
        gt_ids,
        np.array([valid[g] for g in gt_ids], dtype=bool),
        est_ids=top,
        scores=np.array([ests[c].score for c in top], dtype=np.float64),
        errors=err,
    )
    return grp, raw, pairs


def _raw_errors(R_e, t_e, R_g, t_g, K, mdl: ObjectModel) -> dict[str, float]:
    pts = mdl.pts
    d = {
        "add": M.add(R_e, t_e, R_g, t_g, pts),
        "adds": M.adi(R_e, t_e, R_g, t_g, pts),
        "re": M.re(R_e, R_g),
        "te": M.te(t_e, t_g),
        "proj": M.proj(R_e, t_e, R_g, t_g, K, pts),
        "mssd": M.mssd(R_e, t_e, R_g, t_g, pts, mdl.syms, mdl.probe),
        "mspd": M.mspd(R_e, t_e, R_g, t_g, K, pts, mdl.syms, mdl.probe),
    }
    d["ad"] = d["adds"] if mdl.symmetric else d["add"]
    return d


def _error_rows(grp: bop19.TargetGroup, raw: dict) -> list[ErrorRow]:
    """One row per valid GT, with the raw errors of the estimate paired with it (`bop19.pair_targets`):
    the estimate the BOP matching on ADD(-S) at 0.1 d assigns to it (`matched`), else one of the
    estimates that matching left unused (descending score, each to the free target with the lowest raw
    ADD(-S)), else none (`errors` None: 'unmatched', left out of the medians). Never an estimate already
    given to another instance of the object."""
    rank = np.zeros((len(grp.est_ids), len(grp.gt_ids)))
    for (a, b), r in raw.items():
        rank[a, b] = r["ad"]
    pair, hit = bop19.pair_targets(grp, "ad", bop19.ADD_THRESHOLDS["0.1d"], rank)
    out = []
    for b, g in enumerate(grp.gt_ids):
        if not grp.gt_valid[b]:
            continue
        a = int(pair[b])
        if a < 0:
            out.append(ErrorRow(grp.scene_id, grp.im_id, grp.obj_id, g, None))
            continue
        out.append(
            ErrorRow(
                grp.scene_id, grp.im_id, grp.obj_id, g, raw[(a, b)], matched=bool(hit[b]), est_id=int(grp.est_ids[a])
            )
        )
    return out


def evaluate(
    dataset_root: str | os.PathLike,
    split: str = "test",
    estimates=None,
    *,
    out_json: str | os.PathLike | None = None,
    errors_csv: str | os.PathLike | None = None,
    plots_dir: str | os.PathLike | None = None,
    print_table: bool = False,
    **kwargs,
) -> dict:
    """Evaluate and return the report dict ({"overall", "per_object", "meta"}); optionally write
    REPORT.json, ERRORS.csv and plots, and print the table. kwargs go to `evaluate_detailed`."""
    res = evaluate_detailed(dataset_root, split, estimates, **kwargs)
    if out_json is not None:
        write_report_json(out_json, res.report)
    if errors_csv is not None:
        write_errors_csv(errors_csv, res.rows)
    if plots_dir is not None:
        write_plots(plots_dir, res.groups)
    if print_table:
        print(format_table(res.report))
    return res.report

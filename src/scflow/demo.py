"""The out-of-the-box demo: perturb the GT of the shipped demo test split, refine, evaluate, draw.

`run_demo()` builds (or reuses) the 20-image demo split, makes initial poses with the noise of an
evaluation protocol (`scflow.protocols`; default `detector`: Euler angles N(0, 5 deg) each, x/y N(0, 5 mm),
z N(0, 20 mm); `paper`: the paper's training noise 15 deg / 15 / 15 / 50 mm; fixed seed), refines them with the
demo checkpoint, evaluates initial and refined poses with `eval.api.evaluate`, and writes to `out_dir`:
init.csv, refined.csv, report_init.json, report_refined.json, summary.json and one PNG per image
(contours at the initial pose in red and at the refined pose in green, plus per-iteration strips). Where
the refiner polishes (scflow.polish, the demo checkpoint's default), the network's own poses are scored too
(network.csv, report_network.json) and get their own row. With
`baseline=True` the learning-free DIS-flow + PnP loop (scflow.baseline) refines the same initial poses
(baseline.csv, report_baseline.json) and gets a row in the table; `format_comparison` puts several protocols'
runs side by side (what `scflow demo` prints).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

import numpy as np
import torch

# Kept importable from here for older callers; it lives in scflow.protocols (signature
# (split, protocol, seed, models_info): an old positional seed is refused there as an unknown protocol).
from scflow.protocols import perturbed_initial_poses  # noqa: F401

DEMO_SEED = 0
DEMO_PROTOCOL = "detector"


def describe_protocol(name: str) -> str:
    """One line saying how the initial poses were made, e.g. for the demo's table."""
    from scflow.protocols import protocol_noise

    rot, xy, z = protocol_noise(name)
    return f"initial poses: GT + {name} noise (Euler N(0,{rot:g} deg) each, x/y N(0,{xy:g} mm), z N(0,{z:g} mm))"


def _metric(report: dict, *names: str) -> float | None:
    """First of `names` found in report["overall"] (or the report itself); None when absent."""
    for src in (report.get("overall") if isinstance(report.get("overall"), dict) else None, report):
        if src:
            for n in names:
                v = src.get(n)
                if isinstance(v, (int, float)):
                    return float(v)
    return None


def format_table(
    rep_init: dict,
    rep_ref: dict,
    ms_per_object: float,
    protocol: str | None = None,
    baseline: tuple | None = None,
    network: dict | None = None,
) -> str:
    """The demo's short result table: ADD(-S)-0.1d (%), AR and ms per object for initial/refined poses
    (and the network's before the polish, `network` = its report, and the baseline's, `baseline` = (report,
    ms_per_object)), and (with `protocol`) a last line naming the noise of the initial poses."""

    def pct(v):
        return "   n/a" if v is None else f"{100 * v:6.1f}"

    def ar(v):
        return "   n/a" if v is None else f"{v:6.3f}"

    lines = [f"{'poses':10s} {'ADD(-S)-0.1d %':>15s} {'AR':>7s} {'ms/object':>10s}"]
    rows = [("initial", rep_init, None)]
    if network is not None:
        rows.append(("network", network, None))
    rows.append(("refined", rep_ref, ms_per_object))
    if baseline is not None:
        rows.append(("DIS+PnP", baseline[0], baseline[1]))
    for name, rep, ms in rows:
        add = _metric(rep, "add_0.1d", "add(-s)_0.1d", "adds_0.1d", "add-s_0.1d")
        lines.append(
            f"{name:10s} {pct(add):>15s} {ar(_metric(rep, 'ar', 'AR', 'bop19_average_recall')):>7s} "
            f"{'-' if ms is None else f'{ms:.1f}':>10s}"
        )
    if protocol is not None:
        lines.append(describe_protocol(protocol))
    return "\n".join(lines)


def run_demo(
    out_dir: str | os.PathLike = "scflow_demo",
    checkpoint: str = "demo",
    device: str = "auto",
    seed: int = DEMO_SEED,
    iters: int | None = None,
    cycles: int | None = None,
    figures: bool = True,
    progress: bool = True,
    log: Callable[[str], None] = print,
    dataset_dir: str | os.PathLike | None = None,
    split_name: str = "test",
    protocol: str = DEMO_PROTOCOL,
    baseline: bool = False,
    log_table: bool = True,
    polish: str | None = None,
) -> dict:
    """Run the demo end to end; returns a summary dict (also written as summary.json).

    dataset_dir: a BOP dataset with GT to run on instead of the demo split (built on first use).
    protocol: the initial-pose noise, a name of `scflow.protocols.PROTOCOLS` ("detector" or "paper").
    baseline: also refine the same initial poses with the learning-free baseline (scflow.baseline).
    log_table: log the result table (the CLI prints one table for all its protocols instead).
    polish: "none" | "dis" (scflow.polish), default the checkpoint's recommendation."""
    import time

    from scflow.bop.dataset import BopDataset
    from scflow.bop.results import write_results_csv
    from scflow.eval.api import evaluate
    from scflow.io_utils import write_json_atomic
    from scflow.protocols import protocol_noise
    from scflow.refine import Refiner
    from scflow.refine_bop import refine_estimates

    t_start = time.perf_counter()
    noise = protocol_noise(protocol)  # an unknown name fails before any work
    # The checkpoint first: a missing one fails before the dataset build and before any output.
    if dataset_dir is None:
        from scflow.assets import demo_dataset_dir, demo_models_dir

        models = demo_models_dir()
    else:
        models = Path(dataset_dir) / "models"
    refiner = Refiner.from_checkpoint(
        checkpoint, meshes=models, device=device, iters=iters, cycles=cycles, polish=polish
    )
    root = Path(demo_dataset_dir() if dataset_dir is None else dataset_dir)
    dataset = BopDataset(root)
    split = dataset.split(split_name)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    try:
        info = dataset.models_info
    except Exception:  # the rejection test is a nicety; the noise itself does not need models_info
        info = None
    init = perturbed_initial_poses(split, protocol, seed, info)
    write_results_csv(out / "init.csv", init)
    refined, summary = refine_estimates(
        refiner, split, init, progress=progress, where=str(out / "init.csv"), warn=log, keep_iterations=True
    )
    write_results_csv(out / "refined.csv", refined)
    rep_init = evaluate(root, split_name, init, out_json=out / "report_init.json")
    rep_ref = evaluate(root, split_name, refined, out_json=out / "report_refined.json")
    rep_net = None
    if refiner.polish != "none":  # the network's last pose of every row, before the polish: no extra work
        from dataclasses import replace

        last = {r: ip[-1] for r, ip in summary["iter_poses"].items()}
        net = [replace(e, R=last[r][:3, :3].copy(), t=last[r][:3, 3].copy()) for r, e in enumerate(refined)]
        write_results_csv(out / "network.csv", net)
        rep_net = evaluate(root, split_name, net, out_json=out / "report_network.json")
    base = None
    if baseline:
        base = _run_baseline(split, models, init, out, log)
        base["report"] = evaluate(root, split_name, base.pop("rows"), out_json=out / "report_baseline.json")
    n_fig = 0
    if figures:
        n_fig = write_figures(out, refiner, split, init, refined, summary["iter_poses"])
    table = format_table(
        rep_init,
        rep_ref,
        summary["ms_per_object"],
        protocol,
        None if base is None else (base["report"], base["ms"]),
        rep_net,
    )
    result = {
        "dataset": str(root),
        "checkpoint": refiner.name,
        "device": str(refiner.device),
        "protocol": protocol,
        "noise": {"rot_std_deg": noise[0], "xy_std_mm": noise[1], "z_std_mm": noise[2]},
        "seed": int(seed),
        "instances": summary["instances"],
        "images": summary["images"],
        "passed_through": summary["passed_through"],
        "ms_per_object": summary["ms_per_object"],
        "stages_s": summary["stages_s"],
        "iters": refiner.iters,
        "cycles": refiner.cycles,
        "polish": refiner.polish,
        "initial": {"add_0.1d": _metric(rep_init, "add_0.1d"), "ar": _metric(rep_init, "ar")},
        "refined": {"add_0.1d": _metric(rep_ref, "add_0.1d"), "ar": _metric(rep_ref, "ar")},
        "figures": n_fig,
        "wall_s": time.perf_counter() - t_start,
    }
    if rep_net is not None:
        result["network"] = {"add_0.1d": _metric(rep_net, "add_0.1d"), "ar": _metric(rep_net, "ar")}
    if base is not None:
        result["baseline"] = {
            "method": "DIS flow + RANSAC-PnP (scflow.baseline), 3 rounds",
            "add_0.1d": _metric(base["report"], "add_0.1d"),
            "ar": _metric(base["report"], "ar"),
            "ms_per_object": base["ms"],
        }
    write_json_atomic(out / "summary.json", _jsonable(result))
    if log_table:
        log(table)
    extra = ", network.csv, report_network.json" if rep_net is not None else ""
    extra += ", baseline.csv, report_baseline.json" if base is not None else ""
    log(
        f"wrote {out}/init.csv, refined.csv, report_init.json, report_refined.json{extra} and {n_fig} pictures "
        f"({result['wall_s']:.0f} s)"
    )
    result["table"] = table
    return result


def _run_baseline(split, models: Path, init: list, out: Path, log) -> dict:
    """The learning-free baseline on the demo's initial poses -> {"rows", "ms"}; writes baseline.csv."""
    from scflow.baseline import refine_estimates as baseline_refine
    from scflow.bop.results import write_results_csv

    rows, summary = baseline_refine(split, models, init, backend="auto", log=lambda m: None)
    write_results_csv(out / "baseline.csv", rows)
    # The mean (total time / instances), as the refiner's ms_per_object, so the two rows compare.
    return {"rows": rows, "ms": summary["ms_per_object_mean"]}


def format_comparison(results: list[dict]) -> str:
    """One table for several `run_demo` results (one per protocol), side by side: ADD(-S)-0.1d (%) and AR of
    the initial poses, scflow's and (where run) the baseline's, and ms per object."""

    def cell(m: dict | None, ms: float | None = None) -> str:
        if not m:
            return f"{'-':>6s} {'-':>6s} {'-':>7s}"
        add, ar = m.get("add_0.1d"), m.get("ar")
        a = "   n/a" if add is None else f"{100 * add:6.1f}"
        r = "   n/a" if ar is None else f"{ar:6.3f}"
        return f"{a} {r} {'-' if ms is None else f'{ms:.1f}':>7s}"

    head = f"{'':26s}" + "".join(f" | {r['protocol'] + ' noise':^21s}" for r in results)
    sub = f"{'poses':26s}" + "".join(f" | {'ADD %':>6s} {'AR':>6s} {'ms/obj':>7s}" for _ in results)
    c = results[0].get("cycles", 1)
    cyc = f"{c} cycle{'s' if c != 1 else ''}"
    rows = [("initial", [cell(r["initial"]) for r in results])]
    if any("network" in r for r in results):
        rows.append((f"scflow network ({cyc})", [cell(r.get("network")) for r in results]))
        rows.append(("+ DIS polish (2 rounds)", [cell(r["refined"], r["ms_per_object"]) for r in results]))
    else:
        rows.append((f"scflow ({cyc})", [cell(r["refined"], r["ms_per_object"]) for r in results]))
    if any("baseline" in r for r in results):
        rows.append(
            (
                "DIS+PnP baseline",
                [cell(r.get("baseline"), (r.get("baseline") or {}).get("ms_per_object")) for r in results],
            )
        )
    lines = [head, sub] + [f"{n:26s}" + "".join(f" | {x}" for x in cells) for n, cells in rows]
    lines += [describe_protocol(r["protocol"]) for r in results]
    return "\n".join(lines)


def write_figures(out: Path, refiner, split, init: list, refined: list, iter_poses: dict[int, np.ndarray]) -> int:
    """One PNG per image, `{scene:06d}_{im:06d}.png`: contours (initial red, refined green) and strips."""
    from scflow.visualize import refinement_figure, save_png

    by_image: dict[tuple[int, int], list[int]] = {}
    for i, e in enumerate(init):
        by_image.setdefault((e.scene_id, e.im_id), []).append(i)
    for (s, im), rows in by_image.items():
        img = split.rgb(s, im)
        K = split.camera(s, im)[0]
        ids = [init[r].obj_id for r in rows]
        T0 = np.stack([_pose(init[r]) for r in rows])
        T1 = np.stack([_pose(refined[r]) for r in rows])
        n_it = len(iter_poses[rows[0]]) if rows[0] in iter_poses else 0
        its = [
            torch.from_numpy(np.stack([iter_poses[r][k] if r in iter_poses else T0[j] for j, r in enumerate(rows)]))
            for k in range(n_it)
        ]
        pts = [refiner.points(o) for o in ids]
        fig = refinement_figure(
            refiner.renderer, img, K, ids, torch.from_numpy(T0), torch.from_numpy(T1), its or None, pts
        )
        save_png(out / f"{s:06d}_{im:06d}.png", fig)
    return len(by_image)


def _pose(e) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(e.R, dtype=np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(e.t, dtype=np.float64).reshape(3)
    return T


def _jsonable(obj):
    """Reports may hold numpy scalars/arrays or NaN (no estimate): plain JSON types, NaN -> None."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if np.isfinite(v) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, (str, int, bool)) or obj is None:
        return obj
    return str(obj)

"""Reproduce the paper's ablation, robustness, iteration, occlusion and training-curve claims on a BOP dataset.

    python benchmarks/paper_claims/run.py --dataset ROOT --train-split train --test-split test \
        --config cpu --steps N --batch-size B --seed S --out DIR [--variants all] [--init CSV] \
        [--eval-every N] [--device auto] [--max-test-targets N]

Trains the four ablation variants (free+pnp = PFA, free+regressor, shape+pnp, shape+regressor = SCFlow)
with identical data, steps, seed and crop size; refines held-out test targets from initial poses (the
paper's noise around GT, written as BOP19 CSVs first, or --init CSV); evaluates with scflow.eval.api; writes
DIR/results.json and DIR/report.md with plots (report.py rebuilds them from results.json alone).
Every stage writes its outputs atomically and is skipped when they exist, so re-running resumes.
See benchmarks/paper_claims/README.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import sys
import time
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from scflow.errors import InputError, ScflowError  # noqa: E402
from scflow.io_utils import write_json_atomic  # noqa: E402

from claims_helpers import PAPER_NOISE, git_commit, gt_base, hardware, noisy, select_targets  # noqa: E402

SCHEMA = "scflow.paper_claims/1"
# name -> (lookup, pose, label, paper ADD(-S) 0.05d / 0.1d on YCB-V with PoseCNN init), paper's row order
VARIANTS = {
    "pfa": ("free", "pnp", "PFA (free lookup + RANSAC-PnP)", 0.335, 0.619),
    "free_regressor": ("free", "regressor", "free lookup + pose regressor", 0.340, 0.636),
    "shape_pnp": ("shape", "pnp", "shape lookup + RANSAC-PnP", 0.461, 0.676),
    "scflow": ("shape", "regressor", "SCFlow (shape lookup + pose regressor)", 0.504, 0.705),
}
CURVE_VARIANTS = ("pfa", "scflow")  # robustness, training curve (Figs. 7a, 8)
PAPER = {
    "ablation": {k: {"add_0.05d": v[3], "add_0.1d": v[4]} for k, v in VARIANTS.items()},
    "scflow_minus_pfa_min_points": 5.0,
    "robustness_drop_points": {"pfa": 11.9, "scflow": 6.2},
    "training_fraction_to_match_pfa": 0.2,
    "steps": 100_000,
}


# ------------------------------------------------------------------------------------------ set-up
def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--dataset", required=True, help="BOP dataset root (models/, TRAIN_SPLIT/, TEST_SPLIT/)")
    p.add_argument("--train-split", default="train", help="training split folder (train, train_pbr, train_real)")
    p.add_argument("--test-split", default="test", help="held-out split folder (default test)")
    p.add_argument("--config", default="cpu", help="scflow preset: paper, cpu or tiny (default cpu)")
    p.add_argument("--steps", type=int, required=True, help="training steps of every variant")
    p.add_argument("--batch-size", type=int, default=None, help="crops per step (default: the preset's)")
    p.add_argument("--seed", type=int, default=0, help="seed of training and of the initial-pose noise")
    p.add_argument("--out", required=True, help="output folder (re-run with the same arguments to resume)")
    p.add_argument("--variants", default="all", help=f"'all' or a comma list of {','.join(VARIANTS)}")
    p.add_argument(
        "--init",
        default=None,
        metavar="CSV",
        help="BOP19 CSV of initial poses (e.g. PoseCNN) "
        "instead of generated noise; robustness levels add scaled noise to these poses",
    )
    p.add_argument(
        "--eval-every", type=int, default=None, help="training-curve checkpoint every N steps (default steps/5)"
    )
    p.add_argument("--device", default="auto", help="auto, cpu or cuda (training and refinement)")
    p.add_argument(
        "--max-test-targets", type=int, default=None, help="evaluate at most N target instances (seeded subset)"
    )
    p.add_argument("--noise-scales", default="0.5,1,1.5,2", help="robustness levels as multiples of the paper's noise")
    p.add_argument("--iters", default="1,2,4,8,12", help="test iteration counts of the iterations study")
    p.add_argument("--free-iters", type=int, default=12, help="table iterations of free-lookup rows (PFA: 12)")
    p.add_argument("--shape-iters", type=int, default=8, help="table iterations of shape-lookup rows (SCFlow: 8)")
    p.add_argument("--visib-bins", default="0,0.2,0.4,0.6,0.8,1", help="visible-fraction bin edges (occlusion study)")
    p.add_argument("--crop-size", type=int, default=None, help="override the preset's crop size (all variants)")
    p.add_argument("--workers", type=int, default=0, help="DataLoader workers for training")
    p.add_argument(
        "--init-from",
        default=None,
        metavar="CHECKPOINT",
        help="start every variant from these weights (same architecture; the pose head is kept "
        "only where both have one), as the authors start from RAFT FlyingThings weights",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    argv = list(sys.argv[1:] if argv is None else argv)
    a = p.parse_args(argv)
    a.argv = argv
    a.variants = list(VARIANTS) if a.variants == "all" else [v.strip() for v in a.variants.split(",") if v.strip()]
    bad = [v for v in a.variants if v not in VARIANTS]
    if bad or not a.variants:
        raise InputError("--variants", f"unknown variant(s) {bad}; choose from {list(VARIANTS)} or 'all'")
    try:
        a.noise_scales = sorted({float(x) for x in a.noise_scales.split(",")})
        a.iters = sorted({int(x) for x in a.iters.split(",")})
        a.visib_bins = [float(x) for x in a.visib_bins.split(",")]
    except ValueError as e:
        raise InputError("--noise-scales/--iters/--visib-bins", f"expected comma-separated numbers ({e})") from None
    if a.steps < 1 or min(a.iters) < 1 or a.free_iters < 1 or a.shape_iters < 1 or min(a.noise_scales) < 0:
        raise InputError("--steps/--iters", "steps and iteration counts must be >= 1, noise scales >= 0")
    if sorted(a.visib_bins) != a.visib_bins or len(a.visib_bins) < 2:
        raise InputError("--visib-bins", "need at least two increasing edges")
    a.eval_every = a.eval_every or max(1, a.steps // 5)
    return a


def table_iters(args, name: str) -> int:
    return args.free_iters if VARIANTS[name][0] == "free" else args.shape_iters


def variant_overrides(args, name: str) -> dict:
    """ModelConfig overrides of a variant (train() applies them to the --config preset; resume re-derives
    the identical ModelConfig from the same arguments)."""
    lookup, pose = VARIANTS[name][:2]
    return {"lookup": lookup, "pose": pose, **({"crop_size": args.crop_size} if args.crop_size else {})}


class Stages:
    """Stage bookkeeping: a stage is done when its JSON exists; wall times go to `timings`."""

    def __init__(self, out: Path):
        self.out, self.timings = out, {}

    def path(self, *parts: str) -> Path:
        return self.out.joinpath(*parts)

    def done(self, path: Path):
        if path.is_file():
            return json.loads(path.read_text())
        return None

    def finish(self, path: Path, name: str, data: dict, t0: float) -> dict:
        data = {**data, "seconds": time.perf_counter() - t0}
        write_json_atomic(path, data)
        return data


# ------------------------------------------------------------------------------------------ initial poses
def make_inits(args, st: Stages, split) -> dict:
    """Write inits/<level>.csv (BOP19) and inits/targets.json; -> {"targets": [...], "csv": {level: path}}."""
    from scflow.bop.results import read_results_csv, write_results_csv
    from scflow.bop.scene import Target

    meta_path = st.path("inits", "inits.json")
    meta = st.done(meta_path)
    if meta is not None:
        meta["targets"] = [Target(*t) for t in meta["targets"]]
        return meta
    t0 = time.perf_counter()
    targets = select_targets(split, args.max_test_targets, args.seed)
    keys = {(t.scene_id, t.im_id, t.obj_id) for t in targets}
    if args.init:
        base = [e for e in read_results_csv(args.init) if (e.scene_id, e.im_id, e.obj_id) in keys]
        if not base:
            raise InputError(args.init, "no initial pose for any selected test target")
    else:
        base = gt_base(split, targets)
    csv = {}
    for s in args.noise_scales:
        if args.init and s == 0:
            continue
        ests = noisy(base, s, args.seed)
        csv[f"x{s:g}"] = str(st.path("inits", f"noise_x{s:g}.csv"))
        write_results_csv(csv[f"x{s:g}"], ests)
    if args.init:
        csv["main"] = str(st.path("inits", "given.csv"))
        write_results_csv(csv["main"], base)
    else:
        if 1.0 not in args.noise_scales:
            csv["x1"] = str(st.path("inits", "noise_x1.csv"))
            write_results_csv(csv["x1"], noisy(base, 1.0, args.seed))
        csv["main"] = csv["x1"]
    read_results_csv(csv["main"])  # the CSVs are the interface: fail here if one does not round-trip
    meta = {
        "targets": [dataclasses.astuple(t) for t in targets],
        "csv": csv,
        "n_instances": len(base),
        "source": args.init or "generated: paper noise around GT",
    }
    st.finish(meta_path, "inits", meta, t0)
    meta["targets"] = targets
    return meta


# ------------------------------------------------------------------------------------------ training
def train_variant(args, st: Stages, name: str) -> dict:
    from scflow.train import TrainOptions, train

    run_dir = st.path("runs", name)
    marker = run_dir / "train_done.json"
    done = st.done(marker)
    if done is not None:
        return done
    t0 = time.perf_counter()
    opts = TrainOptions(
        data=[args.dataset],
        out=str(run_dir),
        config=args.config,
        model_overrides=variant_overrides(args, name),
        steps=args.steps,
        batch_size=args.batch_size,
        resume=True,
        seed=args.seed,
        checkpoint_every=args.eval_every,
        snapshots=True,
        workers=args.workers,
        split=args.train_split,
        device=args.device,
        progress=not args.no_progress,
        init_from=args.init_from,
    )
    res = train(opts)
    return st.finish(
        marker,
        f"train/{name}",
        {"step": res.step, "last_loss": res.last_loss, "checkpoint": str(res.checkpoint), "train_seconds": res.seconds},
        t0,
    )


# ------------------------------------------------------------------------------------------ refine + eval
class Evaluator:
    """Refines an init CSV with a checkpoint and evaluates the poses after chosen iteration counts."""

    def __init__(self, args, split, targets, device):
        from scflow.render import create_renderer

        self.args, self.split, self.targets = args, split, targets
        self.device = device
        self.renderer = create_renderer("auto", device=str(device))
        # VSD renders models_eval/ meshes: a renderer of its own, so refinement keeps models/
        self.vsd_renderer = create_renderer("auto", device="cpu")

    def refine(self, ckpt: Path, csv: str, iters: int):
        from scflow.bop.results import read_results_csv
        from scflow.checkpoint import load_model_for_inference
        from scflow.refine import Refiner, refine_estimates

        model, cfg, meta = load_model_for_inference(ckpt, self.device)
        ref = Refiner(
            model,
            cfg,
            meta,
            self.split.dataset.models_dir,
            device=self.device,
            renderer=self.renderer,
            iters=iters,
            name=str(ckpt),
        )
        ests = read_results_csv(csv)
        out, summary = refine_estimates(
            ref,
            self.split,
            ests,
            progress=not self.args.no_progress,
            warn=lambda m: None,
            where=csv,
            keep_iterations=True,
        )
        return ests, out, summary

    def at_iteration(self, ests, summary, k: int) -> list:
        """Estimates with the pose after iteration k (1-based); passed-through rows keep their input pose."""
        res = []
        for r, e in enumerate(ests):
            T = summary["iter_poses"][r][k - 1]
            res.append(dataclasses.replace(e, R=T[:3, :3].copy(), t=T[:3, 3].copy()))
        return res

    def add_only(self, ests) -> dict:
        from scflow.eval.api import evaluate

        rep = evaluate(self.args.dataset, self.args.test_split, ests, vsd=False, targets=self.targets)
        o = rep["overall"]
        return {k: o[k] for k in ("add_0.05d", "add_0.1d", "add_0.2d", "auc_add", "n_targets")}


def occlusion_bins(rows, split, edges) -> list[dict]:
    """ADD(-S)-0.1d accuracy (matched fraction) of the evaluated targets per visib_fract bin."""
    vis = {}
    for r in rows:
        key = (r.scene_id, r.im_id)
        if key not in vis:
            vis[key] = [float(x.get("visib_fract", float("nan"))) for x in split.gt_info(*key)]
    out = []
    for i, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
        last = i == len(edges) - 2
        sel = [
            r
            for r in rows
            if lo <= vis[(r.scene_id, r.im_id)][r.gt_id] < hi or (last and vis[(r.scene_id, r.im_id)][r.gt_id] == hi)
        ]
        out.append(
            {"lo": lo, "hi": hi, "n": len(sel), "add_0.1d": (sum(r.matched for r in sel) / len(sel)) if sel else None}
        )
    return out


def eval_main(args, st: Stages, ev: Evaluator, name: str, inits: dict, train: dict) -> dict:
    """Main init: accuracy after every --iters count, full BOP eval (AR, ERRORS.csv) at the table count."""
    from scflow.bop.results import write_results_csv
    from scflow.eval.api import evaluate_detailed
    from scflow.eval.report import write_errors_csv, write_report_json

    path = st.path("evals", name, "main.json")
    done = st.done(path)
    if done is not None:
        return done
    t0 = time.perf_counter()
    k_table = table_iters(args, name)
    ests, _, summary = ev.refine(Path(train["checkpoint"]), inits["csv"]["main"], max(args.iters + [k_table]))
    iterations = {str(k): ev.add_only(ev.at_iteration(ests, summary, k)) for k in args.iters}
    final = ev.at_iteration(ests, summary, k_table)
    write_results_csv(st.path("evals", name, f"refined_it{k_table}.csv"), final)
    res = evaluate_detailed(
        args.dataset, args.test_split, final, vsd="auto", targets=ev.targets, renderer=ev.vsd_renderer
    )
    write_report_json(st.path("evals", name, "REPORT.json"), res.report)
    write_errors_csv(st.path("evals", name, "ERRORS.csv"), res.rows)
    o = res.report["overall"]
    table = {
        k: o.get(k)
        for k in (
            "add_0.05d",
            "add_0.1d",
            "add_0.2d",
            "auc_add",
            "ar",
            "ar_vsd",
            "ar_mssd",
            "ar_mspd",
            "acc_5deg_5cm",
            "re_median_deg",
            "te_median_mm",
            "n_targets",
        )
    }
    data = {
        "table_iters": k_table,
        "table": table,
        "iterations": iterations,
        "occlusion": occlusion_bins(res.rows, ev.split, args.visib_bins),
        "refine": {k: summary[k] for k in ("instances", "refined", "passed_through", "ms_per_object")},
    }
    return st.finish(path, f"eval/{name}/main", data, t0)


def eval_at(args, st: Stages, ev: Evaluator, name: str, tag: str, ckpt: Path, csv: str) -> dict:
    """ADD(-S) accuracy at the variant's table iteration count for one (checkpoint, init) pair."""
    path = st.path("evals", name, f"{tag}.json")
    done = st.done(path)
    if done is not None:
        return done
    t0 = time.perf_counter()
    k = table_iters(args, name)
    ests, _, summary = ev.refine(ckpt, csv, k)
    return st.finish(path, f"eval/{name}/{tag}", ev.add_only(ev.at_iteration(ests, summary, k)), t0)


def eval_initial(st: Stages, ev: Evaluator, inits: dict) -> dict:
    """ADD(-S) accuracy of the unrefined initial poses of every level: the floor every variant must beat."""
    from scflow.bop.results import read_results_csv

    path = st.path("evals", "initial.json")
    done = st.done(path)
    if done is not None:
        return done
    t0 = time.perf_counter()
    levels = {lv[1:]: csv for lv, csv in inits["csv"].items() if lv != "main"}
    data = {
        "main": ev.add_only(read_results_csv(inits["csv"]["main"])),
        "levels": {lv: ev.add_only(read_results_csv(csv)) for lv, csv in levels.items()},
    }
    return st.finish(path, "eval/initial", data, t0)


def snapshot_steps(run_dir: Path, every: int, final: int) -> list[int]:
    steps = sorted(int(p.stem.split("_")[1]) for p in run_dir.glob("step_*.json"))
    return [s for s in steps if s % every == 0 or s == final]


# ------------------------------------------------------------------------------------------ main
def settings(args) -> dict:
    return {
        k: getattr(args, k)
        for k in (
            "dataset",
            "train_split",
            "test_split",
            "config",
            "steps",
            "batch_size",
            "seed",
            "init",
            "eval_every",
            "max_test_targets",
            "noise_scales",
            "iters",
            "free_iters",
            "shape_iters",
            "visib_bins",
            "crop_size",
            "init_from",
        )
    }


def check_settings(st: Stages, args) -> None:
    """Refuse to resume a folder made with other settings (the stage outputs would mix two experiments)."""
    path = st.path("settings.json")
    now = json.loads(json.dumps(settings(args)))
    old = st.done(path)
    if old is None:
        write_json_atomic(path, now)
        return
    diff = sorted(k for k in now if old.get(k) != now[k])
    if diff:
        raise InputError(
            str(path),
            f"this folder was made with other settings ({', '.join(diff)}); "
            "re-run with the same ones or choose a new --out",
        )


def collect(args, st: Stages, wall: dict, complete: bool) -> dict:
    """results.json from the stage files on disk (so it is the same whether or not stages were skipped)."""
    from scflow.config import get_preset

    mcfg, tcfg = get_preset(args.config)
    variants = {}
    for name in args.variants:
        lookup, pose, label = VARIANTS[name][:3]
        v = {"lookup": lookup, "pose": pose, "label": label, "table_iters": table_iters(args, name)}
        tr = st.done(st.path("runs", name, "train_done.json"))
        if tr is not None:
            v["train"] = tr
            wall[f"train/{name}"] = tr["seconds"]
        main = st.done(st.path("evals", name, "main.json"))
        if main is not None:
            wall[f"eval/{name}/main"] = main.pop("seconds")
            v.update(main)
        if name in CURVE_VARIANTS:
            rob, curve = {}, []
            for p in sorted(st.path("evals", name).glob("noise_x*.json")):
                d = json.loads(p.read_text())
                wall[f"eval/{name}/{p.stem}"] = d.pop("seconds")
                rob[p.stem[len("noise_x") :]] = d
            if main is not None and not args.init and "1" not in rob and 1.0 in args.noise_scales:
                rob["1"] = {k: main["table"][k] for k in ("add_0.05d", "add_0.1d", "add_0.2d", "auc_add", "n_targets")}
            for p in sorted(st.path("evals", name).glob("step_*.json")):
                d = json.loads(p.read_text())
                wall[f"eval/{name}/{p.stem}"] = d.pop("seconds")
                curve.append({"step": int(p.stem.split("_")[1]), **d})
            v["robustness"] = dict(sorted(rob.items(), key=lambda kv: float(kv[0])))
            v["training_curve"] = curve
        variants[name] = v
    inits = st.done(st.path("inits", "inits.json")) or {}
    if "seconds" in inits:
        wall["inits"] = inits["seconds"]
    initial = st.done(st.path("evals", "initial.json")) or {}
    if "seconds" in initial:
        wall["eval/initial"] = initial.pop("seconds")
    return {
        "schema": SCHEMA,
        "status": "complete" if complete else "partial",
        "command": " ".join(shlex.quote(a) for a in ["python", "benchmarks/paper_claims/run.py", *args.argv]),
        "git_commit": git_commit(),
        "hardware": hardware(),
        "torch": torch.__version__,
        "settings": {
            **settings(args),
            "variants": args.variants,
            "device": args.device,
            "crop_size": args.crop_size or mcfg.crop_size,
            "train_iters": mcfg.iters,
            "batch_size": args.batch_size or tcfg.batch_size,
            "noise": PAPER_NOISE,
            "n_test_instances": inits.get("n_instances"),
            "init_source": inits.get("source"),
        },
        "paper": PAPER,
        "variants": variants,
        "initial": initial,
        "timings": wall,
        "total_seconds": sum(wall.values()),
    }


def run(args) -> dict:
    from scflow.bop.dataset import BopDataset
    from scflow.runtime import resolve_device

    report_mod = _load_report()
    t_start = time.perf_counter()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    st = Stages(out)
    check_settings(st, args)
    ds = BopDataset(args.dataset)
    split = ds.split(args.test_split)
    device = resolve_device(args.device)
    inits = make_inits(args, st, split)
    ev = Evaluator(args, split, inits["targets"], device)
    eval_initial(st, ev, inits)
    for name in args.variants:
        tr = train_variant(args, st, name)
        eval_main(args, st, ev, name, inits, tr)
        if name not in CURVE_VARIANTS:
            continue
        for level, csv in inits["csv"].items():
            if level != "main" and not (level == "x1" and not args.init):
                eval_at(args, st, ev, name, f"noise_{level}", Path(tr["checkpoint"]), csv)
        run_dir = st.path("runs", name)
        for s in snapshot_steps(run_dir, args.eval_every, args.steps):
            eval_at(args, st, ev, name, f"step_{s:07d}", run_dir / f"step_{s:07d}", inits["csv"]["main"])
        results = collect(args, st, {}, complete=False)
        write_json_atomic(out / "results.json", results)  # partial results after every variant
    results = collect(args, st, {}, complete=True)
    results["invocation_seconds"] = time.perf_counter() - t_start  # this run only; skipped stages cost ~0
    write_json_atomic(out / "results.json", results)
    report_mod.write_report(out / "results.json")
    return results


def _load_report():
    """report.py by path (a plain `import report` could pick up another module of that name)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("paper_claims_report", HERE / "report.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main(argv=None) -> int:
    try:
        args = parse_args(argv)
        res = run(args)
    except ScflowError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {Path(args.out) / 'results.json'} and report.md ({res['total_seconds']:.0f} s of stages)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python
"""Load and soak: (a) peak memory of one `scflow refine` call on 5,000 instances under a memory budget,
(b) resident memory over 10,000 single-instance `Refiner.refine` calls (no growth after warm-up).

(a) The demo test split (20 images, 3-5 demo objects each) is repeated (hard links) into one split with
as many images as needed for `--instances` rows of perturbed GT poses; `python -m scflow refine` runs on
it in a subprocess with `--memory-mb`, and the child's peak RSS (wait4 ru_maxrss) is reported, next to
the same command on a tenth of the rows: a bounded pipeline has the same peak for both. The network is
the `cpu` preset with random weights (memory does not depend on the weights' values).
(b) One Refiner (`--soak-preset`, iters 1), one instance per call, cycling through the demo images and
poses; RSS (/proc/self/statm) is sampled every `--every` calls after `--warmup` calls; reported: the
growth from the first to the last sample, the least-squares slope in MB per 1000 calls, and
pass = growth < `--max-growth-mb` (5 MB).

Writes benchmarks/results/soak.json and soak.md (with --quick: soak_quick.*, a smoke run).

    python benchmarks/soak.py                      # 5,000 instances + 10,000 calls
    (2 shared cores: about 70 ms per instance in (a) and 60 ms per call in (b) at 1 thread, so ~6 + ~10 min;
    --soak-preset tiny makes (b) several times faster)
    python benchmarks/soak.py --quick              # 200 instances + 500 calls, to check that it works
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"


def rss_mb() -> float:
    """Current resident set size of this process, MB (not the peak)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def hardware() -> dict:
    from scflow.hardware import describe

    hw = describe()
    hw["cores"] = hw.pop("cpu_count")
    hw["load_avg_1min_at_start"] = (hw.pop("load_average") or [float("nan")])[0]
    return hw


# ------------------------------------------------------------------------------------------ set-up
def random_checkpoint(stem: Path, preset: str, obj_ids: list[int], diameters: list[float]) -> Path:
    import torch

    from scflow.checkpoint import save_checkpoint
    from scflow.config import get_preset
    from scflow.model.scflow import SCFlow

    torch.manual_seed(0)
    cfg, _ = get_preset(preset, object_ids=tuple(obj_ids))
    meta = {"object_ids": obj_ids, "diameters": diameters, "symmetric": [False] * len(obj_ids)}
    return save_checkpoint(stem, SCFlow(cfg), cfg, meta)


def repeated_split(root: Path, n_instances: int, seed: int = 0):
    """Dataset at root/big with split 'test' holding >= n_instances rows of the demo split, repeated.
    -> (dataset root, init rows list, base split)."""
    from scflow.assets import demo_dataset_dir, demo_models_dir
    from scflow.bop.dataset import BopDataset
    from scflow.bop.scene import save_scene_camera
    from scflow.protocols import perturbed_initial_poses

    base_root = Path(demo_dataset_dir())
    base = BopDataset(base_root)
    split = base.split("test")
    base_rows = perturbed_initial_poses(split, "paper", seed, base.models_info)
    by_image: dict[tuple[int, int], list] = {}
    for e in base_rows:
        by_image.setdefault((e.scene_id, e.im_id), []).append(e)
    keys = sorted(by_image)
    big = root / "big"
    (big / "models").parent.mkdir(parents=True, exist_ok=True)
    if not (big / "models").exists():
        os.symlink(demo_models_dir(), big / "models")
    sdir = big / "test" / "000001"
    (sdir / "rgb").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    rows, cams, m = [], {}, 0
    while len(rows) < n_instances:
        s, im = keys[m % len(keys)]
        K, depth_scale = split.camera(s, im)
        cams[m] = {"cam_K": np.asarray(K, np.float64), "depth_scale": float(depth_scale)}
        src = Path(split.path) / f"{s:06d}" / "rgb" / f"{im:06d}.png"
        dst = sdir / "rgb" / f"{m:06d}.png"
        if not dst.exists():
            try:
                os.link(src, dst)
            except OSError:
                os.symlink(src, dst)
        for e in by_image[(s, im)][: n_instances - len(rows)]:
            t = np.asarray(e.t, np.float64) + rng.normal(0.0, 3.0, 3)  # each copy its own pose
            rows.append(type(e)(1, m, e.obj_id, e.score, np.asarray(e.R), t, -1.0))
        m += 1
    save_scene_camera(sdir / "scene_camera.json", cams)
    return big, rows, split


def refine_peak(ds: Path, init_csv: Path, ckpt: Path, out: Path, args) -> dict:
    """Run `python -m scflow refine` in a child; -> wall time, exit code, the child's peak RSS (MB)."""
    cmd = [
        sys.executable,
        "-m",
        "scflow",
        "refine",
        str(ds),
        "--init",
        str(init_csv),
        "--out",
        str(out),
        "--checkpoint",
        str(ckpt),
        "--device",
        "cpu",
        "--iters",
        str(args.iters),
        "--no-progress",
        "--batch-size",
        str(args.batch_size),
        "--memory-mb",
        str(args.memory_mb),
    ]
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    err = p.stderr.read().decode(errors="replace")
    _, status, ru = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    rc = os.waitstatus_to_exitcode(status)
    if rc != 0:
        raise SystemExit(f"refine failed (rc {rc}): {err[-2000:]}")
    return {"wall_s": round(wall, 2), "peak_rss_mb": round(ru.ru_maxrss / 1024.0, 1), "summary": err.strip()[-400:]}


def load_test(tmp: Path, args) -> dict:
    from scflow.bop.results import write_results_csv
    from scflow.bop.models import load_models_info
    from scflow.assets import demo_models_dir
    from scflow.config import get_preset
    from scflow.refine import chunk_size

    info = load_models_info(demo_models_dir() / "models_info.json")
    ids = sorted(info)
    ckpt = random_checkpoint(tmp / "ckpt" / "cpu_random", "cpu", ids, [float(info[o].diameter) for o in ids])
    ds, rows, _ = repeated_split(tmp, args.instances)
    small = rows[: max(1, args.instances // 10)]
    write_results_csv(tmp / "init_full.csv", rows)
    write_results_csv(tmp / "init_small.csv", small)
    small_run = refine_peak(ds, tmp / "init_small.csv", ckpt, tmp / "out_small.csv", args)
    full_run = refine_peak(ds, tmp / "init_full.csv", ckpt, tmp / "out_full.csv", args)
    n_out = sum(1 for _ in open(tmp / "out_full.csv")) - 1
    grow = full_run["peak_rss_mb"] - small_run["peak_rss_mb"]
    return {
        "instances": len(rows),
        "images": len({e.im_id for e in rows}),
        "rows_written": n_out,
        "small_instances": len(small),
        "preset": "cpu (random weights)",
        "iters": args.iters,
        "batch_size": args.batch_size,
        "memory_mb": args.memory_mb,
        "instances_per_network_call": chunk_size(args.batch_size, get_preset("cpu")[0].crop_size, args.memory_mb),
        "full": full_run,
        "small": small_run,
        "peak_growth_mb": round(grow, 1),
        "ms_per_instance": round(1000 * full_run["wall_s"] / len(rows), 1),
        "bounded": bool(grow < args.max_peak_growth_mb and n_out == len(rows)),
    }


def soak_test(tmp: Path, args) -> dict:
    import torch

    from scflow.assets import demo_dataset_dir, demo_models_dir
    from scflow.bop.dataset import BopDataset
    from scflow.bop.models import load_models_info
    from scflow.protocols import perturbed_initial_poses
    from scflow.refine import Refiner

    info = load_models_info(demo_models_dir() / "models_info.json")
    ids = sorted(info)
    ckpt = random_checkpoint(
        tmp / "ckpt" / f"{args.soak_preset}_soak", args.soak_preset, ids, [float(info[o].diameter) for o in ids]
    )
    split = BopDataset(demo_dataset_dir()).split("test")
    rows = perturbed_initial_poses(split, "paper", 0)
    imgs = {(s, im): split.rgb(s, im) for s in split.scene_ids for im in split.image_ids(s)}
    cams = {k: np.asarray(split.camera(*k)[0], np.float64) for k in imgs}
    refiner = Refiner.from_checkpoint(ckpt, meshes=demo_models_dir(), device="cpu", iters=1, batch_size=1)
    refiner.prepare(ids)
    samples, t0 = [], time.perf_counter()
    for c in range(1, args.calls + 1):
        e = rows[c % len(rows)]
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = np.asarray(e.R).reshape(3, 3), np.asarray(e.t).reshape(3)
        res = refiner.refine(imgs[(e.scene_id, e.im_id)], cams[(e.scene_id, e.im_id)], [e.obj_id], T[None])
        assert torch.isfinite(res.poses).all()
        if c >= args.warmup and (c - args.warmup) % args.every == 0:
            samples.append((c, rss_mb()))
    wall = time.perf_counter() - t0
    calls = np.array([s[0] for s in samples], np.float64)
    rss = np.array([s[1] for s in samples])
    slope = float(np.polyfit(calls, rss, 1)[0] * 1000) if len(samples) > 1 else 0.0
    growth = float(rss[-1] - rss[0]) if len(samples) else 0.0
    return {
        "calls": args.calls,
        "warmup": args.warmup,
        "every": args.every,
        "preset": f"{args.soak_preset} (random weights), iters 1, batch 1, one instance per call",
        "wall_s": round(wall, 1),
        "ms_per_call": round(1000 * wall / args.calls, 2),
        "rss_mb": [[int(c), round(r, 2)] for c, r in samples],
        "growth_mb": round(growth, 2),
        "slope_mb_per_1000_calls": round(slope, 3),
        "max_growth_mb": args.max_growth_mb,
        "pass": bool(growth < args.max_growth_mb),
    }


def write_md(path: Path, res: dict, cmd: str) -> None:
    """Markdown of whichever parts ran ((a) load, (b) soak)."""
    a, b, hw = res.get("load"), res.get("soak"), res["hardware"]
    lines = [f"# soak{' (quick smoke run, not the full benchmark)' if res['quick'] else ''}", "", f"`{cmd}`", ""]
    if a is not None:
        lines += [
            "## (a) one refine call on many instances, under a memory budget",
            "",
            f"`scflow refine` subprocess, {a['preset']}, iters {a['iters']}, batch size {a['batch_size']}, "
            f"--memory-mb {a['memory_mb']} ({a['instances_per_network_call']} instances per network call); "
            f"demo split repeated to {a['images']} images.",
            "",
            "| run | instances | wall s | peak RSS MB |",
            "|---|---|---|---|",
            f"| small | {a['small_instances']} | {a['small']['wall_s']} | {a['small']['peak_rss_mb']} |",
            f"| full | {a['instances']} | {a['full']['wall_s']} | {a['full']['peak_rss_mb']} |",
            "",
            f"Peak growth from {a['small_instances']} to {a['instances']} instances: {a['peak_growth_mb']} MB "
            f"(bounded: {a['bounded']}); {a['ms_per_instance']} ms/instance; {a['rows_written']} rows written.",
            "",
        ]
    if b is not None:
        lines += [
            "## (b) many single-instance refine calls",
            "",
            f"{b['calls']} calls of `Refiner.refine`, {b['preset']}; RSS every {b['every']} calls after "
            f"{b['warmup']} warm-up calls; {b['ms_per_call']} ms/call.",
            "",
            f"RSS growth after warm-up: **{b['growth_mb']} MB** (slope {b['slope_mb_per_1000_calls']} MB per "
            f"1000 calls); pass (growth < {b['max_growth_mb']} MB): **{b['pass']}**.",
            "",
            "| calls | RSS MB |",
            "|---|---|",
            *[f"| {c} | {r} |" for c, r in b["rss_mb"]],
            "",
        ]
    lines += [
        f"Hardware: {hw['cpu']}, {hw['cores']} cores, torch {hw['torch']} ({hw['torch_threads']} threads); "
        f"load average (1 min) {hw['load_avg_1min_at_start']:.2f} at start.",
        "",
    ]
    from scflow.io_utils import write_text_atomic

    write_text_atomic(path, "\n".join(lines))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="200 instances and 500 calls (smoke run)")
    ap.add_argument("--instances", type=int, default=5000)
    ap.add_argument("--iters", type=int, default=1, help="refine iterations in (a) (default 1)")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--memory-mb", type=float, default=256.0, help="refine --memory-mb in (a) (default 256)")
    ap.add_argument("--max-peak-growth-mb", type=float, default=50.0)
    ap.add_argument("--calls", type=int, default=10_000)
    ap.add_argument("--warmup", type=int, default=1000)
    ap.add_argument("--every", type=int, default=500)
    ap.add_argument("--soak-preset", default="cpu", choices=["cpu", "tiny"])
    ap.add_argument("--max-growth-mb", type=float, default=5.0)
    ap.add_argument("--skip-load", action="store_true")
    ap.add_argument("--skip-soak", action="store_true")
    args = ap.parse_args(argv)
    if args.quick:
        args.instances, args.calls, args.warmup, args.every = 200, 500, 100, 50
    res = {"quick": args.quick, "hardware": hardware()}
    with tempfile.TemporaryDirectory(prefix="scflow_soak_") as tmp:
        tmp = Path(tmp)
        if not args.skip_load:
            res["load"] = load_test(tmp, args)
            print(json.dumps(res["load"], indent=1), flush=True)
        if not args.skip_soak:
            res["soak"] = soak_test(tmp, args)
            print(json.dumps({k: v for k, v in res["soak"].items() if k != "rss_mb"}, indent=1), flush=True)
    from scflow.hardware import load_average
    from scflow.io_utils import write_json_atomic

    res["load_avg_1min_at_end"] = (load_average() or [float("nan")])[0]
    name = (
        "soak_quick"
        if args.quick
        else ("soak" if not (args.skip_load or args.skip_soak) else "soak_calls" if args.skip_load else "soak_load")
    )

    cmd = "python benchmarks/soak.py " + " ".join(argv if argv is not None else sys.argv[1:])
    write_json_atomic(RESULTS / f"{name}.json", res)
    write_md(RESULTS / f"{name}.md", res, cmd.strip())
    ok = res.get("load", {}).get("bounded", True) and res.get("soak", {}).get("pass", True)
    print(f"{'PASS' if ok else 'FAIL'}: wrote {RESULTS / name}.json")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())

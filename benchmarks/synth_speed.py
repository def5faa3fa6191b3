#!/usr/bin/env python
"""Benchmark `scflow synth`: images/s at 640x480 with 3 objects per image (target >= 20 on a 2-core CPU).

Measures the whole pipeline (sampling, one batched GL render, compositing, augmentation, PNG writing,
JSON flushes) on the shipped demo objects, and the in-memory part alone (no disk) to show where time goes.
Writes benchmarks/results/synth_speed.json and .md, with the hardware and the load average (the
numbers are only comparable on an otherwise idle machine).

    python benchmarks/synth_speed.py [--images 200] [--width 640 --height 480] [--objects 3]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from scflow.hardware import describe, load_average

RESULTS = Path(__file__).resolve().parent / "results"


def hardware() -> dict:
    hw = describe()
    hw["cores"] = hw.pop("cpu_count")
    hw["load_avg_1min_at_start"] = (hw.pop("load_average") or [float("nan")])[0]
    return hw


def in_memory_rate(n: int, width: int, height: int, k: int) -> dict:
    """images/s of render_image alone (no PNG encoding, no disk), and the share of the render call."""
    from scflow import synth_scene
    from scflow.assets import demo_models_dir
    from scflow.bop.models import load_models
    from scflow.render.base import create_renderer

    meshes = load_models(demo_models_dir())
    r = create_renderer("gl")
    for o, m in meshes.items():
        r.add_mesh(o, m)
    radii = {o: float(np.linalg.norm(m.vertices.astype(np.float64), axis=1).max()) for o, m in meshes.items()}
    K = synth_scene.default_K(width, height)
    df = synth_scene.distance_factor(K, height, width)
    noise = synth_scene.noise_bank(0, height, width)
    spent = {"render": 0.0}
    real = r.render

    def timed(*a, **kw):
        t = time.perf_counter()
        out = real(*a, **kw)
        spent["render"] += time.perf_counter() - t
        return out

    r.render = timed
    synth_scene.render_image(r, np.random.default_rng(0), radii, K, width, height, (k, k), None, df, noise)  # warm-up
    spent["render"] = 0.0
    t0 = time.perf_counter()
    for i in range(n):
        synth_scene.render_image(r, np.random.default_rng([1, i]), radii, K, width, height, (k, k), None, df, noise)
    dt = time.perf_counter() - t0
    return {"images_per_s": n / dt, "ms_per_image": 1000 * dt / n, "render_call_ms": 1000 * spent["render"] / n}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=200)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--objects", type=int, default=3)
    ap.add_argument("--out", default=str(RESULTS))
    args = ap.parse_args(argv)
    from scflow.assets import demo_models_dir
    from scflow.synth import synthesize

    hw = hardware()
    tmp = Path(tempfile.mkdtemp(prefix="scflow_synth_bench_"))
    try:
        k = args.objects
        synthesize(demo_models_dir(), tmp / "warm", "train", 2, 0, (k, k), args.width, args.height, progress=False)
        cpu0 = time.process_time()  # all threads of this process (GL rasteriser, PNG writers) together
        s = synthesize(
            demo_models_dir(), tmp / "ds", "train", args.images, 0, (k, k), args.width, args.height, progress=False
        )
        cpu_ms = 1000 * (time.process_time() - cpu0) / max(args.images, 1)
        size_mb = sum(p.stat().st_size for p in (tmp / "ds").rglob("*") if p.is_file()) / 1e6
        mem = in_memory_rate(min(args.images, 100), args.width, args.height, k)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    res = {
        "benchmark": "synth_speed",
        "width": args.width,
        "height": args.height,
        "objects_per_image": k,
        "images": args.images,
        "images_per_s": round(s.images_per_s, 2),
        "seconds": round(s.seconds, 2),
        "disk_mb_per_image": round(size_mb / args.images, 3),
        "in_memory_images_per_s": round(mem["images_per_s"], 2),
        "in_memory_ms_per_image": round(mem["ms_per_image"], 1),
        "render_call_ms_per_image": round(mem["render_call_ms"], 1),
        "target_images_per_s": 20,
        "cpu_ms_per_image": round(cpu_ms, 1),
        "idle_bound_images_per_s": round(1000 * (os.cpu_count() or 1) / cpu_ms, 1),
        "hardware": hw,
        "load_avg_1min_at_end": (load_average() or [float("nan")])[0],
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "synth_speed.json").write_text(json.dumps(res, indent=2) + "\n")
    md = [
        "# synth speed",
        "",
        f"`python benchmarks/synth_speed.py --images {args.images}`: demo objects, {args.width}x{args.height}, "
        f"{k} objects per image, GL renderer (EGL), PNG output.",
        "",
        "| measure | value |",
        "|---|---|",
        f"| images/s, full pipeline to disk | {res['images_per_s']} (target 20) |",
        f"| images/s, in memory (no PNG/disk) | {res['in_memory_images_per_s']} |",
        f"| ms per image in the batched render call | {res['render_call_ms_per_image']} |",
        f"| CPU time per image (all threads) | {res['cpu_ms_per_image']} ms |",
        f"| bound on an idle machine ({hw['cores']} cores / CPU time) | {res['idle_bound_images_per_s']} images/s |",
        f"| disk per image | {res['disk_mb_per_image']} MB |",
        "",
        f"Hardware: {hw['cpu']}, {hw['cores']} cores; Python {hw['python']}, torch {hw['torch']}, "
        f"OpenCV {hw['opencv']}. Load average (1 min) {hw['load_avg_1min_at_start']:.2f} at start, "
        f"{res['load_avg_1min_at_end']:.2f} at end (other processes share the CPU when it exceeds ~0.5).",
        "",
    ]
    (out / "synth_speed.md").write_text("\n".join(md))
    print(json.dumps({k2: v for k2, v in res.items() if k2 != "hardware"}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

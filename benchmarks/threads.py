"""Refinement speed per torch thread count on an idle and on a loaded CPU, in one run (issue 17 item 7).

The CLI's `--threads auto` takes the cores other work leaves free (scflow/runtime.py). This script measures
why: the shipped demo refiner on a fixed batch of the demo split's instances, ms/object (median of several
calls after warm-up) for 1 thread, every core, and auto, first with the machine as it is (run it on an idle
machine), then beside LOAD busy processes (each a one-thread float32 matmul loop, like another job).

    python benchmarks/threads.py --out benchmarks/results --load 1
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import statistics
import time


def _busy(stop) -> None:
    import numpy as np

    os.environ["OMP_NUM_THREADS"] = "1"
    a = np.random.default_rng(0).random((256, 256), dtype=np.float32)
    while not stop.is_set():
        a = (a @ a) / 256.0


def measure(refiner, batch, threads: int, repeats: int) -> float:
    import torch

    torch.set_num_threads(threads)
    imgs, K, ids, T0 = batch
    for _ in range(2):
        refiner.refine(imgs, K, ids, T0)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        refiner.refine(imgs, K, ids, T0)
        times.append(time.perf_counter() - t0)
    return 1000.0 * statistics.median(times) / len(ids)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="benchmarks/results")
    ap.add_argument("--load", type=int, default=1, help="busy one-thread processes in the loaded phase")
    ap.add_argument("--instances", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--checkpoint", default="demo")
    args = ap.parse_args(argv)

    import numpy as np
    import torch

    from scflow.assets import demo_dataset_dir
    from scflow.bop.dataset import BopDataset
    from scflow.hardware import describe
    from scflow.io_utils import write_json_atomic, write_text_atomic
    from scflow.refine import Refiner
    from scflow.runtime import auto_threads, busy_cores

    ds = BopDataset(demo_dataset_dir())
    sp = ds.split("test")
    scene = sp.scene_ids[0]
    im = sp.image_ids(scene)[0]
    K, _ = sp.camera(scene, im)
    gts = sp.gt(scene, im)
    ids = [int(g.obj_id) for g in gts]
    T = np.stack(
        [np.block([[np.asarray(g.R), np.asarray(g.t).reshape(3, 1)], [np.zeros((1, 3)), np.ones((1, 1))]]) for g in gts]
    )
    reps = -(-args.instances // len(ids))
    ids, T = (ids * reps)[: args.instances], np.concatenate([T] * reps)[: args.instances]
    T = T.copy()
    T[:, :3, 3] += np.random.default_rng(0).normal(0, [5, 5, 20], (len(ids), 3))  # a detector's error
    refiner = Refiner.from_checkpoint(args.checkpoint, meshes=ds.models_dir, device="cpu")
    batch = (sp.rgb(scene, im), K, ids, T)
    cores = os.cpu_count() or 1
    rows = []
    for phase in ("idle", "loaded"):
        stop, procs = mp.Event(), []
        if phase == "loaded":
            procs = [mp.Process(target=_busy, args=(stop,), daemon=True) for _ in range(args.load)]
            for p in procs:
                p.start()
            time.sleep(2.0)
        busy = busy_cores()
        auto = auto_threads()
        for label, n in (("1 thread", 1), (f"{cores} threads (torch default)", cores), (f"auto ({auto})", auto)):
            ms = measure(refiner, batch, n, args.repeats)
            rows.append({"phase": phase, "busy_cores_seen": busy, "threads": n, "label": label, "ms_per_object": ms})
            print(f"{phase:6s} {label:28s} {ms:8.1f} ms/object", flush=True)
        stop.set()
        for p in procs:
            p.join(5)
    torch.set_num_threads(cores)
    hw = describe()
    write_json_atomic(os.path.join(args.out, "threads.json"), {"hardware": hw, "args": vars(args), "rows": rows})
    lines = [
        f"# Refinement speed per thread count, idle and loaded ({hw['cpu']}, {cores} cores, CPU only)",
        "",
        f"Demo refiner, {args.instances} instances of one demo image per call, median of {args.repeats} calls "
        f"after 2 warm-up calls, one process; `loaded` = {args.load} other busy one-thread process(es). "
        "`python benchmarks/threads.py`.",
        "",
        "| machine | busy cores seen | threads | ms/object |",
        "|---|---|---|---|",
    ]
    lines += [f"| {r['phase']} | {r['busy_cores_seen']:.1f} | {r['label']} | {r['ms_per_object']:.1f} |" for r in rows]
    write_text_atomic(os.path.join(args.out, "threads.md"), "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

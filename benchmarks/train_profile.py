"""Profile of one training step per preset: data (sample + crop + augment), render, forward, backward,
optimiser, and the crops/s of whole steps under the training-speed options, all in one process.

Each stage is timed on its own (median of several steps after warm-up, wall and CPU time); "step" runs the
same stages back to back like `scflow train` does with --workers 0. The options compared (same process,
same data, same seeds):
  base        - the loop as `scflow train` runs it (preset's iterations, 2 torch threads)
  threads=1   - one torch thread (what a second process, e.g. a DataLoader worker, leaves for the math)
  iters=k     - fewer recurrent iterations in training than at test (the loss is taken on every iteration)
  compile     - torch.compile of the recurrent update block (the part that repeats)
  cache       - decoded images kept in memory (`scflow train --cache-mb`), timed warm: every image the
                timed steps draw was decoded once before, as in a run past its first pass over the data
The data stage's cost is what a DataLoader worker takes off the critical path: `overlap` estimates the
step time with one worker as max(data, the rest).

    python benchmarks/train_profile.py --data /work/data/demo_synth --presets tiny,cpu --out benchmarks/results
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time
from contextlib import nullcontext
from pathlib import Path

import torch


def timed(fn, n: int, warmup: int = 2) -> dict:
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(n):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
    return {"wall_s": statistics.median(wall), "cpu_s": statistics.median(cpu), "runs": n}


def build(data: str, preset: str, batch: int, iters: int | None, seed: int = 0, cache_mb: float = 0.0):
    from scflow.data import CropDataset, build_index, build_objects, open_sources, renderer_for
    from scflow.config import get_preset
    from scflow.model.scflow import SCFlow

    over = {} if iters is None else {"iters": iters}
    mcfg, tc = get_preset(preset, **over)
    tc = dataclasses.replace(tc, batch_size=batch)
    dss, srcs = open_sources([data], "train")
    objects, meshes = build_objects(dss, None, tc.n_points)
    mcfg = dataclasses.replace(mcfg, object_ids=tuple(objects.obj_ids))
    index = build_index(srcs, objects.obj_ids)
    ds = CropDataset(srcs, index, objects, mcfg.crop_size, tc, seed, augment=True, cache_mb=cache_mb)
    torch.manual_seed(seed)
    model = SCFlow(mcfg)
    opt = torch.optim.AdamW(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    renderer = renderer_for(objects, meshes, "gl")
    return ds, objects, renderer, model, opt, mcfg, tc


def profile(
    data: str,
    preset: str,
    batch: int,
    n: int,
    iters: int | None = None,
    threads: int = 2,
    compile_update: bool = False,
    cache: bool = False,
) -> dict:
    from torch.utils.data import default_collate

    from scflow.data import render_references
    from scflow.train import compute_loss, forward_batch

    torch.set_num_threads(threads)
    ds, objects, renderer, model, opt, mcfg, tc = build(data, preset, batch, iters, cache_mb=8192 if cache else 0)
    if compile_update:
        model.update = torch.compile(model.update, dynamic=False)
    model.train()
    k = [0]

    def data_stage():
        items = [ds[k[0] * batch + j] for j in range(batch)]
        k[0] += 1
        return default_collate(items)

    if cache:  # warm: decode every image of the samples timed below (data: 1+2+n, step: 2+n batches) once
        for kk in range(5 + 2 * n):
            for j in range(batch):
                ds[kk * batch + j]
    batch0 = data_stage()
    res = {"data": timed(data_stage, n)}
    res["render"] = timed(lambda: render_references(renderer, batch0, objects, mcfg.crop_size), n)
    state = {}

    def fwd():
        out, _, depth0, b = forward_batch(model, batch0, renderer, objects, mcfg, "cpu", nullcontext)
        state["loss"], _ = compute_loss(out, b, depth0, tc)

    def fwd_only():  # forward_batch renders too: subtract the render stage for the network's forward
        fwd()

    res["forward+render"] = timed(fwd_only, n)

    def bwd():
        fwd()
        opt.zero_grad(set_to_none=True)
        state["loss"].backward()

    res["forward+render+backward"] = timed(bwd, n)

    def step():
        b = data_stage()
        out, _, depth0, bb = forward_batch(model, b, renderer, objects, mcfg, "cpu", nullcontext)
        loss, _ = compute_loss(out, bb, depth0, tc)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
        opt.step()

    res["step"] = timed(step, n)
    r, f, fb, s = (res[x]["wall_s"] for x in ("render", "forward+render", "forward+render+backward", "step"))
    d = res["data"]["wall_s"]
    split = {
        "data_s": d,
        "render_s": r,
        "forward_s": f - r,
        "backward_s": fb - f,
        "optimiser_s": max(s - d - fb, 0.0),
        "step_s": s,
        "crops_per_s": batch / s,
        "crops_per_s_with_worker": batch / max(d, s - d),
    }
    return {
        "preset": preset,
        "batch": batch,
        "iters": mcfg.iters,
        "threads": threads,
        "compile_update": compile_update,
        "cache": cache,
        "stages": res,
        "split": split,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="/work/data/demo_synth")
    ap.add_argument("--presets", default="tiny,cpu")
    ap.add_argument("--batch", default="tiny=16,cpu=8")
    ap.add_argument("--n", type=int, default=8)
    ap.add_argument("--variants", default="base,threads=1,iters=2,compile")
    ap.add_argument("--threads", type=int, default=2, help="torch threads of every variant but threads=1")
    ap.add_argument("--out", default="benchmarks/results")
    ap.add_argument("--name", default="train_profile", help="file stem of the JSON and markdown results")
    args = ap.parse_args(argv)

    from scflow.hardware import describe
    from scflow.io_utils import write_json_atomic, write_text_atomic

    batches = dict(x.split("=") for x in args.batch.split(","))
    rows = []
    for preset in args.presets.split(","):
        B = int(batches.get(preset, 8))
        for v in args.variants.split(","):
            kw = {"threads": args.threads}
            if v == "threads=1":
                kw["threads"] = 1
            elif v.startswith("iters="):
                kw["iters"] = int(v.split("=")[1])
            elif v == "compile":
                kw["compile_update"] = True
            elif v == "cache":
                kw["cache"] = True
            r = profile(args.data, preset, B, args.n, **kw)
            r["variant"] = v
            rows.append(r)
            s = r["split"]
            print(
                f"{preset} {v}: {s['crops_per_s']:.1f} crops/s (data {s['data_s'] * 1e3:.0f} ms, render "
                f"{s['render_s'] * 1e3:.0f}, fwd {s['forward_s'] * 1e3:.0f}, bwd {s['backward_s'] * 1e3:.0f}, opt "
                f"{s['optimiser_s'] * 1e3:.0f}; with a worker {s['crops_per_s_with_worker']:.1f})",
                flush=True,
            )
    out = Path(args.out)
    hw = describe()
    write_json_atomic(out / f"{args.name}.json", {"hardware": hw, "rows": rows})
    lines = [
        f"# One training step, per stage ({hw['cpu']}, {hw['cpu_count']} cores, torch {hw['torch']}, CPU only)",
        "",
        f"Medians over steps after warm-up, one process, GL renderer, --workers 0, {args.threads} torch "
        "thread(s) unless the variant says otherwise. `with a worker` = "
        "batch / max(data, rest): the step rate when a DataLoader worker prepares the next batch.",
        "",
        "| preset | variant | batch | iters | data ms | render ms | forward ms | backward ms | optimiser ms "
        "| step ms | crops/s | crops/s with a worker |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        s = r["split"]
        lines.append(
            f"| {r['preset']} | {r['variant']} | {r['batch']} | {r['iters']} | {s['data_s'] * 1e3:.0f} | "
            f"{s['render_s'] * 1e3:.0f} | {s['forward_s'] * 1e3:.0f} | {s['backward_s'] * 1e3:.0f} | "
            f"{s['optimiser_s'] * 1e3:.0f} | {s['step_s'] * 1e3:.0f} | {s['crops_per_s']:.1f} | "
            f"{s['crops_per_s_with_worker']:.1f} |"
        )
    write_text_atomic(out / f"{args.name}.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

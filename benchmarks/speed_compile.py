"""End-to-end effect of `Refiner(compile=True)` (torch.compile of the recurrent update block), against the
eager Refiner in the same process on the same scene: warm-up (which pays the compile), then the median of
the timed runs. Writes OUT/speed_compile.json and .md.

    python benchmarks/speed_compile.py [--presets cpu,paper] [--batch-sizes 1,8,32] [--repeats 5]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import speed_stages as st  # noqa: E402

from scflow.hardware import describe  # noqa: E402
from scflow.io_utils import write_json_atomic, write_text_atomic  # noqa: E402

OUT = Path(__file__).resolve().parent / "results"


def main(argv=None) -> int:
    from scflow.assets import demo_models_dir
    from scflow.bop.models import load_models
    from scflow.refine import Refiner
    from scflow.render import create_renderer

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", default="cpu,paper")
    ap.add_argument("--batch-sizes", default="1,8,32")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--max-s", type=float, default=10.0, help="cap on the timed runs of one measurement")
    ap.add_argument("--out", default=str(OUT))
    a = ap.parse_args(argv)
    dev = torch.device("cpu")
    meshes = load_models(demo_models_dir())
    renderer = create_renderer("auto")
    ids = sorted(meshes)
    for o in ids:
        renderer.add_mesh(o, meshes[o])
    scene = st.make_scene(renderer, ids)
    rows = []
    for preset in a.presets.split(","):
        for B in (int(b) for b in a.batch_sizes.split(",")):
            args = scene.take(B)
            res = {}
            for mode in ("eager", "compiled"):
                # a fresh dynamo cache per model: recompiles for earlier models' instances would count
                # towards the cache-size limit and silently leave this one eager
                torch._dynamo.reset()
                model, cfg = st.build(preset, "scflow", dev)
                ref = Refiner(
                    model,
                    cfg,
                    {"object_ids": ids},
                    meshes,
                    device=dev,
                    renderer=renderer,
                    batch_size=B,
                    compile=mode == "compiled",
                )
                ref.prepare(ids)
                t0 = time.perf_counter()
                ref.refine(*args)  # the first call pays the compile
                first = time.perf_counter() - t0
                m = st.measure(lambda: ref.refine(*args), dev, a.warmup, a.repeats, a.max_s)
                res[mode] = {
                    "ms_per_object": 1000 * m["median_s"] / B,
                    "first_call_s": first,
                    "runs": m.get("runs"),
                    "compiled": getattr(ref, "_compiled", False),
                }
            row = {
                "preset": preset,
                "batch": B,
                **{f"{k}_{m}": v for m, d in res.items() for k, v in d.items()},
                "speedup": res["eager"]["ms_per_object"] / res["compiled"]["ms_per_object"],
            }
            rows.append(row)
            print(
                f"{preset} batch {B:2d}: eager {row['ms_per_object_eager']:.1f} ms/object, compiled "
                f"{row['ms_per_object_compiled']:.1f} ({row['speedup']:.2f}x; "
                f"first call {row['first_call_s_compiled']:.0f} s)",
                flush=True,
            )
    meta = describe(dev)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "speed_compile.json", {"meta": meta, "rows": rows})
    lines = [
        "# `Refiner(compile=True)` end to end (torch.compile of the update block)",
        "",
        f"CPU: {meta['cpu']} ({meta['cpu_count']} cores, torch threads {meta['torch_threads']}); torch "
        f"{meta['torch']}; load average at the end {meta['load_average']}. Random-weight models, the demo "
        "meshes, speed_stages.make_scene (640x480, 4 objects per image, 8 iterations). Eager and compiled "
        "Refiners in one process on the same inputs; median of the timed runs after warm-up; the first "
        "call (compile) is reported separately.",
        "",
        "| preset | batch | eager ms/object | compiled ms/object | speed-up | first compiled call s | runs |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['preset']} | {r['batch']} | {r['ms_per_object_eager']:.1f} | {r['ms_per_object_compiled']:.1f} "
            f"| {r['speedup']:.2f}x | {r['first_call_s_compiled']:.1f} | {r['runs_eager']}/{r['runs_compiled']} |"
        )
    write_text_atomic(out / "speed_compile.md", "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

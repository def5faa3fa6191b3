"""Score finished checkpoints on a larger fixed held-out crop set than the in-loop validation (both protocols).

The in-loop validation uses 256 crops per protocol (binomial noise ~ +-0.03 on ADD(-S)-0.1d); the recipe
table's final numbers use this script's 1,024 crops of the same split and seed (the first 256 are the
in-loop set), one refinement cycle, as `scflow train --val-data` does.

    python benchmarks/recipe/heldout_eval.py --ckpt A=/work/runs/A_today/last --ckpt shipped=demo \
        --data /work/data/demo_synth --split val --n 1024 --out benchmarks/recipe/heldout.json
"""

from __future__ import annotations

import argparse

import torch


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ckpt", action="append", required=True, metavar="NAME=PATH")
    ap.add_argument("--data", default="/work/data/demo_synth")
    ap.add_argument("--split", default="val")
    ap.add_argument("--n", type=int, default=1024)
    ap.add_argument("--out", default="benchmarks/recipe/heldout.json")
    args = ap.parse_args(argv)

    from scflow import checkpoint as ckpt
    from scflow.config import TrainConfig
    from scflow.data import build_objects, open_sources, renderer_for
    from scflow.hardware import describe
    from scflow.io_utils import write_json_atomic
    from scflow.validate import HeldOut

    dss, _ = open_sources([args.data], args.split)
    held, rows = {}, {}
    for item in args.ckpt:
        name, _, path = item.partition("=")
        net, mcfg, meta = ckpt.load_model_for_inference(path, "cpu")
        tc = TrainConfig(
            **{k: v for k, v in (meta.train_config or {}).items() if k in TrainConfig.__dataclass_fields__}
        )
        objects, meshes = build_objects(dss, None, n_points=tc.n_points)
        key = (mcfg.crop_size, tc.n_points)
        if key not in held:
            held[key] = HeldOut(args.data, args.split, objects, mcfg.crop_size, tc, n=args.n)
        res = held[key].evaluate(net, renderer_for(objects, meshes, "gl"), objects, mcfg, torch.device("cpu"))
        rows[name] = {"checkpoint": path, "step": int(meta.step), **res}
        print(name, {k: round(v, 4) for k, v in res.items()}, flush=True)
    write_json_atomic(
        args.out, {"data": args.data, "split": args.split, "n": args.n, "rows": rows, "hardware": describe()}
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

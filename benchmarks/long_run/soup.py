"""Average the weights of checkpoints of one lineage (a "model soup"): a candidate that costs no training.

    python benchmarks/long_run/soup.py --out /work/runs/soup_e4 \
        benchmarks/long_run/state_crop192_wideenc4/best.json benchmarks/long_run/state_crop192_wideenc4/last.json
    python benchmarks/long_run/judge.py --checkpoint /work/runs/soup_e4.json --name "soup: M192e4 best + last"

Why: the anneals restart from each other's weights with the same recipe, so their checkpoints lie in one basin,
where the average of nearby solutions is often flatter and generalises at least as well as any one of them. The
checkpoints must share the model config and the objects; floating-point tensors are averaged (uniformly, or with
--weights), integer buffers (counters) are taken from the first. The result is an inference checkpoint (no
optimiser) whose `extra.soup` lists its ingredients with their SHA-256, and whose step is the first one's.
"""

from __future__ import annotations

import argparse
import sys


def soup(paths: list[str], weights: list[float] | None = None):
    """-> (model, model_cfg, meta of the first, ingredients) with the weighted mean of the paths' tensors."""
    from scflow.checkpoint import load_checkpoint
    from scflow.config import config_to_dict
    from scflow.errors import CheckpointError

    if len(paths) < 2:
        raise SystemExit("soup.py: give at least two checkpoints")
    w = [1.0 / len(paths)] * len(paths) if weights is None else [x / sum(weights) for x in weights]
    if len(w) != len(paths):
        raise SystemExit("soup.py: --weights needs one value per checkpoint")
    model, cfg, meta = load_checkpoint(paths[0])
    want = config_to_dict(cfg)["model"]
    total = {k: v.double() * w[0] if v.is_floating_point() else v.clone() for k, v in model.state_dict().items()}
    ingredients = [{"path": paths[0], "step": meta.step, "sha256": meta.sha256, "weight": w[0]}]
    for p, wi in zip(paths[1:], w[1:]):
        other, ocfg, ometa = load_checkpoint(p)
        if config_to_dict(ocfg)["model"] != want or list(ometa.object_ids) != list(meta.object_ids):
            raise CheckpointError(p, "model config or objects differ from the first checkpoint's: cannot average")
        for k, v in other.state_dict().items():
            if v.is_floating_point():
                total[k] += v.double() * wi
        ingredients.append({"path": p, "step": ometa.step, "sha256": ometa.sha256, "weight": wi})
    ref = model.state_dict()
    model.load_state_dict({k: v.to(ref[k].dtype) for k, v in total.items()})
    return model, cfg, meta, ingredients


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoints", nargs="+", help="checkpoint JSONs (or stems) of the same model config")
    ap.add_argument("--out", required=True, help="output stem: writes STEM.json + STEM.safetensors")
    ap.add_argument("--weights", default=None, help="comma-separated mixing weights (default: uniform)")
    args = ap.parse_args(argv)
    from scflow.checkpoint import save_checkpoint

    weights = [float(x) for x in args.weights.split(",")] if args.weights else None
    model, cfg, meta, ingredients = soup(args.checkpoints, weights)
    path = save_checkpoint(args.out, model, cfg, meta, extra={"soup": ingredients})
    print(f"wrote {path} ({len(ingredients)} ingredients)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""`scflow train`: train SCFlow on one or more BOP splits; checkpoints go to RUN_DIR/last.{safetensors,json}.

Multi-GPU / multi-node: launch the same command with torchrun (e.g. `torchrun --nproc_per_node 4 -m scflow
train ...`); nothing else changes.
"""

from __future__ import annotations

import argparse

from scflow.commands import add_threads_argument
import os

HELP = "train an SCFlow refiner on BOP data (synthetic from `scflow synth`, PBR or real)"


def _objects(text: str) -> list[int]:
    try:
        ids = [int(x) for x in text.replace(" ", "").split(",") if x]
    except ValueError:
        ids = []
    if not ids:
        raise argparse.ArgumentTypeError(f"expected comma-separated object ids (e.g. 1,5,8), got {text!r}")
    return ids


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--data",
        action="append",
        required=True,
        metavar="DATASET",
        help="BOP dataset root (repeat for several); the run's objects are the union of their objects",
    )
    p.add_argument("--config", default="cpu", metavar="NAME", help="preset: paper, cpu or tiny (default cpu)")
    p.add_argument(
        "--out",
        required=True,
        metavar="RUN_DIR",
        help="run folder: last.json (+ the tensor files it names), metrics.csv",
    )
    p.add_argument("--steps", type=int, default=None, metavar="N", help="training steps (default: the preset's)")
    p.add_argument("--batch-size", type=int, default=None, metavar="B", help="crops per step and process")
    p.add_argument("--resume", action="store_true", help="continue from RUN_DIR/last.json if it exists")
    p.add_argument("--seed", type=int, default=None, metavar="S", help="seed of all randomness (default 0)")
    p.add_argument(
        "--checkpoint-every",
        type=int,
        default=None,
        metavar="N",
        help="also checkpoint every N steps (default: the preset's; always every few minutes)",
    )
    p.add_argument("--checkpoint-minutes", type=float, default=5.0, metavar="M", help="checkpoint every M minutes")
    p.add_argument("--snapshots", action="store_true", help="keep a step_NNNNNNN checkpoint at each save")
    p.add_argument("--workers", type=int, default=0, metavar="W", help="DataLoader worker processes (default 0)")
    p.add_argument(
        "--cache-mb",
        type=float,
        default=2048,
        metavar="MB",
        help="keep decoded training images in memory up to MB MiB per process (default 2048; 0: off); "
        "decoding PNGs is most of a CPU step's data time",
    )
    p.add_argument("--split", default="train", help="split folder in every dataset (default train)")
    p.add_argument("--objects", type=_objects, default=None, metavar="IDS", help="train on these object ids only")
    p.add_argument("--device", default="auto", help="auto, cpu or cuda (default auto)")
    p.add_argument("--lr", type=float, default=None, help="peak learning rate of the OneCycle schedule")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a TrainConfig field, e.g. --set w_flow=1.0 --set w_mask=1.0 (repeatable)",
    )
    p.add_argument(
        "--model-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a ModelConfig field of the preset, e.g. --model-set crop_size=96 (repeatable)",
    )
    p.add_argument(
        "--init-from",
        default=None,
        metavar="CHECKPOINT",
        help="start from these weights (same model config) with a fresh optimiser and schedule",
    )
    p.add_argument(
        "--lookup",
        choices=("shape", "free"),
        default=None,
        help="correlation lookup: shape (SCFlow) or free (RAFT/PFA)",
    )
    p.add_argument(
        "--pose",
        choices=("regressor", "pnp", "gn"),
        default=None,
        help="pose from the regressor head (SCFlow), RANSAC-PnP on the flow (PFA) or the "
        "differentiable Gauss-Newton layer on the flow (ours, model/gauss_newton.py)",
    )
    p.add_argument(
        "--novel-objects",
        action="store_true",
        help="mark the class-agnostic checkpoint for objects it was not trained on (refine accepts any id)",
    )
    p.add_argument(
        "--precision",
        default="auto",
        choices=("auto", "fp32", "bf16", "fp16"),
        help="network autocast: auto (default: fp16 with a gradient scaler on CUDA, fp32 on CPU), "
        "fp32, bf16 (CPUs with AMX/AVX512-BF16, or CUDA), fp16 (CUDA); pose geometry stays fp32",
    )
    p.add_argument("--renderer", default="auto", choices=["auto", "gl", "torch"], help="reference renderer")
    p.add_argument("--min-visib", type=float, default=0.2, metavar="F", help="minimum visib_fract of a GT instance")
    p.add_argument("--log-every", type=int, default=None, metavar="N", help="metrics.csv row every N steps")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--val-data",
        default=None,
        metavar="DATASET",
        help="validate on held-out crops of this BOP dataset (detector and paper protocols) every "
        "--val-every steps; logs RUN_DIR/val.csv and keeps RUN_DIR/best beside last",
    )
    p.add_argument("--val-split", default="val", help="split of --val-data (default val)")
    p.add_argument("--val-every", type=int, default=500, metavar="N", help="validation interval in steps")
    p.add_argument("--val-n", type=int, default=256, metavar="N", help="held-out crops per protocol (default 256)")
    p.add_argument(
        "--pixel-convention",
        choices=("opencv", "corner"),
        default=None,
        help="pixel convention of the --data images' K: opencv (integer = pixel centre) or corner "
        "(BlenderProc PBR / BOP toolkit renders, cx = W/2); default: each dataset's scflow.json, "
        'else opencv (docs/bop.md, "Pixel convention")',
    )
    add_threads_argument(p)


def run(args: argparse.Namespace) -> int:
    from scflow.errors import InputError
    from scflow.train import TrainOptions, train
    from scflow.runtime import set_threads

    set_threads(args.threads)
    if args.workers < 0:
        raise InputError("--workers", f"must be >= 0, got {args.workers}")
    if not args.cache_mb >= 0:
        raise InputError("--cache-mb", f"must be >= 0, got {args.cache_mb}")
    if args.val_every < 1 or args.val_n < 1:
        raise InputError("--val-every/--val-n", f"must be >= 1, got {args.val_every} and {args.val_n}")
    if not 0.0 <= args.min_visib <= 1.0:
        raise InputError("--min-visib", f"must be in [0, 1], got {args.min_visib}")
    opts = TrainOptions(
        data=args.data,
        out=args.out,
        config=args.config,
        steps=args.steps,
        batch_size=args.batch_size,
        resume=args.resume,
        seed=args.seed,
        checkpoint_every=args.checkpoint_every,
        checkpoint_minutes=args.checkpoint_minutes,
        snapshots=args.snapshots,
        workers=args.workers,
        cache_mb=args.cache_mb,
        split=args.split,
        device=args.device,
        precision=args.precision,
        objects=args.objects,
        renderer=args.renderer,
        min_visib=args.min_visib,
        log_every=args.log_every,
        progress=not args.no_progress,
        overrides={**_parse_sets(args.set), **({} if args.lr is None else {"lr": args.lr})},
        init_from=args.init_from,
        model_overrides={
            **_parse_sets(args.model_set, model=True),
            **{k: v for k, v in (("lookup", args.lookup), ("pose", args.pose)) if v is not None},
        },
        novel_objects=args.novel_objects,
        pixel_convention=args.pixel_convention,
        val_data=args.val_data,
        val_split=args.val_split,
        val_every=args.val_every,
        val_n=args.val_n,
    )
    res = train(opts)
    if os.environ.get("RANK", "0") == "0":  # under torchrun only rank 0 reports
        print(
            f"trained to step {res.step} in {res.seconds:.0f} s (last loss {res.last_loss:.4g}); "
            f"checkpoint {res.checkpoint}, metrics {res.metrics}"
        )
    return 0


def _parse_sets(items: list[str], model: bool = False) -> dict:
    """--set (TrainConfig) or --model-set (ModelConfig) KEY=VALUE pairs -> overrides, each value converted
    to the field's type."""
    import dataclasses

    from scflow.config import ModelConfig, TrainConfig
    from scflow.errors import InputError

    cls = ModelConfig if model else TrainConfig
    flag = "--model-set" if model else "--set"
    fields = {f.name: f for f in dataclasses.fields(cls)}
    defaults = cls()
    out = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or key not in fields:
            raise InputError(f"{flag} {item}", f"expected KEY=VALUE with KEY one of {sorted(fields)}")
        kind = type(getattr(defaults, key))
        try:
            if kind is bool:
                if raw.lower() not in ("true", "false", "1", "0"):
                    raise ValueError(raw)
                val = raw.lower() in ("true", "1")
            elif kind is tuple:
                val = tuple((int if model else float)(x) for x in raw.split(",") if x)
            else:
                val = kind(raw)
        except ValueError:
            raise InputError(f"{flag} {item}", f"{key} needs a {kind.__name__} value, got {raw!r}") from None
        out[key] = val
    return out

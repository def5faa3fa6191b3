"""`scflow pretrain-flow`: pretrain the flow part of SCFlow (free lookup, no pose head) on synthetic pairs
with exact flow (scflow/pretrain.py); start `scflow train --init-from RUN_DIR/last` from the result, as the
authors start from RAFT's FlyingThings weights."""

from __future__ import annotations

import argparse

HELP = "pretrain SCFlow's flow network on synthetic image pairs with exact flow (for train --init-from)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default="tiny", metavar="NAME", help="preset: paper, cpu or tiny (default tiny)")
    p.add_argument(
        "--out", required=True, metavar="RUN_DIR", help="run folder: last.json (+ tensor files), metrics.csv"
    )
    p.add_argument("--steps", type=int, default=None, metavar="N", help="training steps (default: the preset's)")
    p.add_argument("--batch-size", type=int, default=None, metavar="B", help="pairs per step")
    p.add_argument("--lr", type=float, default=None, help="peak learning rate of the OneCycle schedule")
    p.add_argument("--resume", action="store_true", help="continue from RUN_DIR/last.json if it exists")
    p.add_argument("--seed", type=int, default=None, metavar="S", help="seed of all randomness (default 0)")
    p.add_argument(
        "--backgrounds", default=None, metavar="DIR", help="folder of background images (default: procedural textures)"
    )
    p.add_argument(
        "--objects-from",
        default=None,
        metavar="MODELS_DIR",
        help="BOP models folder (obj_XXXXXX.ply) whose renders move as foreground layers",
    )
    p.add_argument("--renderer", default="auto", choices=["auto", "gl", "torch"], help="renderer of --objects-from")
    p.add_argument("--workers", type=int, default=0, metavar="W", help="DataLoader worker processes (default 0)")
    p.add_argument("--device", default="cpu", help="auto, cpu or cuda (default cpu)")
    p.add_argument("--checkpoint-minutes", type=float, default=5.0, metavar="M", help="checkpoint every M minutes")
    p.add_argument("--checkpoint-every", type=int, default=None, metavar="N", help="also checkpoint every N steps")
    p.add_argument("--log-every", type=int, default=None, metavar="N", help="metrics.csv row every N steps")
    p.add_argument(
        "--val-every", type=int, default=500, metavar="N", help="held-out EPE every N steps (and at the end)"
    )
    p.add_argument("--val-n", type=int, default=64, metavar="N", help="held-out pairs (0: no validation)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from scflow.pretrain import PretrainOptions, pretrain

    opts = PretrainOptions(
        out=args.out,
        config=args.config,
        steps=args.steps,
        batch_size=args.batch_size,
        lr=args.lr,
        resume=args.resume,
        seed=args.seed,
        backgrounds=args.backgrounds,
        objects_from=args.objects_from,
        renderer=args.renderer,
        workers=args.workers,
        device=args.device,
        checkpoint_minutes=args.checkpoint_minutes,
        checkpoint_every=args.checkpoint_every,
        log_every=args.log_every,
        val_every=args.val_every,
        val_n=args.val_n,
        progress=not args.no_progress,
    )
    res = pretrain(opts)
    if res.last_loss != res.last_loss:  # nan: no step ran
        print(f"nothing to do: {res.checkpoint} is already at step {res.step}")
        return 0
    val = "" if not res.val else f", held-out EPE {res.val['epe_px']:.3f} px (zero flow {res.val['epe0_px']:.3f})"
    print(
        f"pretrained to step {res.step} in {res.seconds:.0f} s (last loss {res.last_loss:.4g}{val}); "
        f"checkpoint {res.checkpoint}, metrics {res.metrics}"
    )
    return 0

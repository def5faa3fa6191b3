"""The training loop (`scflow train`): one step (forward, loss, NaN guard, backward, clip, AdamW + OneCycle step)
and the loop around it; the run it works on (set-up, resume, clocks, checkpoints, validation) is
`scflow.train_run`. Precision: runtime.py. DDP via torchrun.

Determinism: sample k of the run is a pure function of (seed, k) (scflow.data), and the global torch RNG is
reseeded from (seed, step, rank) before every step, so a run resumed from a checkpoint at step s replays
steps s, s+1, ... exactly as the uninterrupted run (on CPU, bit for bit; on CUDA up to kernel
non-determinism). Multi-process: launched by torchrun (WORLD_SIZE/RANK/LOCAL_RANK in the environment) the
loop uses DDP (nccl on GPUs, gloo on CPU); rank r draws samples (step * world + r) * B + j; only rank 0
writes checkpoints, metrics and the progress bar.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from scflow.errors import InputError, TrainingError
from scflow.init_from import init_weights_from
from scflow.metrics_log import MetricsLog
from scflow.runtime import as_interrupt
from scflow.train_run import Clock, Keeper, Progress, Run, one_cycle, resolve_configs, setup_run, step_seed

# The run's pieces stay importable from here (scripts and tests import them as scflow.train.*).
__all__ = [
    "TrainOptions",
    "TrainResult",
    "train",
    "train_step",
    "forward_batch",
    "compute_loss",
    "evaluate",
    "init_weights_from",
    "one_cycle",
    "step_seed",
    "resolve_configs",
    "setup_run",
    "Run",
    "Clock",
    "Progress",
    "Keeper",
]


@dataclass
class TrainOptions:
    """Everything `scflow train` accepts; None means "the preset's value"."""

    data: list[str]
    out: str
    config: str = "cpu"
    steps: int | None = None
    batch_size: int | None = None
    resume: bool = False
    seed: int | None = None
    checkpoint_every: int | None = None
    checkpoint_minutes: float = 5.0
    snapshots: bool = False  # also keep step_%07d checkpoints
    workers: int = 0
    cache_mb: float = 2048.0  # decoded training images kept in memory per process (data.ImageCache)
    split: str = "train"
    device: str = "auto"
    precision: str = "auto"  # runtime.py: auto (fp16 + GradScaler on CUDA, fp32 on CPU) | fp32 | bf16 | fp16
    objects: list[int] | None = None
    renderer: str = "auto"
    min_visib: float = 0.2
    log_every: int | None = None
    progress: bool = True
    stop_after: int | None = None  # leave after this many steps of the schedule (tests, time slots)
    overrides: dict = field(default_factory=dict)  # TrainConfig field overrides
    model_overrides: dict = field(default_factory=dict)  # ModelConfig field overrides (lookup, pose, ...)
    init_from: str | None = None  # start from these weights (fine-tuning); a new schedule and optimiser;
    # what may differ (variant, crop size): init_from.py
    pixel_convention: str | None = None  # opencv | corner for every --data root; None: each root's scflow.json
    novel_objects: bool = False  # mark the (class-agnostic) checkpoint for objects it never saw
    val_data: str | None = None  # BOP dataset of the held-out validation crops (None: no validation)
    val_split: str = "val"
    val_every: int = 500  # validate every N steps and at the end; keep `best` beside `last`
    val_n: int = 256  # held-out crops per protocol


@dataclass
class TrainResult:
    step: int
    last_loss: float
    checkpoint: Path
    metrics: Path
    objects: list[int]
    seconds: float


# ------------------------------------------------------------------------------------------ one step
def forward_batch(model, batch: dict, renderer, objects, mcfg, device, autocast_ctx):
    """Render the references, run the network. -> (outputs, render (B,3,S,S), depth0 (B,S,S), batch on device)."""
    from scflow.data import batch_to, render_references

    render, depth0 = render_references(renderer, batch, objects, mcfg.crop_size, device)
    b = batch_to(batch, device)
    slot = b["obj_index"] if not mcfg.class_agnostic else torch.zeros_like(b["obj_index"])
    with autocast_ctx():
        out = model(b["real"], render, depth0, b["K"], b["T0"], slot)
    return out, render, depth0, b


def compute_loss(
    out: dict, b: dict, depth0: torch.Tensor, tc, pose_loss: bool = True
) -> tuple[torch.Tensor, dict[str, float]]:
    """Sequence loss of scflow.losses in float32 -> (scalar loss, {component: value}).

    pose_loss=False (the PnP variants: their poses come from OpenCV, without gradient) drops the pose term
    even when `out` holds poses (shape lookup + PnP runs PnP in training for its lookup centres)."""
    from scflow.geometry import gt_flow
    from scflow.losses import sequence_loss, size_weights

    flow_gt, valid = gt_flow(depth0.float(), b["K"].float(), b["T0"].float(), b["T_gt"].float(), b["visib"])
    out32 = {k: [x.float() for x in v] if isinstance(v, list) else v for k, v in out.items()}
    if not pose_loss:
        out32["poses"] = []
    weight = None
    if tc.small_ref_px > 0:
        if "crop_px" not in b:
            raise InputError("config.small_ref_px", "needs batches with 'crop_px' (data.CropDataset makes them)")
        weight = size_weights(b["crop_px"].float(), tc.small_ref_px, tc.small_max_weight)
    loss, parts = sequence_loss(
        out32,
        T_gt=b["T_gt"].float(),
        points=b["points"].float(),
        diameter=b["diameter"].float(),
        symmetric=b["symmetric"],
        flow_gt=flow_gt,
        flow_valid=valid,
        render_mask=depth0 > 0,
        cfg=tc,
        sample_weight=weight,
    )
    return loss, {k: float(v) for k, v in parts.items() if k != "total"}


@torch.no_grad()
def evaluate(model, batches: list[dict], renderer, objects, mcfg, device) -> dict[str, float]:
    """Held-out check (eval mode) over fixed batches: mean point error (ADD, mm) of the initial and the final
    pose, and the flow end-point error (px, over gt_flow's valid pixels) of zero flow and the final flow."""
    from contextlib import nullcontext

    from scflow.data import points_error
    from scflow.geometry import flow_norm, gt_flow

    was = model.training
    model.eval()
    e0, e1, f0, f1 = [], [], [], []
    for batch in batches:
        out, _, depth0, b = forward_batch(model, batch, renderer, objects, mcfg, device, nullcontext)
        e0.append(points_error(b["T0"], b["T_gt"], b["points"]))
        if out["poses"]:
            e1.append(points_error(out["poses"][-1], b["T_gt"], b["points"]))
        flow, valid = gt_flow(depth0.float(), b["K"].float(), b["T0"].float(), b["T_gt"].float(), b["visib"])
        v = valid.float()
        n = v.sum().clamp_min(1.0)
        f0.append(float((flow_norm(flow) * v).sum() / n))
        f1.append(float((flow_norm(out["flows"][-1].float() - flow) * v).sum() / n))
    model.train(was)
    return {
        "add0_mm": float(torch.cat(e0).mean()),
        "add_mm": float(torch.cat(e1).mean()) if e1 else math.nan,
        "epe0_px": sum(f0) / len(f0),
        "epe_px": sum(f1) / len(f1),
    }


# ------------------------------------------------------------------------------------------ one training step
def train_step(run: Run, renderer, batch: dict, step: int, progress: Progress) -> dict[str, float]:
    """Forward, loss, NaN guard (all ranks agree), backward, clip, optimiser and schedule step.
    -> {loss, add_mm, add0_mm, lr, <loss components>} of this step."""
    from scflow.data import points_error

    model, tc, dist = run.model, run.tc, run.dist
    out, _, depth0, b = forward_batch(model, batch, renderer, run.objects, run.mcfg, dist.device, run.autocast)
    loss, parts = compute_loss(out, b, depth0, tc, pose_loss=run.mcfg.pose in ("regressor", "gn"))
    bad = torch.tensor(0.0 if torch.isfinite(loss) else 1.0, device=dist.device)
    if dist.world > 1:
        torch.distributed.all_reduce(bad)
    if bad.item() > 0:
        kept = (
            f"{run.stem}.json (step {progress.last_saved})" if progress.last_saved is not None else "none written yet"
        )
        comp = ", ".join(f"{k}={v:.4g}" for k, v in parts.items())
        raise TrainingError(
            f"step {step}: loss is {float(loss.detach())} ({comp}); training stopped, last good checkpoint kept: {kept}"
        )
    run.optimizer.zero_grad(set_to_none=True)
    run.scaler.scale(loss).backward()
    run.scaler.unscale_(run.optimizer)
    torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
    lr_used = run.scheduler.get_last_lr()[0]
    progress.updating = True  # an interrupt from here to the end of the update leaves no consistent state
    run.scaler.step(run.optimizer)
    run.scaler.update()
    run.scheduler.step()
    progress.completed, progress.updating = step + 1, False
    with torch.no_grad():
        add = float(points_error(out["poses"][-1], b["T_gt"], b["points"]).mean()) if out["poses"] else math.nan
        add0 = float(points_error(b["T0"], b["T_gt"], b["points"]).mean())
    return {"loss": float(loss.detach()), "add_mm": add, "add0_mm": add0, "lr": lr_used, **parts}


# ------------------------------------------------------------------------------------------ the loop
def train(opts: TrainOptions) -> TrainResult:
    """Run (or resume) training as described by `opts`; returns where it stopped."""
    from tqdm import tqdm

    from scflow.data import make_loader, renderer_for

    run = setup_run(opts)
    tc, dist = run.tc, run.dist
    # Workers fork when the iterator is created, i.e. here, before the renderer's lazy GL context exists.
    it = iter(make_loader(run.dataset, tc.batch_size, run.start, run.end, opts.workers, dist.rank, dist.world))
    renderer = renderer_for(
        run.objects, run.meshes, opts.renderer, device=str(dist.device) if opts.renderer != "gl" else "cpu"
    )
    log = MetricsLog(run.out_dir / "metrics.csv", run.start) if dist.main else None
    keeper = Keeper(run, renderer)  # builds the held-out crops: not part of the run's time and CPU
    clock = keeper.clock = Clock(run.resumed_from)
    progress = Progress(completed=run.start, last_saved=run.start if run.resumed_from is not None else None)
    bar = tqdm(total=tc.steps, initial=run.start, desc="train", unit="step", disable=not (opts.progress and dist.main))
    run.model.train()
    values = {"loss": float("nan")}
    try:
        for step in range(run.start, run.end):
            torch.manual_seed(step_seed(tc.seed, step, dist.rank))
            batch = next(it)
            if os.environ.get("SCFLOW_LOG_SAMPLES"):  # debugging/tests: which sample indices each rank drew
                _log_samples(os.environ["SCFLOW_LOG_SAMPLES"], dist.rank, step, batch["k"].tolist())
            values = train_step(run, renderer, batch, step, progress)
            done = step + 1
            if log is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{values['loss']:.3f}", add=f"{values['add_mm']:.1f}mm")
                log.push({k: v for k, v in values.items() if k != "lr"})
                if done % max(tc.log_every, 1) == 0 or done == run.end:
                    log.flush(done, lr=values["lr"], elapsed_s=clock.elapsed(), cpu_s=clock.train_cpu())
            keeper.after_step(done, progress)
    except (KeyboardInterrupt, SystemError) as caught:
        err = as_interrupt(caught)
        if err is None:
            raise
        if not progress.updating and progress.last_saved != progress.completed:  # keep the interrupted run's progress
            keeper.save(progress.completed)
            progress.last_saved = progress.completed
        if dist.main:  # what to do next, printed by the CLI after "interrupted"
            err.scflow_note = (
                f"checkpointed at step {progress.last_saved} ({run.stem}.json): rerun the same command with --resume"
                if progress.last_saved is not None
                else "no checkpoint written yet"
            )
        if err is caught:
            raise
        raise err from None
    finally:
        bar.close()
        if log is not None:
            log.close()
        keeper.close()
        del it
        if dist.world > 1 and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
    return TrainResult(
        run.end,
        values["loss"],
        Path(f"{run.stem}.json"),
        run.out_dir / "metrics.csv",
        run.objects.obj_ids,
        time.perf_counter() - clock.t0,
    )


def _log_samples(folder: str, rank: int, step: int, ks: list[int]) -> None:
    """Append "step k0 k1 ..." to FOLDER/samples_rank<r>.txt (SCFLOW_LOG_SAMPLES=FOLDER)."""
    Path(folder).mkdir(parents=True, exist_ok=True)
    with open(Path(folder) / f"samples_rank{rank}.txt", "a") as f:
        f.write(" ".join(str(int(v)) for v in [step, *ks]) + "\n")

"""The training loop (`scflow train`): AdamW + OneCycle, precision (runtime.py), checkpoints, exact resume, DDP via
torchrun.

Determinism: sample k of the run is a pure function of (seed, k) (scflow.data), and the global torch RNG is
reseeded from (seed, step, rank) before every step, so a run resumed from a checkpoint at step s replays
steps s, s+1, ... exactly as the uninterrupted run (on CPU, bit for bit; on CUDA up to kernel
non-determinism). Multi-process: launched by torchrun (WORLD_SIZE/RANK/LOCAL_RANK in the environment) the
loop uses DDP (nccl on GPUs, gloo on CPU); rank r draws samples (step * world + r) * B + j; only rank 0
writes checkpoints, metrics and the progress bar.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from scflow.errors import InputError, TrainingError
from scflow.init_from import init_weights_from
from scflow.metrics_log import VAL_FIELDS, MetricsLog
from scflow.runtime import Dist, as_interrupt, autocast, check_precision, cpu_seconds, setup_distributed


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


# ------------------------------------------------------------------------------------------ set-up
def one_cycle(optimizer: torch.optim.Optimizer, tc, steps: int):
    """The paper's schedule scaled to `steps`: 5% warm-up to lr, then linear anneal (no momentum cycling).

    Very short runs get a warm-up of at least 2 steps (torch's OneCycleLR needs a non-empty first phase).
    """
    total = max(int(steps), 4)
    pct = min(max(float(tc.pct_start), 2.0 / total), 0.5)
    return torch.optim.lr_scheduler.OneCycleLR(
        optimizer, max_lr=tc.lr, total_steps=total, pct_start=pct, anneal_strategy="linear", cycle_momentum=False
    )


def step_seed(seed: int, step: int, rank: int) -> int:
    return (int(seed) * 1_000_003 + int(step) * 7_919 + int(rank)) % (2**63 - 1)


def resolve_configs(opts: TrainOptions):
    """(ModelConfig, TrainConfig) of the preset with the command-line values applied."""
    from scflow.config import get_preset

    mcfg, tc = get_preset(opts.config, **opts.model_overrides)
    upd = dict(opts.overrides)
    for name, key in (
        ("steps", "steps"),
        ("batch_size", "batch_size"),
        ("seed", "seed"),
        ("checkpoint_every", "ckpt_every"),
        ("log_every", "log_every"),
    ):
        v = getattr(opts, name)
        if v is not None:
            upd[key] = v
    upd["num_workers"] = opts.workers
    tc = dataclasses.replace(tc, **upd)
    if tc.steps < 1 or tc.batch_size < 1:
        raise InputError("--steps/--batch-size", f"must be >= 1, got {tc.steps} and {tc.batch_size}")
    return mcfg, tc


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


# ------------------------------------------------------------------------------------------ set-up of a run
@dataclass
class Run:
    """What one training run holds, new or resumed (`setup_run`)."""

    opts: TrainOptions
    dist: Dist
    out_dir: Path
    mcfg: object  # ModelConfig (object_ids filled in)
    tc: object  # TrainConfig
    objects: object  # data.ObjectSet
    meshes: dict
    dataset: object  # data.CropDataset
    model: torch.nn.Module  # DDP-wrapped when world > 1
    optimizer: torch.optim.Optimizer
    scheduler: object
    scaler: torch.amp.GradScaler
    autocast: object  # () -> context manager
    start: int  # first step to run
    end: int  # one past the last step of this call (stop_after)
    resumed_from: dict | None  # the checkpoint's "extra" (time, CPU, best validation) when resuming
    meta: dict  # what every checkpoint records besides the weights

    @property
    def stem(self) -> Path:
        return self.out_dir / "last"


def setup_run(opts: TrainOptions) -> Run:
    """Configs, data, model, optimiser and schedule of a new run, or of a resumed one from RUN/last."""
    from contextlib import nullcontext

    from scflow import checkpoint as ckpt
    from scflow.data import CropDataset, build_index, build_objects, open_sources
    from scflow.model.scflow import SCFlow

    if not opts.data:
        raise InputError("--data", "give at least one BOP dataset folder")
    dist = setup_distributed(opts.device)
    out_dir = Path(opts.out)
    stem = out_dir / "last"
    mcfg, tc = resolve_configs(opts)
    resuming = opts.resume and (out_dir / "last.json").is_file()
    if (out_dir / "last.json").is_file() and not opts.resume:
        raise InputError(str(out_dir), "already holds a checkpoint (last.json): pass --resume or choose a new --out")
    doc = None
    novel = bool(opts.novel_objects)
    if resuming:
        _, doc = ckpt.read_checkpoint_json(stem)
        tc = _resume_train_config(doc, tc, opts)
        mcfg = _resume_model_config(doc, mcfg, opts, str(stem) + ".json")
        objects_ids = [int(i) for i in doc["object_ids"]]
        novel = novel or bool(doc.get("novel_objects", False))
    else:
        objects_ids = opts.objects
    if novel and not mcfg.class_agnostic:
        raise InputError(
            "--novel-objects",
            "needs a class-agnostic model (per-object pose heads cannot refine objects they were not trained on)",
        )
    # Precision is this command's choice, also on resume: it does not change what the weights mean.
    precision = check_precision(opts.precision, dist.device, allow_auto=True)
    tc = dataclasses.replace(tc, amp={"fp32": "none"}.get(precision, precision))

    datasets, sources = open_sources(opts.data, opts.split, pixel_convention=opts.pixel_convention)
    objects, meshes = build_objects(datasets, objects_ids, n_points=tc.n_points)
    mcfg = dataclasses.replace(mcfg, object_ids=tuple(objects.obj_ids))
    index = build_index(sources, objects.obj_ids, opts.min_visib)
    dataset = CropDataset(sources, index, objects, mcfg.crop_size, tc, tc.seed, augment=True, cache_mb=opts.cache_mb)

    torch.manual_seed(tc.seed)  # the initial weights are a function of the seed
    model = SCFlow(mcfg).to(dist.device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    scheduler = one_cycle(optimizer, tc, tc.steps)
    scaler = torch.amp.GradScaler("cuda", enabled=dist.device.type == "cuda" and tc.amp == "fp16")
    start = 0
    if opts.init_from and not resuming:
        init_weights_from(model, opts.init_from, mcfg)
    if resuming:
        net, _, meta = ckpt.load_checkpoint(stem, "cpu", expected_config=mcfg)
        model.load_state_dict(net.state_dict())
        d = ckpt.load_training_state(stem, optimizer, scheduler)
        start = int(meta.step)
        if d.get("extra", {}).get("grad_scaler") and scaler.is_enabled():
            scaler.load_state_dict(d["extra"]["grad_scaler"])
    if dist.world > 1:
        ids = [dist.local_rank] if dist.device.type == "cuda" else None
        model = torch.nn.parallel.DistributedDataParallel(model, device_ids=ids)

    precision = {"none": "fp32"}.get(tc.amp, tc.amp)
    autocast_ctx = nullcontext if precision == "fp32" else (lambda: autocast(dist.device, precision))
    end = tc.steps if opts.stop_after is None else min(tc.steps, start + int(opts.stop_after))
    meta = {
        "object_ids": objects.obj_ids,
        "diameters": objects.diameters,
        "symmetric": objects.symmetric,
        "train_config": dataclasses.asdict(tc),
        "novel_objects": novel,
    }
    return Run(
        opts,
        dist,
        out_dir,
        mcfg,
        tc,
        objects,
        meshes,
        dataset,
        model,
        optimizer,
        scheduler,
        scaler,
        autocast_ctx,
        start,
        end,
        (doc or {}).get("extra", {}) if resuming else None,
        meta,
    )


class Clock:
    """Wall time and training CPU time of the whole run, accumulated across resumes (so a log says what a
    model cost); validation CPU is counted apart and excluded from the training CPU."""

    def __init__(self, resumed_from: dict | None):
        prev = resumed_from or {}
        self.base_elapsed, self.base_cpu = float(prev.get("elapsed_s", 0.0)), float(prev.get("cpu_s", 0.0))
        self.val_cpu = self.val_cpu0 = float(prev.get("val_cpu_s", 0.0))
        self.t0, self.cpu0 = time.perf_counter(), cpu_seconds()

    def elapsed(self) -> float:
        return self.base_elapsed + time.perf_counter() - self.t0

    def train_cpu(self) -> float:
        return self.base_cpu + cpu_seconds() - self.cpu0 - (self.val_cpu - self.val_cpu0)


@dataclass
class Progress:
    """Where the loop is, for the interrupt handler: steps completed, inside an update, last checkpoint."""

    completed: int
    last_saved: int | None
    updating: bool = False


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


# ------------------------------------------------------------------------------------------ checkpoints, validation
class Keeper:
    """What rank 0 writes besides metrics: RUN/last (weights, optimiser, schedule, RNG-free state, time and CPU,
    best validation) on the checkpoint policy, RUN/best on a better validation, RUN/val.csv."""

    def __init__(self, run: Run, renderer, clock: Clock | None = None):
        opts = run.opts
        self.run, self.clock, self.renderer = run, clock, renderer
        self.best = (run.resumed_from or {}).get("best_val")
        self.every = run.tc.ckpt_every if run.tc.ckpt_every and run.tc.ckpt_every > 0 else None
        self.t_ckpt = time.perf_counter()
        self.heldout = self.val_log = None
        if opts.val_data and run.dist.main:
            from scflow.validate import HeldOut

            self.heldout = HeldOut(
                opts.val_data,
                opts.val_split,
                run.objects,
                run.mcfg.crop_size,
                run.tc,
                n=opts.val_n,
                min_visib=opts.min_visib,
            )
            self.val_log = MetricsLog(run.out_dir / "val.csv", run.start, VAL_FIELDS, tensorboard=False)

    def after_step(self, done: int, progress: Progress) -> None:
        """Validate every val_every steps and at the end of the schedule; checkpoint every ckpt_every steps,
        every checkpoint_minutes and at the end of this call."""
        run = self.run
        if self.heldout is not None and (done % max(run.opts.val_every, 1) == 0 or done == run.tc.steps):
            self.validate(done)
        if (
            (self.every and done % self.every == 0)
            or done == run.end
            or time.perf_counter() - self.t_ckpt > 60.0 * run.opts.checkpoint_minutes
        ):
            self.save(done)
            progress.last_saved, self.t_ckpt = done, time.perf_counter()

    def validate(self, step: int) -> None:
        from scflow import checkpoint as ckpt
        from scflow.validate import is_better

        run, clock = self.run, self.clock
        c0 = cpu_seconds()
        res = self.heldout.evaluate(
            getattr(run.model, "module", run.model), self.renderer, run.objects, run.mcfg, run.dist.device
        )
        clock.val_cpu += cpu_seconds() - c0
        row = {
            "step": step,
            "crops": step * run.tc.batch_size * run.dist.world,
            "elapsed_s": clock.elapsed(),
            "cpu_s": clock.train_cpu(),
            "val_cpu_s": clock.val_cpu,
            **res,
        }
        self.val_log.write(row)
        if is_better(res, self.best):
            self.best = {**res, "step": step}
            ckpt.save_checkpoint(
                run.out_dir / "best",
                run.model,
                run.mcfg,
                {**run.meta, "step": step},
                None,
                None,
                {"val": row, "val_data": f"{run.opts.val_data}/{run.opts.val_split}"},
            )

    def save(self, step: int) -> None:
        from scflow import checkpoint as ckpt

        run, clock = self.run, self.clock
        if not run.dist.main:
            return
        extra = {
            "grad_scaler": run.scaler.state_dict() if run.scaler.is_enabled() else None,
            "world_size": run.dist.world,
            "elapsed_s": clock.elapsed(),
            "cpu_s": clock.train_cpu(),
            "val_cpu_s": clock.val_cpu,
            "best_val": self.best,
        }
        meta = {**run.meta, "step": step}
        ckpt.save_checkpoint(run.stem, run.model, run.mcfg, meta, run.optimizer, run.scheduler, extra)
        if run.opts.snapshots:
            ckpt.save_checkpoint(run.out_dir / f"step_{step:07d}", run.model, run.mcfg, meta, None, None, extra)

    def close(self) -> None:
        if self.val_log is not None:
            self.val_log.close()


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


def _resume_train_config(doc: dict, tc, opts: TrainOptions):
    """The checkpoint's TrainConfig wins; explicit command-line values that change the run are refused."""
    from scflow.config import TrainConfig

    saved = dict(doc.get("train_config") or {})
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    old = TrainConfig(**{k: v for k, v in saved.items() if k in known})
    for name, key in (("steps", "steps"), ("batch_size", "batch_size"), ("seed", "seed")):
        v = getattr(opts, name)
        if v is not None and v != getattr(old, key):
            raise InputError(
                f"--{name.replace('_', '-')}",
                f"the checkpoint was trained with {key}={getattr(old, key)}, "
                f"got {v}; resume with the same value or start a new --out",
            )
    for key, v in opts.overrides.items():
        if key in known and _as_json(v) != _as_json(getattr(old, key)):
            raise InputError(
                f"--{key.replace('_', '-')}",
                f"the checkpoint was trained with {key}={getattr(old, key)!r}, "
                f"got {v!r}; resume with the same value or start a new --out",
            )
    keep = {"num_workers": opts.workers}
    if opts.checkpoint_every is not None:
        keep["ckpt_every"] = opts.checkpoint_every
    if opts.log_every is not None:
        keep["log_every"] = opts.log_every
    return dataclasses.replace(old, **keep)


def _as_json(v):
    """Tuples and lists compare equal after a JSON round trip (checkpoints store tuples as lists)."""
    return json.loads(json.dumps(v))


def _resume_model_config(doc: dict, mcfg, opts: TrainOptions, where: str):
    """The checkpoint's ModelConfig wins (so `--resume` need not repeat --lookup/--pose); a different
    preset or an explicit --lookup/--pose/... that differs from the checkpoint is refused."""
    from scflow.config import config_from_dict

    saved = doc["model_config"]
    if saved.get("name") != mcfg.name:
        raise InputError(
            "--config",
            f"the checkpoint was trained with the {saved.get('name')!r} preset, got "
            f"{mcfg.name!r}; resume with --config {saved.get('name')} or start a new --out",
        )
    for key, v in opts.model_overrides.items():
        if key in saved and saved[key] != _as_json(v):
            raise InputError(
                f"--{key.replace('_', '-')}",
                f"the checkpoint was trained with {key}={saved[key]!r}, "
                f"got {v!r}; resume with the same value or start a new --out",
            )
    cfg, _ = config_from_dict({"model": saved}, where=f"{where} model_config")
    return cfg

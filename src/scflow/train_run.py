"""One training run's state (`scflow.train` runs its loop): the configs and the schedule, the set-up of a new
or resumed run (`setup_run`: configs, data, model, optimiser, schedule from RUN/last), its clocks, and what rank 0
keeps on disk (`Keeper`: RUN/last, RUN/best, RUN/val.csv).

Resume: the checkpoint's configs win; explicit command-line values that would change the run are refused, so a
resumed run replays the uninterrupted one (scflow.train, "Determinism").
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from scflow.errors import InputError
from scflow.init_from import init_weights_from
from scflow.metrics_log import VAL_FIELDS, MetricsLog
from scflow.runtime import Dist, autocast, check_precision, cpu_seconds, setup_distributed

if TYPE_CHECKING:
    from scflow.train import TrainOptions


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

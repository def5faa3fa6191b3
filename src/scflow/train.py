"""The training loop (`scflow train`): AdamW + OneCycle, AMP, checkpoints, exact resume, DDP via torchrun.

Determinism: sample k of the run is a pure function of (seed, k) (scflow.data), and the global torch RNG is
reseeded from (seed, step, rank) before every step, so a run resumed from a checkpoint at step s replays
steps s, s+1, ... exactly as the uninterrupted run (on CPU, bit for bit; on CUDA up to kernel
non-determinism). Multi-process: launched by torchrun (WORLD_SIZE/RANK/LOCAL_RANK in the environment) the
loop uses DDP (nccl on GPUs, gloo on CPU); rank r draws samples (step * world + r) * B + j; only rank 0
writes checkpoints, metrics and the progress bar.
"""
from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

# TrainingError lives in errors; still importable from here
from scflow.errors import CheckpointError, InputError, TrainingError

METRIC_FIELDS = ["step", "loss", "lr", "add_mm", "add0_mm", "steps_per_s", "elapsed_s", "cpu_s"]
VAL_FIELDS = ["step", "crops", "elapsed_s", "cpu_s", "val_cpu_s"]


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
    snapshots: bool = False               # also keep step_%07d checkpoints
    workers: int = 0
    cache_mb: float = 2048.0              # decoded training images kept in memory per process (data.ImageCache)
    split: str = "train"
    device: str = "auto"
    bf16: bool = False
    amp: bool = True                      # fp16 autocast + GradScaler on CUDA (unless bf16)
    objects: list[int] | None = None
    renderer: str = "auto"
    min_visib: float = 0.2
    log_every: int | None = None
    progress: bool = True
    stop_after: int | None = None         # leave after this many steps of the schedule (tests, time slots)
    overrides: dict = field(default_factory=dict)  # TrainConfig field overrides
    model_overrides: dict = field(default_factory=dict)  # ModelConfig field overrides (lookup, pose, ...)
    init_from: str | None = None          # start from these weights (fine-tuning); a new schedule and optimiser.
    # The checkpoint may be another ablation variant of the same architecture (lookup / pose / iterations
    # may differ): a pose head missing on either side is skipped, as the authors start from RAFT weights.
    novel_objects: bool = False           # mark the (class-agnostic) checkpoint for objects it never saw
    val_data: str | None = None           # BOP dataset of the held-out validation crops (None: no validation)
    val_split: str = "val"
    val_every: int = 500                  # validate every N steps and at the end; keep `best` beside `last`
    val_n: int = 256                      # held-out crops per protocol


@dataclass
class TrainResult:
    step: int
    last_loss: float
    checkpoint: Path
    metrics: Path
    objects: list[int]
    seconds: float


# ------------------------------------------------------------------------------------------ set-up
@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup_distributed(device: str = "auto") -> Dist:
    """Read torchrun's environment; init the process group (nccl on CUDA, gloo on CPU) when world > 1."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank, local = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device not in ("cpu", "cuda") and not device.startswith("cuda:"):
        raise InputError("--device", f"must be auto, cpu or cuda, got {device!r}")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise InputError("--device", "cuda requested but torch sees no CUDA device")
    dev = torch.device(f"cuda:{local}" if device == "cuda" and world > 1 else device)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    return Dist(rank, world, local, dev)


def one_cycle(optimizer: torch.optim.Optimizer, tc, steps: int):
    """The paper's schedule scaled to `steps`: 5% warm-up to lr, then linear anneal (no momentum cycling).

    Very short runs get a warm-up of at least 2 steps (torch's OneCycleLR needs a non-empty first phase).
    """
    total = max(int(steps), 4)
    pct = min(max(float(tc.pct_start), 2.0 / total), 0.5)
    return torch.optim.lr_scheduler.OneCycleLR(optimizer, max_lr=tc.lr, total_steps=total, pct_start=pct,
                                               anneal_strategy="linear", cycle_momentum=False)


def cpu_seconds() -> float:
    """CPU time of this process (all threads: torch, llvmpipe) plus its DataLoader workers, live or ended."""
    import resource

    total = time.process_time() + resource.getrusage(resource.RUSAGE_CHILDREN).ru_utime + \
        resource.getrusage(resource.RUSAGE_CHILDREN).ru_stime
    try:
        import multiprocessing

        tick = os.sysconf("SC_CLK_TCK")
        for child in multiprocessing.active_children():
            with open(f"/proc/{child.pid}/stat") as f:
                parts = f.read().rsplit(")", 1)[1].split()
            total += (int(parts[11]) + int(parts[12])) / tick  # utime, stime
    except (OSError, ValueError, IndexError):
        pass
    return total


def step_seed(seed: int, step: int, rank: int) -> int:
    return (int(seed) * 1_000_003 + int(step) * 7_919 + int(rank)) % (2**63 - 1)


def resolve_configs(opts: TrainOptions):
    """(ModelConfig, TrainConfig) of the preset with the command-line values applied."""
    from scflow.config import get_preset

    mcfg, tc = get_preset(opts.config, **opts.model_overrides)
    upd = dict(opts.overrides)
    for name, key in (("steps", "steps"), ("batch_size", "batch_size"), ("seed", "seed"),
                      ("checkpoint_every", "ckpt_every"), ("log_every", "log_every")):
        v = getattr(opts, name)
        if v is not None:
            upd[key] = v
    if opts.bf16:
        upd["amp"] = "bf16"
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


def compute_loss(out: dict, b: dict, depth0: torch.Tensor, tc,
                 pose_loss: bool = True) -> tuple[torch.Tensor, dict[str, float]]:
    """Sequence loss of scflow.losses in float32 -> (scalar loss, {component: value}).

    pose_loss=False (the PnP variants: their poses come from OpenCV, without gradient) drops the pose term
    even when `out` holds poses (shape lookup + PnP runs PnP in training for its lookup centres)."""
    from scflow.geometry import gt_flow
    from scflow.losses import sequence_loss

    flow_gt, valid = gt_flow(depth0.float(), b["K"].float(), b["T0"].float(), b["T_gt"].float(), b["visib"])
    out32 = {k: [x.float() for x in v] if isinstance(v, list) else v for k, v in out.items()}
    if not pose_loss:
        out32["poses"] = []
    loss, parts = sequence_loss(out32, T_gt=b["T_gt"].float(), points=b["points"].float(),
                                diameter=b["diameter"].float(), symmetric=b["symmetric"], flow_gt=flow_gt,
                                flow_valid=valid, render_mask=depth0 > 0, cfg=tc)
    return loss, {k: float(v) for k, v in parts.items() if k != "total"}


@torch.no_grad()
def evaluate(model, batches: list[dict], renderer, objects, mcfg, device) -> dict[str, float]:
    """Held-out check (eval mode) over fixed batches: mean point error (ADD, mm) of the initial and the final
    pose, and the flow end-point error (px, over gt_flow's valid pixels) of zero flow and the final flow."""
    from contextlib import nullcontext

    from scflow.data import points_error
    from scflow.geometry import gt_flow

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
        f0.append(float((flow.norm(dim=1) * v).sum() / n))
        f1.append(float(((out["flows"][-1].float() - flow).norm(dim=1) * v).sum() / n))
    model.train(was)
    return {"add0_mm": float(torch.cat(e0).mean()),
            "add_mm": float(torch.cat(e1).mean()) if e1 else math.nan,
            "epe0_px": sum(f0) / len(f0), "epe_px": sum(f1) / len(f1)}


# ------------------------------------------------------------------------------------------ logging
class MetricsLog:
    """RUN/metrics.csv (rank 0): `lead` columns (METRIC_FIELDS) then, unless `fixed`, one column per further
    key of the first row (the loss components; header fixed by that row), plus TensorBoard when
    `tensorboard` and it is installed. On resume, rows past the checkpoint's step are dropped so the file
    reads as one uninterrupted run. RUN/val.csv uses it with VAL_FIELDS and no TensorBoard."""

    def __init__(self, path: Path, start_step: int, lead: list[str] = METRIC_FIELDS, fixed: bool = False,
                 tensorboard: bool = True):
        from scflow.io_utils import atomic_path

        self.path, self.fields, rows = path, None, []
        self.lead, self.fixed = list(lead), fixed
        if start_step > 0 and path.is_file():
            with open(path, newline="") as f:
                r = csv.DictReader(f)
                self.fields = r.fieldnames
                rows = [x for x in r if str(x.get("step", "")).isdigit() and int(x["step"]) <= start_step]
        with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
            if self.fields:
                w = csv.DictWriter(f, fieldnames=self.fields)
                w.writeheader()
                w.writerows(rows)
        self.f = open(path, "a", newline="")
        self.w = None if not self.fields else csv.DictWriter(self.f, fieldnames=self.fields, extrasaction="ignore")
        self.tb = None
        try:
            if tensorboard:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(path.parent / "tb"), purge_step=start_step or None)
        except Exception:  # tensorboard not installed: CSV only
            self.tb = None

    def write(self, row: dict) -> None:
        if self.w is None:
            self.fields = self.lead + ([] if self.fixed else sorted(k for k in row if k not in self.lead))
            self.w = csv.DictWriter(self.f, fieldnames=self.fields, extrasaction="ignore")
            self.w.writeheader()
        self.w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
        self.f.flush()
        if self.tb is not None:
            for k, v in row.items():
                if k != "step" and isinstance(v, (int, float)):
                    self.tb.add_scalar(k, v, int(row["step"]))

    def close(self) -> None:
        self.f.close()
        if self.tb is not None:
            self.tb.close()


# Fields that do not change the weights' shapes or meaning: an ablation variant may start from another's.
_VARIANT_FIELDS = {"name", "lookup", "pose", "iters", "pnp_reproj_px", "pnp_iters", "pnp_max_points",
                   "pnp_min_points", "detach_mask"}


def init_weights_from(model: torch.nn.Module, path: str, mcfg) -> None:
    """Copy the weights of checkpoint `path` into `model` (built from mcfg) for --init-from.

    The architectures must agree on every ModelConfig field but the variant switches (_VARIANT_FIELDS)
    and crop_size; the pose head is copied when both have one, and left at its identity initialisation
    when only the model has one (a PnP checkpoint as the start of a regressor run). Every convolution is
    resolution-free; only the pose head's first FC layer sees the crop size (it flattens the trunk's
    s x s map), and is carried over by `_resize_flat_fc`. Raises CheckpointError otherwise."""
    from scflow import checkpoint as ckpt
    from scflow.config import config_to_dict

    # Same resolution as `scflow refine --checkpoint`: a stem, a .json, a run folder or a shipped name (demo).
    net, src_cfg, _ = ckpt.load_model_for_inference(path, "cpu")
    a, b = config_to_dict(src_cfg)["model"], config_to_dict(mcfg)["model"]
    same = set(_VARIANT_FIELDS) | {"crop_size"} | ({"object_ids"} if a["class_agnostic"] and b["class_agnostic"] else set())
    diff = sorted(k for k in set(a) | set(b) if k not in same and a.get(k) != b.get(k))
    if diff:
        raise CheckpointError(str(path), f"--init-from: architecture differs from the requested one in "
                                         f"{', '.join(diff)}")
    src = {k: v for k, v in net.state_dict().items()
           if not (k.startswith("pose_head.") and model.pose_head is None)}
    own = model.state_dict()
    for k, v in list(src.items()):
        if k in own and own[k].shape != v.shape and k.startswith("pose_head.") and k.endswith("fc.0.weight"):
            src[k] = _resize_flat_fc(v, own[k].shape, mcfg.pose_conv_dim)
    missing, unexpected = model.load_state_dict(src, strict=False)
    bad = [k for k in list(missing) + list(unexpected) if not k.startswith("pose_head.")]
    if bad:
        raise CheckpointError(str(path), f"--init-from: weights do not fit ({bad[:3]})")


def _resize_flat_fc(w: torch.Tensor, shape: torch.Size, channels: int) -> torch.Tensor:
    """A Linear weight (out, C*s*s) over a flattened (C,s,s) map -> (out, C*n*n) for an n x n map.

    Each new spatial cell takes the weight of the old cell it falls in, divided by the cells per old
    cell: on a map that is constant within each old cell the layer gives the old output, so a head
    trained at one crop size starts a run at another where it left off, not from scratch."""
    out, s2, n2 = w.shape[0], w.shape[1] // channels, shape[1] // channels
    s, n = round(s2 ** 0.5), round(n2 ** 0.5)
    if s * s * channels != w.shape[1] or n * n * channels != shape[1] or out != shape[0]:
        raise CheckpointError("--init-from", f"pose head FC {tuple(w.shape)} cannot be resized to {tuple(shape)}")
    src = _nearest_source(s, n).flatten()                       # (n*n,) old cell of each new cell
    count = torch.bincount(src, minlength=s * s).to(w.dtype)    # new cells per old cell
    return (w.reshape(out, channels, s * s)[:, :, src] / count[src]).reshape(shape)


def _nearest_source(s: int, n: int) -> torch.Tensor:
    """(n,n) long: the index of the old s x s cell each new cell copies under nearest interpolation."""
    idx = torch.nn.functional.interpolate(torch.arange(s * s, dtype=torch.float32).reshape(1, 1, s, s),
                                          size=(n, n), mode="nearest")
    return idx.reshape(n, n).long()


# ------------------------------------------------------------------------------------------ the loop
def train(opts: TrainOptions) -> TrainResult:
    """Run (or resume) training as described by `opts`; returns where it stopped."""
    from contextlib import nullcontext

    from tqdm import tqdm

    from scflow import checkpoint as ckpt
    from scflow.data import CropDataset, build_index, build_objects, make_loader, open_sources, renderer_for
    from scflow.model.scflow import SCFlow
    from scflow.validate import is_better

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
        raise InputError("--novel-objects", "needs a class-agnostic model (per-object pose heads cannot "
                                            "refine objects they were not trained on)")

    datasets, sources = open_sources(opts.data, opts.split)
    objects, meshes = build_objects(datasets, objects_ids, n_points=tc.n_points)
    mcfg = dataclasses.replace(mcfg, object_ids=tuple(objects.obj_ids))
    index = build_index(sources, objects.obj_ids, opts.min_visib)
    dataset = CropDataset(sources, index, objects, mcfg.crop_size, tc, tc.seed, augment=True,
                          cache_mb=opts.cache_mb)

    torch.manual_seed(tc.seed)  # the initial weights are a function of the seed
    model = SCFlow(mcfg).to(dist.device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    scheduler = one_cycle(optimizer, tc, tc.steps)
    scaler = torch.amp.GradScaler("cuda", enabled=dist.device.type == "cuda" and opts.amp and tc.amp != "bf16")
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

    if dist.device.type == "cuda":
        dtype = torch.bfloat16 if tc.amp == "bf16" else torch.float16
        enabled = opts.amp or tc.amp == "bf16"
        autocast_ctx = (lambda: torch.autocast("cuda", dtype=dtype)) if enabled else nullcontext
    else:
        autocast_ctx = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if tc.amp == "bf16" else nullcontext

    end = tc.steps if opts.stop_after is None else min(tc.steps, start + int(opts.stop_after))
    # Workers fork when the iterator is created, i.e. here, before the renderer's lazy GL context exists.
    loader = make_loader(dataset, tc.batch_size, start, end, opts.workers, dist.rank, dist.world)
    it = iter(loader)
    renderer = renderer_for(objects, meshes, opts.renderer,
                            device=str(dist.device) if opts.renderer != "gl" else "cpu")

    meta = {"object_ids": objects.obj_ids, "diameters": objects.diameters, "symmetric": objects.symmetric,
            "train_config": dataclasses.asdict(tc), "novel_objects": novel}
    log = MetricsLog(out_dir / "metrics.csv", start) if dist.main else None
    # Time and CPU spent accumulate across resumes, so a log says what a model cost.
    prev = (doc or {}).get("extra", {}) if resuming else {}
    base_elapsed, base_cpu = float(prev.get("elapsed_s", 0.0)), float(prev.get("cpu_s", 0.0))
    val_cpu = float(prev.get("val_cpu_s", 0.0))
    best = prev.get("best_val")
    heldout = val_log = None
    if opts.val_data and dist.main:
        from scflow.validate import HeldOut

        heldout = HeldOut(opts.val_data, opts.val_split, objects, mcfg.crop_size, tc, n=opts.val_n,
                          min_visib=opts.min_visib)
        val_log = MetricsLog(out_dir / "val.csv", start, VAL_FIELDS, tensorboard=False)
    cpu0 = cpu_seconds()

    def run_cpu() -> float:  # training CPU seconds of the whole run so far (validation excluded)
        return base_cpu + cpu_seconds() - cpu0 - (val_cpu - float(prev.get("val_cpu_s", 0.0)))

    def validate(step: int) -> None:
        nonlocal val_cpu, best
        c0 = cpu_seconds()
        net = getattr(model, "module", model)
        res = heldout.evaluate(net, renderer, objects, mcfg, dist.device)
        val_cpu += cpu_seconds() - c0
        row = {"step": step, "crops": step * tc.batch_size * dist.world,
               "elapsed_s": base_elapsed + time.perf_counter() - t_start, "cpu_s": run_cpu(),
               "val_cpu_s": val_cpu, **res}
        val_log.write(row)
        if is_better(res, best):
            best = {**res, "step": step}
            ckpt.save_checkpoint(out_dir / "best", model, mcfg, {**meta, "step": step}, None, None,
                                 {"val": row, "val_data": f"{opts.val_data}/{opts.val_split}"})

    def save(step: int, extra_info: dict | None = None) -> None:
        if not dist.main:
            return
        extra = {"grad_scaler": scaler.state_dict() if scaler.is_enabled() else None,
                 "world_size": dist.world, "elapsed_s": base_elapsed + time.perf_counter() - t_start,
                 "cpu_s": run_cpu(), "val_cpu_s": val_cpu, "best_val": best, **(extra_info or {})}
        ckpt.save_checkpoint(stem, model, mcfg, {**meta, "step": step}, optimizer, scheduler, extra)
        if opts.snapshots:
            ckpt.save_checkpoint(out_dir / f"step_{step:07d}", model, mcfg, {**meta, "step": step}, None, None, extra)

    model.train()
    bar = tqdm(total=tc.steps, initial=start, desc="train", unit="step", disable=not (opts.progress and dist.main))
    t_start = t_ckpt = t_win = time.perf_counter()
    win: dict[str, float] = {}
    n_win, loss_v, completed, updating = 0, float("nan"), start, False
    ckpt_every = tc.ckpt_every if tc.ckpt_every and tc.ckpt_every > 0 else None
    last_saved = start if resuming else None
    try:
        for step in range(start, end):
            torch.manual_seed(step_seed(tc.seed, step, dist.rank))
            batch = next(it)
            if os.environ.get("SCFLOW_LOG_SAMPLES"):  # debugging/tests: which sample indices each rank drew
                _log_samples(os.environ["SCFLOW_LOG_SAMPLES"], dist.rank, step, batch["k"].tolist())
            out, _, depth0, b = forward_batch(model, batch, renderer, objects, mcfg, dist.device, autocast_ctx)
            loss, parts = compute_loss(out, b, depth0, tc, pose_loss=mcfg.pose in ("regressor", "gn"))
            bad = torch.tensor(0.0 if torch.isfinite(loss) else 1.0, device=dist.device)
            if dist.world > 1:
                torch.distributed.all_reduce(bad)
            if bad.item() > 0:
                kept = f"{stem}.json (step {last_saved})" if last_saved is not None else "none written yet"
                comp = ", ".join(f"{k}={v:.4g}" for k, v in parts.items())
                raise TrainingError(f"step {step}: loss is {float(loss.detach())} ({comp}); training stopped, "
                                    f"last good checkpoint kept: {kept}")
            optimizer.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            scaler.unscale_(optimizer)
            torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
            lr_used = scheduler.get_last_lr()[0]
            updating = True  # an interrupt from here to the end of the update leaves no consistent state
            scaler.step(optimizer)
            scaler.update()
            scheduler.step()
            completed, updating = step + 1, False
            loss_v = float(loss.detach())
            with torch.no_grad():
                from scflow.data import points_error

                add = float(points_error(out["poses"][-1], b["T_gt"], b["points"]).mean()) if out["poses"] else math.nan
                add0 = float(points_error(b["T0"], b["T_gt"], b["points"]).mean())
            for k, v in {"loss": loss_v, "add_mm": add, "add0_mm": add0, **parts}.items():
                win[k] = win.get(k, 0.0) + v
            n_win += 1
            done = step + 1
            now = time.perf_counter()
            if dist.main:
                bar.update(1)
                bar.set_postfix(loss=f"{loss_v:.3f}", add=f"{add:.1f}mm")
                if done % max(tc.log_every, 1) == 0 or done == end:
                    avg = {k: v / n_win for k, v in win.items()}
                    comps = {k: v for k, v in avg.items() if k not in ("loss", "add_mm", "add0_mm")}
                    log.write({"step": done, "loss": avg["loss"], "lr": lr_used,
                               "add_mm": avg["add_mm"], "add0_mm": avg["add0_mm"],
                               "steps_per_s": n_win / max(now - t_win, 1e-9),
                               "elapsed_s": base_elapsed + now - t_start, "cpu_s": run_cpu(), **comps})
                    win, n_win, t_win = {}, 0, now
            if heldout is not None and (done % max(opts.val_every, 1) == 0 or done == tc.steps):
                validate(done)
            if (ckpt_every and done % ckpt_every == 0) or now - t_ckpt > 60.0 * opts.checkpoint_minutes \
                    or done == end:
                save(done)
                last_saved, t_ckpt = done, time.perf_counter()
    except KeyboardInterrupt as err:
        if not updating and last_saved != completed:  # keep the progress of the interrupted run
            save(completed)
            last_saved = completed
        if dist.main:  # what to do next, printed by the CLI after "interrupted"
            err.scflow_note = (f"checkpointed at step {last_saved} ({stem}.json): rerun the same command with "
                               f"--resume" if last_saved is not None else "no checkpoint written yet")
        raise
    finally:
        bar.close()
        if log is not None:
            log.close()
        if val_log is not None:
            val_log.close()
        del it
        if dist.world > 1 and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
    return TrainResult(end, loss_v, Path(f"{stem}.json"), out_dir / "metrics.csv", objects.obj_ids,
                       time.perf_counter() - t_start)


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
            raise InputError(f"--{name.replace('_', '-')}", f"the checkpoint was trained with {key}={getattr(old, key)}, "
                                                            f"got {v}; resume with the same value or start a new --out")
    for key, v in opts.overrides.items():
        if key in known and _as_json(v) != _as_json(getattr(old, key)):
            raise InputError(f"--{key.replace('_', '-')}", f"the checkpoint was trained with {key}={getattr(old, key)!r}, "
                                                           f"got {v!r}; resume with the same value or start a new --out")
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
        raise InputError("--config", f"the checkpoint was trained with the {saved.get('name')!r} preset, got "
                                     f"{mcfg.name!r}; resume with --config {saved.get('name')} or start a new --out")
    for key, v in opts.model_overrides.items():
        if key in saved and saved[key] != _as_json(v):
            raise InputError(f"--{key.replace('_', '-')}", f"the checkpoint was trained with {key}={saved[key]!r}, "
                                                           f"got {v!r}; resume with the same value or start a new --out")
    cfg, _ = config_from_dict({"model": saved}, where=f"{where} model_config")
    return cfg

"""Flow pretraining (`scflow pretrain-flow`): our stand-in for the RAFT FlyingThings weights the authors
start SCFlow training from.

The authors initialise SCFlow from RAFT trained on generic optical flow with the free lookup. We cannot
ship those weights, so this module trains the same network (free lookup, no pose head) on cheap synthetic
image pairs whose dense flow is exact by construction, FlyingChairs-style (scflow/flow_pairs.py: textures
and foreground layers, each under its own homography); this module is the network call and the loop.

Pair k is a pure function of (seed, k) (as scflow.data.CropDataset); the loop reseeds torch before every
step (scflow.train.step_seed), so a resumed run replays the uninterrupted one. The checkpoint is an SCFlow
checkpoint without objects: `scflow train --init-from RUN/last` starts a shape-lookup / regressor run of
the same preset from it (train.init_weights_from skips the missing pose head). See docs/method.md,
"Where scflow differs from the paper" (no RAFT initialisation).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from scflow.errors import InputError, TrainingError
from scflow.flow_pairs import PairDataset, PairParams, heldout_batches


# ------------------------------------------------------------------------------------------ the network
def flow_inputs(real: torch.Tensor, crop_size: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The object inputs SCFlow.forward needs but generic flow has not -> (depth0 (B,S,S) zeros: no
    rendered surface, K (B,3,3) a crop camera, T0 (B,4,4) identity, obj_index (B,) zeros). With no surface
    the pose-induced flow is zero and the free lookup follows the network's own flow only (RAFT)."""
    B, S, dev = real.shape[0], int(crop_size), real.device
    K = torch.tensor([[float(S), 0.0, (S - 1) / 2], [0.0, float(S), (S - 1) / 2], [0.0, 0.0, 1.0]], device=dev)
    return (
        real.new_zeros(B, S, S),
        K.expand(B, 3, 3),
        torch.eye(4, device=dev).expand(B, 4, 4),
        torch.zeros(B, dtype=torch.long, device=dev),
    )


def run_flow(model, real: torch.Tensor, render: torch.Tensor) -> list[torch.Tensor]:
    """SCFlow on a pair batch (B,3,S,S) each -> its N full-resolution flows render -> real (B,2,S,S).
    Never runs PnP (there is no object)."""
    depth0, K, T0, idx = flow_inputs(real, model.cfg.crop_size)
    return model(real, render, depth0, K, T0, idx, run_pnp=False)["flows"]


def sequence_flow_loss(
    flows: list[torch.Tensor], flow_gt: torch.Tensor, valid: torch.Tensor, gamma: float
) -> torch.Tensor:
    """sum_k gamma^(N-k) flow_loss(flow_k) (losses.flow_loss: L1 over valid pixels) -> scalar."""
    from scflow.losses import flow_loss, sequence_weights

    return sum(w * flow_loss(f.float(), flow_gt, valid) for w, f in zip(sequence_weights(len(flows), gamma), flows))


def epe(flow: torch.Tensor, flow_gt: torch.Tensor, valid: torch.Tensor) -> tuple[float, int]:
    """(sum of end-point errors over valid pixels, their count): flows (B,2,S,S), valid (B,S,S)."""
    from scflow.geometry import flow_norm

    v = valid.float()
    return float((flow_norm(flow.float() - flow_gt) * v).sum()), int(v.sum())


@torch.no_grad()
def evaluate_flow(model, batches: list[dict], device="cpu") -> dict[str, float]:
    """Held-out EPE (px, over all valid pixels) of the final flow and of zero flow, in eval mode."""
    was = model.training
    model.eval()
    e1 = e0 = n = 0
    for b in batches:
        real, render, fgt, valid = (b[k].to(device) for k in ("real", "render", "flow", "valid"))
        s1, c = epe(run_flow(model, real, render)[-1], fgt, valid)
        s0, _ = epe(torch.zeros_like(fgt), fgt, valid)
        e1, e0, n = e1 + s1, e0 + s0, n + c
    model.train(was)
    return {"epe_px": e1 / max(n, 1), "epe0_px": e0 / max(n, 1)}


# ------------------------------------------------------------------------------------------ the loop
PRETRAIN_FIELDS = [
    "step",
    "loss",
    "epe",
    "epe0",
    "lr",
    "steps_per_s",
    "pairs_per_s",
    "elapsed_s",
    "cpu_s",
    "val_epe",
    "val_epe0",
]
KIND = "flow-pretraining"
# Peak learning rates that differ from the preset's (RAFT's FlyingChairs 4e-4). The tiny network learns
# flow from scratch only with a large one: on pure translations (batch 8, constant lr) 200 steps at 1e-3
# left its EPE within 2% of zero flow's, at 4e-3 it fell by 25%.
PRETRAIN_LR = {"tiny": 4e-3}


@dataclass
class PretrainOptions:
    """Everything `scflow pretrain-flow` accepts; None means "the preset's value"."""

    out: str
    config: str = "tiny"
    steps: int | None = None
    batch_size: int | None = None
    lr: float | None = None
    resume: bool = False
    seed: int | None = None
    backgrounds: str | None = None  # folder of background images (default: procedural textures)
    objects_from: str | None = None  # BOP models folder whose meshes appear as foreground layers
    renderer: str = "auto"
    workers: int = 0
    device: str = "cpu"
    checkpoint_minutes: float = 5.0
    checkpoint_every: int | None = None
    log_every: int | None = None
    val_every: int = 500  # held-out EPE every N steps and at the end (a metrics row each)
    val_n: int = 64  # held-out pairs (0: none)
    stop_after: int | None = None  # leave after this many steps of the schedule (tests, time slots)
    progress: bool = True
    params: PairParams | None = None


@dataclass
class PretrainResult:
    step: int
    last_loss: float  # nan when no step ran (a finished run resumed)
    checkpoint: Path
    metrics: Path
    seconds: float
    val: dict | None


def _check_options(opts: PretrainOptions) -> None:
    for name in ("steps", "batch_size"):
        v = getattr(opts, name)
        if v is not None and v < 1:
            raise InputError(f"--{name.replace('_', '-')}", f"must be >= 1, got {v}")
    if opts.lr is not None and not (math.isfinite(opts.lr) and opts.lr > 0):
        raise InputError("--lr", f"must be a positive number, got {opts.lr}")
    if opts.workers < 0 or opts.val_n < 0 or opts.val_every < 1:
        raise InputError("--workers/--val-n/--val-every", "workers and val-n must be >= 0, val-every >= 1")
    for name in ("backgrounds", "objects_from"):
        v = getattr(opts, name)
        if v is not None and not Path(v).is_dir():
            raise InputError(str(v), f"--{name.replace('_', '-')} folder does not exist")


def _configs(opts: PretrainOptions, doc: dict | None):
    """(ModelConfig with lookup=free, pose=pnp; TrainConfig; data settings) of a new run, or the
    checkpoint's on resume, where explicit values that would change the run are refused."""
    from scflow.config import TrainConfig, config_from_dict, get_preset
    from scflow.train_run import _as_json

    if doc is None:
        mcfg, tc = get_preset(opts.config, lookup="free", pose="pnp")
        tc = dataclasses.replace(tc, lr=PRETRAIN_LR.get(opts.config, tc.lr))
        upd = {
            k: v
            for k, v in (
                ("steps", opts.steps),
                ("batch_size", opts.batch_size),
                ("seed", opts.seed),
                ("lr", opts.lr),
                ("log_every", opts.log_every),
                ("ckpt_every", opts.checkpoint_every),
            )
            if v is not None
        }
        tc = dataclasses.replace(tc, num_workers=opts.workers, **upd)
        data = {
            "kind": KIND,
            "pairs": dataclasses.asdict(opts.params or PairParams()),
            "backgrounds": None if opts.backgrounds is None else str(Path(opts.backgrounds).resolve()),
            "objects_from": None if opts.objects_from is None else str(Path(opts.objects_from).resolve()),
        }
        return mcfg, tc, data
    where = str(Path(opts.out) / "last.json")
    extra = doc.get("extra") or {}
    if extra.get("kind") != KIND:
        raise InputError(where, "is not a flow-pretraining checkpoint (written by scflow train?)")
    saved = doc["model_config"]
    if saved.get("name") != opts.config:
        raise InputError(
            "--config",
            f"the checkpoint was pretrained with the {saved.get('name')!r} preset, "
            f"got {opts.config!r}; resume with --config {saved.get('name')}",
        )
    mcfg, _ = config_from_dict({"model": saved}, where=f"{where} model_config")
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    tc = TrainConfig(**{k: v for k, v in (doc.get("train_config") or {}).items() if k in known})
    for name, key in (("steps", "steps"), ("batch_size", "batch_size"), ("seed", "seed"), ("lr", "lr")):
        v = getattr(opts, name)
        if v is not None and v != getattr(tc, key):
            raise InputError(
                f"--{name.replace('_', '-')}",
                f"the checkpoint was pretrained with {key}={getattr(tc, key)}, got {v}; resume with the same value",
            )
    data = {k: extra.get(k) for k in ("kind", "pairs", "backgrounds", "objects_from")}
    if opts.params is not None and _as_json(dataclasses.asdict(opts.params)) != _as_json(data["pairs"]):
        raise InputError(
            "PretrainOptions.params",
            "differ from the checkpoint's pair settings; resume with the same (or none) or start a new --out",
        )
    for name in ("backgrounds", "objects_from"):
        v = getattr(opts, name)
        if v is not None and str(Path(v).resolve()) != data[name]:
            was = data[name] or f"no --{name.replace('_', '-')}"
            raise InputError(
                f"--{name.replace('_', '-')}",
                f"the checkpoint was pretrained with {was}, got {v}; resume with the same folder or start a new --out",
            )
    keep = {"num_workers": opts.workers}
    if opts.checkpoint_every is not None:
        keep["ckpt_every"] = opts.checkpoint_every
    if opts.log_every is not None:
        keep["log_every"] = opts.log_every
    return mcfg, dataclasses.replace(tc, **keep), data


def pretrain(opts: PretrainOptions) -> PretrainResult:
    """Run (or resume) flow pretraining as described by `opts`; returns where it stopped."""
    from tqdm import tqdm

    from scflow import checkpoint as ckpt
    from scflow.data import make_loader
    from scflow.model.scflow import SCFlow
    from scflow.runtime import as_interrupt, cpu_seconds, resolve_device
    from scflow.train_run import one_cycle, step_seed

    _check_options(opts)
    device = resolve_device(opts.device)
    out_dir = Path(opts.out)
    stem = out_dir / "last"
    has_ckpt = (out_dir / "last.json").is_file()
    if has_ckpt and not opts.resume:
        raise InputError(str(out_dir), "already holds a checkpoint (last.json): pass --resume or choose a new --out")
    doc = ckpt.read_checkpoint_json(stem)[1] if has_ckpt else None
    mcfg, tc, data = _configs(opts, doc)
    params = PairParams(**data["pairs"])
    dataset = PairDataset(
        mcfg.crop_size, tc.seed, params, data["backgrounds"], data["objects_from"], renderer=opts.renderer
    )

    torch.manual_seed(tc.seed)  # the initial weights are a function of the seed
    model = SCFlow(mcfg).to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    scheduler = one_cycle(optimizer, tc, tc.steps)
    start = 0
    if doc is not None:
        net, _, meta = ckpt.load_checkpoint(stem, "cpu", expected_config=mcfg)
        model.load_state_dict(net.state_dict())
        ckpt.load_training_state(stem, optimizer, scheduler)
        start = int(meta.step)
    end = tc.steps if opts.stop_after is None else min(tc.steps, start + int(opts.stop_after))
    # Workers fork here, before any renderer context exists in this process.
    it = iter(make_loader(dataset, tc.batch_size, start, end, opts.workers))
    val_batches = []
    if opts.val_n > 0:
        held = PairDataset(
            mcfg.crop_size,
            tc.seed,
            params,
            data["backgrounds"],
            data["objects_from"],
            heldout=True,
            renderer=opts.renderer,
        )
        val_batches = heldout_batches(held, opts.val_n, min(tc.batch_size, 16))

    meta = {"object_ids": [], "diameters": [], "symmetric": [], "train_config": dataclasses.asdict(tc)}
    log = _metrics_log(out_dir / "metrics.csv", start)
    prev = (doc or {}).get("extra", {})
    base_elapsed, base_cpu = float(prev.get("elapsed_s", 0.0)), float(prev.get("cpu_s", 0.0))
    val_cpu = 0.0  # validation CPU of this session: not a cost of the weights
    val = prev.get("val")
    cpu0 = cpu_seconds()

    def run_cpu() -> float:
        return base_cpu + cpu_seconds() - cpu0 - val_cpu

    def save(step: int) -> None:
        extra = {**data, "elapsed_s": base_elapsed + time.perf_counter() - t_start, "cpu_s": run_cpu(), "val": val}
        ckpt.save_checkpoint(stem, model, mcfg, {**meta, "step": step}, optimizer, scheduler, extra)

    model.train()
    bar = tqdm(total=tc.steps, initial=start, desc="pretrain-flow", unit="step", disable=not opts.progress)
    t_start = t_ckpt = t_win = time.perf_counter()
    win = {"loss": 0.0, "e1": 0.0, "e0": 0.0, "n": 0}
    n_win, loss_v, completed, updating = 0, float("nan"), start, False
    last_saved = start if doc is not None else None
    ckpt_every = tc.ckpt_every if tc.ckpt_every and tc.ckpt_every > 0 else None
    try:
        for step in range(start, end):
            torch.manual_seed(step_seed(tc.seed, step, 0))
            b = next(it)
            real, render, fgt, valid = (b[k].to(device) for k in ("real", "render", "flow", "valid"))
            flows = run_flow(model, real, render)
            loss = sequence_flow_loss(flows, fgt, valid, tc.gamma)
            if not torch.isfinite(loss):
                kept = f"{stem}.json (step {last_saved})" if last_saved is not None else "none written yet"
                raise TrainingError(
                    f"step {step}: flow loss is {float(loss.detach())}; pretraining stopped, "
                    f"last good checkpoint kept: {kept}"
                )
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
            lr_used = scheduler.get_last_lr()[0]
            updating = True  # an interrupt from here to the end of the update leaves no consistent state
            optimizer.step()
            scheduler.step()
            completed, updating = step + 1, False
            loss_v = float(loss.detach())
            with torch.no_grad():
                s1, n = epe(flows[-1].detach(), fgt, valid)
                s0, _ = epe(torch.zeros_like(fgt), fgt, valid)
            win["loss"] += loss_v
            win["e1"] += s1
            win["e0"] += s0
            win["n"] += n
            n_win += 1
            done = step + 1
            bar.update(1)
            bar.set_postfix(loss=f"{loss_v:.3f}", epe=f"{s1 / max(n, 1):.2f}px")
            now = time.perf_counter()
            val_due = bool(val_batches) and (done % opts.val_every == 0 or done == end)
            if done % max(tc.log_every, 1) == 0 or done == end or val_due:
                row = {
                    "step": done,
                    "loss": win["loss"] / n_win,
                    "epe": win["e1"] / max(win["n"], 1),
                    "epe0": win["e0"] / max(win["n"], 1),
                    "lr": lr_used,
                    "steps_per_s": n_win / max(now - t_win, 1e-9),
                    "pairs_per_s": n_win * tc.batch_size / max(now - t_win, 1e-9),
                }
                if val_due:
                    c0 = cpu_seconds()
                    res = evaluate_flow(model, val_batches, device)
                    val_cpu += cpu_seconds() - c0
                    val = {**res, "step": done}
                    row.update(val_epe=res["epe_px"], val_epe0=res["epe0_px"])
                row.update(elapsed_s=base_elapsed + time.perf_counter() - t_start, cpu_s=run_cpu())
                log.write(row)
                win, n_win, t_win = {"loss": 0.0, "e1": 0.0, "e0": 0.0, "n": 0}, 0, time.perf_counter()
            if (ckpt_every and done % ckpt_every == 0) or now - t_ckpt > 60.0 * opts.checkpoint_minutes or done == end:
                save(done)
                last_saved, t_ckpt = done, time.perf_counter()
    except (KeyboardInterrupt, SystemError) as caught:
        err = as_interrupt(caught)
        if err is None:
            raise
        if not updating and last_saved != completed:  # keep the progress of the interrupted run
            save(completed)
        if err is caught:
            raise
        raise err from None
    finally:
        bar.close()
        log.close()
        del it
    return PretrainResult(
        end, loss_v, Path(f"{stem}.json"), out_dir / "metrics.csv", time.perf_counter() - t_start, val
    )


def _metrics_log(path: Path, start: int):
    """scflow.metrics_log.MetricsLog (same resume rule: rows past the checkpoint are dropped) with exactly the
    columns PRETRAIN_FIELDS, so rows without a validation share the header of rows with one."""
    from scflow.metrics_log import MetricsLog

    return MetricsLog(path, start, PRETRAIN_FIELDS, fixed=True)

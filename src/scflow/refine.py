"""Test-time refinement with a trained SCFlow checkpoint (docs/method.md, "Test-time refinement").

`Refiner.refine` takes images, intrinsics, object ids and initial poses of many instances (from one or many
images), checks every instance (unusable ones pass through unchanged with a reason), and refines the rest
in chunks: crop 1.1x around the projected model points, render every instance of the chunk in one renderer
call at crop size with the crop K, run the network, and repeat `cycles` times from the refined pose.
`scflow.refine_bop.refine_estimates` does the same for BOP19 `PoseEstimate` rows of a BOP split (the `scflow
refine` command); `scflow.instances` holds the checks.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np
import torch
from torch import Tensor

from scflow.errors import CheckpointError, InputError, ScflowError
from scflow.instances import MIN_DEPTH_MM, MIN_VISIBLE_AREA_PX, instance_problems
from scflow.refine_bop import refine_estimates
from scflow.runtime import autocast, check_precision, resolve_device

# instance_problems and refine_estimates live in their own files (instances.py, refine_bop.py) and stay
# importable from here, where the library's users and older scripts import them.
__all__ = [
    "Refiner",
    "RefineResult",
    "chunk_size",
    "flow_confidence",
    "default_cycles",
    "instance_problems",
    "refine_estimates",
    "MIN_DEPTH_MM",
    "MIN_VISIBLE_AREA_PX",
    "DIAMETER_TOLERANCE",
]

# A trained object id whose mesh diameter differs from the checkpoint's record by more than this fraction
# is probably another object given the same id (Refiner.check_objects warns).
DIAMETER_TOLERANCE = 0.05


@dataclass
class RefineResult:
    """Output of `Refiner.refine` for N instances (all tensors on CPU).

    poses (N,4,4) float64: refined poses (after the polish when the Refiner has one), the input pose
    unchanged where `usable` is False;
    iter_poses: iters*cycles tensors (N,4,4), the network's pose after each iteration (cycle-major);
    confidence (N,) float in [0,1] of the network's last pose (0 for passed-through instances); usable (N,) bool;
    reasons: None or a one-line reason for each passed-through instance;
    instance_time (N,) seconds: each instance's share of its chunk's wall time (sums to the total);
    timings: seconds per stage: "setup" (first use of an object: mesh loading, renderer upload; not in
    instance_time), "check" (input conversion and checks), "crop", "render", "network", "polish", "total".
    """

    poses: Tensor
    iter_poses: list[Tensor]
    confidence: Tensor
    usable: Tensor
    reasons: list[str | None]
    instance_time: Tensor
    timings: dict[str, float] = field(default_factory=dict)


def chunk_size(batch_size: int, crop_size: int, memory_budget_mb: float | None = None) -> int:
    """Instances per network call: `batch_size`, lowered to fit `memory_budget_mb` when given.

    The estimate is dominated by the all-pairs correlation pyramid, (S/8)^4 floats times 4/3 for the
    levels, plus about 2 kB of feature/activation memory per crop pixel (inference, no autograd)."""
    if batch_size < 1:
        raise InputError("batch_size", f"must be >= 1, got {batch_size}")
    if memory_budget_mb is None:
        return batch_size
    n8 = (crop_size / 8) ** 2
    per_instance = 4 * n8 * n8 * 4 / 3 + 2048 * crop_size**2
    return max(1, min(batch_size, int(memory_budget_mb * 2**20 // per_instance)))


def flow_confidence(
    flow: Tensor, mask: Tensor | None, depth0: Tensor, K: Tensor, T0: Tensor, T: Tensor, tau_px: float = 2.0
) -> Tensor:
    """Confidence (B,) in [0,1] of a refined pose from the last network outputs of a cycle.

    flow (B,2,S,S): the network's final flow from the render at T0 to the real crop; mask (B,1,S,S) its
    visibility in [0,1] (or None); depth0 (B,S,S), K (B,3,3) crop K, T0/T (B,4,4) cycle start / final pose.
    confidence = mean visibility over the rendered object * exp(-r / tau_px), where r is the visibility-
    weighted mean distance between the network flow and the flow the final pose induces: a pose that
    explains the predicted matches, on a mostly visible object, scores high."""
    from scflow.geometry import flow_between_poses, flow_norm

    fg = depth0 > 0
    n_fg = fg.flatten(1).sum(1).clamp_min(1)
    if mask is None:
        vis = fg.float()
    else:
        vis = mask[:, 0].float().clamp(0, 1) * fg
    induced, _ = flow_between_poses(depth0.float(), K.float(), T0.float(), T.float())
    resid = flow_norm(flow.float() - induced)
    w = vis.flatten(1)
    r = (resid.flatten(1) * w).sum(1) / w.sum(1).clamp_min(1e-6)
    conf = w.sum(1) / n_fg * torch.exp(-r / tau_px)
    return torch.where(fg.flatten(1).any(1), conf, torch.zeros_like(conf)).clamp(0, 1)


def _as_image(img) -> Tensor:
    """(H,W,3) uint8 / float numpy or (3,H,W) float tensor in [0,1] -> (3,H,W) float32 tensor."""
    if isinstance(img, Tensor):
        t = img.float()
        if t.ndim == 3 and t.shape[0] != 3 and t.shape[-1] == 3:
            t = t.permute(2, 0, 1)
        if img.dtype == torch.uint8:
            t = t / 255.0
        return t
    a = np.asarray(img)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise InputError("image", f"expected an (H,W,3) RGB image, got shape {a.shape}")
    t = torch.from_numpy(np.ascontiguousarray(a[..., :3])).permute(2, 0, 1).float()
    return t / 255.0 if a.dtype == np.uint8 else t


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def default_cycles(meta) -> int:
    """The refinement cycles a checkpoint recommends (meta.extra["inference"]["cycles"], written at export
    from measured held-out accuracy), else 1."""
    from scflow.checkpoint import inference_record

    c = inference_record(meta).get("cycles", 1)
    return int(c) if isinstance(c, int) and c >= 1 else 1


class Refiner:
    """Refine batches of object instances with one SCFlow model.

    model / model_cfg / meta as returned by `checkpoint.load_model_for_inference`; meshes: {obj_id: Mesh}
    or a BOP `models/` folder (meshes loaded on first use). iters defaults to the model config's; cycles
    re-render at the refined pose and run again (default: the checkpoint's recommended number,
    `default_cycles`); batch_size / memory_budget_mb bound the instances per
    network call (on CUDA an out-of-memory chunk is split in halves and retried). precision: "fp32",
    "bf16" (CPU with AMX/AVX512-BF16, or CUDA) or "fp16" (CUDA only) autocast of the network (pose
    geometry stays float32); channels_last: NHWC convolutions (often faster on CPU with oneDNN).
    compile: torch.compile the recurrent update block, the part run `iters` times (end to end 1.13-1.26x
    on the cpu preset on a 2-core CPU, benchmarks/results/speed_compile.md; the first call of each new
    batch shape pays a compile of seconds). Needs a C++ toolchain on CPU (Triton on CUDA): if
    compiling fails the Refiner warns once and stays eager.
    polish: "none" | "dis" (learning-free DIS + RANSAC-PnP rounds from the network's pose under the light
    fitted to the image, scflow.polish);
    default: the checkpoint's recommendation (`polish.default_mode`), else "none".
    """

    def __init__(
        self,
        model,
        model_cfg,
        meta,
        meshes: Mapping | str | os.PathLike,
        device="auto",
        renderer=None,
        iters: int | None = None,
        cycles: int | None = None,
        batch_size: int = 16,
        memory_budget_mb: float | None = None,
        crop_scale: float = 1.1,
        n_points: int = 1000,
        name: str = "checkpoint",
        precision: str = "fp32",
        channels_last: bool = False,
        compile: bool = False,
        polish: str | None = None,
    ):
        from scflow import polish as polish_stage

        self.device = resolve_device(device)
        self.precision = check_precision(precision, self.device)
        self.channels_last = bool(channels_last)
        self.model = model.to(self.device).eval()
        if self.channels_last:
            self.model = self.model.to(memory_format=torch.channels_last)
        # The update block's forward is compiled in place (its parameters and state_dict stay as they are).
        self._compiled = False
        if compile:
            upd = self.model.update
            upd.forward = torch.compile(upd.forward)
            self._compiled = True
        self.cfg = model_cfg
        self.meta = meta
        self.name = name
        self.iters = int(iters if iters is not None else getattr(model_cfg, "iters", 8))
        self.cycles = int(cycles if cycles is not None else default_cycles(meta))
        if self.iters < 1 or self.cycles < 1:
            raise InputError("iters/cycles", f"must be >= 1, got iters={self.iters}, cycles={self.cycles}")
        self.crop_size = int(getattr(model_cfg, "crop_size", 256))
        self.batch_size = chunk_size(batch_size, self.crop_size, memory_budget_mb)
        self.crop_scale = float(crop_scale)
        self.polish = polish_stage.check_mode(polish if polish is not None else polish_stage.default_mode(meta))
        self._polisher = None
        self.n_points = int(n_points)
        self._meshes = meshes if isinstance(meshes, Mapping) else None
        self._models_dir = None if isinstance(meshes, Mapping) else Path(meshes)
        self._loaded: dict[int, object] = {}
        self._points: dict[int, Tensor] = {}
        self._renderer = renderer
        self._registered: set[int] = set()
        self._diameter_checked: set[int] = set()

    @classmethod
    def from_checkpoint(cls, checkpoint: str | os.PathLike = "demo", meshes=None, device="auto", **kw) -> "Refiner":
        """Load `checkpoint` (a path or a shipped name such as 'demo'). meshes default to the demo models
        for the demo checkpoint."""
        from scflow.checkpoint import load_model_for_inference

        dev = resolve_device(device)
        model, model_cfg, meta = load_model_for_inference(checkpoint, dev)
        if meshes is None:
            if str(checkpoint) != "demo":
                raise InputError("meshes", "pass the meshes or a BOP models folder to refine with")
            from scflow.assets import demo_models_dir

            meshes = demo_models_dir()
        return cls(model, model_cfg, meta, meshes, device=dev, name=str(checkpoint), **kw)

    # ------------------------------------------------------------------------------------ objects
    @property
    def object_ids(self) -> list[int]:
        """Objects the checkpoint was trained on (meta.object_ids, else the model config's)."""
        ids = self.meta.get("object_ids") if self.meta is not None else None
        return [int(i) for i in (ids or getattr(self.cfg, "object_ids", ()) or ())]

    @property
    def class_agnostic(self) -> bool:
        return bool(getattr(self.cfg, "class_agnostic", False))

    @property
    def novel_objects(self) -> bool:
        """True when the checkpoint refines objects it was not trained on: every class-agnostic checkpoint
        (one pose-head slot shared by all objects, so nothing in it depends on the object id). A per-class
        checkpoint has one slot per trained object and refuses other ids. (CheckpointMeta.novel_objects,
        set by `scflow train --novel-objects`, is only a record now: class-agnostic is enough.)"""
        return self.class_agnostic

    def trained_diameters(self) -> dict[int, float]:
        """{obj_id: diameter mm} recorded in the checkpoint for the objects it was trained on ({} if none)."""
        ids = self.meta.get("object_ids") if self.meta is not None else None
        diams = self.meta.get("diameters") if self.meta is not None else None
        if not ids or not diams or len(ids) != len(diams):
            return {}
        return {int(o): float(d) for o, d in zip(ids, diams)}

    def check_objects(self, obj_ids: Sequence[int], warn: Callable[[str], None] | None = None) -> list[int]:
        """Check that this checkpoint can refine obj_ids; -> the ids it was not trained on (refined as
        novel objects by a class-agnostic checkpoint).

        A per-class checkpoint raises CheckpointError naming ids it was not trained on. An id the checkpoint
        was trained on whose mesh diameter differs by more than DIAMETER_TOLERANCE from the recorded one
        (probably another object that reuses the id) is reported through `warn` (default: warnings.warn),
        once per object and Refiner."""
        ids = sorted({int(o) for o in obj_ids})
        known = set(self.object_ids)
        novel = [o for o in ids if o not in known]
        if novel and not self.novel_objects:
            raise CheckpointError(
                self.name,
                f"not trained on object(s) {novel} (trained on {sorted(known)}); "
                "it is a per-class checkpoint (one pose head per trained object), which "
                "cannot refine other objects: use a checkpoint trained on them, or a "
                "class-agnostic one (such as the shipped demo refiner), which accepts any id",
            )
        recorded = self.trained_diameters()
        for o in ids:
            if o in self._diameter_checked or o not in recorded:
                continue
            self._diameter_checked.add(o)
            d_ckpt, d_mesh = recorded[o], float(self.mesh(o).diameter)
            if d_ckpt > 0 and abs(d_mesh - d_ckpt) > DIAMETER_TOLERANCE * d_ckpt:
                then = (
                    "as a class-agnostic checkpoint it still refines it, as a novel object"
                    if self.class_agnostic
                    else "its per-class pose head for this id learned that other object, so expect poor poses"
                )
                msg = (
                    f"warning: obj {o}: the mesh given has diameter {d_mesh:.1f} mm but checkpoint {self.name} "
                    f"was trained on an obj {o} of diameter {d_ckpt:.1f} mm "
                    f"({100 * (d_mesh / d_ckpt - 1):+.0f}%): probably another object with the same id; {then}"
                )
                if warn is None:
                    import warnings

                    warnings.warn(msg, stacklevel=2)
                else:
                    warn(msg)
        return novel

    def obj_index(self, obj_ids: Sequence[int]) -> Tensor:
        """(N,) long slot of each object in the model's head (0 for class-agnostic models)."""
        if self.class_agnostic:
            return torch.zeros(len(obj_ids), dtype=torch.long)
        return torch.tensor([self.cfg.object_index(int(o)) for o in obj_ids], dtype=torch.long)

    def mesh(self, obj_id: int):
        obj_id = int(obj_id)
        if obj_id not in self._loaded:
            if self._meshes is not None:
                if obj_id not in self._meshes:
                    raise InputError("meshes", f"no mesh given for obj_id {obj_id}")
                self._loaded[obj_id] = self._meshes[obj_id]
            else:
                from scflow.bop.models import model_path
                from scflow.mesh import load_mesh

                self._loaded[obj_id] = load_mesh(model_path(self._models_dir, obj_id))
        return self._loaded[obj_id]

    def points(self, obj_id: int) -> Tensor:
        """(P,3) float32 model points whose projected box defines the crop."""
        if obj_id not in self._points:
            self._points[obj_id] = torch.from_numpy(self.mesh(obj_id).sample_points(self.n_points, seed=0))
        return self._points[obj_id]

    @property
    def renderer(self):
        if self._renderer is None:
            from scflow.render import create_renderer

            self._renderer = create_renderer("auto", device=str(self.device))
        return self._renderer

    def prepare(self, obj_ids: Sequence[int]) -> None:
        """Load the meshes and crop points of obj_ids and add them to the renderer (`refine` does this
        as needed; call it first to keep one-time set-up out of the first refinement's timings)."""
        for o in sorted(set(int(i) for i in obj_ids) - self._registered):
            self.points(o)
            self.renderer.add_mesh(o, self.mesh(o))
            self._registered.add(o)

    # ------------------------------------------------------------------------------------ refinement
    def refine(
        self,
        images,
        K,
        obj_ids: Sequence[int],
        poses,
        image_index: Sequence[int] | None = None,
        iters: int | None = None,
        cycles: int | None = None,
    ) -> RefineResult:
        """Refine N instances.

        images: one image or a list of I images ((H,W,3) uint8 numpy or (3,H,W) float tensors in [0,1],
        sizes may differ) or an (I,3,H,W) tensor; K: (3,3) or (I,3,3) per image; obj_ids: N ints;
        poses: (N,4,4) initial model->camera poses (mm); image_index: N indices into images (default all 0).
        """
        t_start = time.perf_counter()
        timings = {"setup": 0.0, "check": 0.0, "crop": 0.0, "render": 0.0, "network": 0.0, "polish": 0.0}
        iters = int(iters or self.iters)
        cycles = int(cycles or self.cycles)
        imgs = [_as_image(images)] if _is_single_image(images) else [_as_image(im) for im in images]
        Ki = torch.as_tensor(np.asarray(K, dtype=np.float64) if not isinstance(K, Tensor) else K).double()
        Ki = Ki.reshape(-1, 3, 3)
        T_in = torch.as_tensor(np.asarray(poses, dtype=np.float64) if not isinstance(poses, Tensor) else poses)
        T_in = T_in.double().reshape(-1, 4, 4).cpu()
        N = T_in.shape[0]
        obj_ids = [int(o) for o in obj_ids]
        idx = torch.zeros(N, dtype=torch.long) if image_index is None else torch.as_tensor(image_index).long()
        if len(obj_ids) != N or idx.numel() != N:
            raise InputError("refine", f"{N} poses but {len(obj_ids)} obj_ids and {idx.numel()} image indices")
        if N and (idx.min() < 0 or idx.max() >= len(imgs)):
            raise InputError("refine", f"image_index out of range for {len(imgs)} image(s)")
        if Ki.shape[0] == 1 and len(imgs) > 1:
            Ki = Ki.expand(len(imgs), 3, 3)
        if Ki.shape[0] != len(imgs):
            raise InputError("refine", f"{Ki.shape[0]} intrinsics for {len(imgs)} images")
        self.check_objects(obj_ids)
        t_setup = time.perf_counter()
        self.prepare(obj_ids)  # once per object and Refiner: not part of any image's time
        timings["setup"] = time.perf_counter() - t_setup

        hw = torch.tensor([[im.shape[1], im.shape[2]] for im in imgs], dtype=torch.long)
        pts = torch.stack([self.points(o) for o in obj_ids]) if N else torch.zeros(0, self.n_points, 3)
        reasons = instance_problems(pts, T_in, Ki[idx], hw[idx])
        usable = torch.tensor([r is None for r in reasons], dtype=torch.bool)
        timings["check"] = time.perf_counter() - t_start - timings["setup"]

        out = T_in.clone()
        iter_poses = [T_in.clone() for _ in range(iters * cycles)]
        conf = torch.zeros(N, dtype=torch.float64)
        inst_time = torch.zeros(N, dtype=torch.float64)
        todo = usable.nonzero()[:, 0].tolist()
        dev_imgs: dict[int, Tensor] = {}
        pos, size = 0, self.batch_size
        while pos < len(todo):
            sel = todo[pos : pos + size]
            t0 = time.perf_counter()
            try:
                res = self._refine_chunk(sel, imgs, dev_imgs, Ki, idx, obj_ids, T_in, pts, iters, cycles, timings)
            except torch.cuda.OutOfMemoryError:
                if size == 1:
                    raise
                torch.cuda.empty_cache()
                size = max(1, size // 2)
                continue
            poses_c, iters_c, conf_c = res
            poses_c = _orthonormalize(poses_c)
            dt = time.perf_counter() - t0
            sel_t = torch.tensor(sel)
            out[sel_t] = poses_c
            for k in range(iters * cycles):
                iter_poses[k][sel_t] = iters_c[k]
            conf[sel_t] = conf_c.double()
            inst_time[sel_t] = dt / len(sel)
            pos += len(sel)
        if self.polish == "dis" and todo:
            t0 = time.perf_counter()
            out = self._polish(imgs, Ki, obj_ids, out, idx, todo)
            dt = time.perf_counter() - t0
            timings["polish"] = dt
            inst_time[torch.tensor(todo)] += dt / len(todo)
        # Checking is spread over all instances, passed-through ones included.
        if N:
            inst_time += timings["check"] / N
        timings["total"] = time.perf_counter() - t_start
        return RefineResult(out, iter_poses, conf.float(), usable, reasons, inst_time, timings)

    def _refine_chunk(self, sel, imgs, dev_imgs, Ki, idx, obj_ids, T_in, pts, iters, cycles, timings):
        """Run `cycles` x (crop, one batched render, network) on the instances `sel` -> (poses (b,4,4)
        float64 CPU, iters*cycles per-iteration poses, confidence (b,))."""
        from scflow.crop import crop_images, crop_transform

        dev, S = self.device, self.crop_size
        sel_t = torch.tensor(sel)
        T = T_in[sel_t].to(dev, torch.float32)
        K = Ki[idx[sel_t]].to(dev, torch.float32)
        P = pts[sel_t].to(dev)
        ids = [obj_ids[i] for i in sel]
        oidx = self.obj_index(ids).to(dev)
        im_of = idx[sel_t].tolist()
        per_iter: list[Tensor] = []
        conf = torch.zeros(len(sel))
        for _ in range(cycles):
            _sync(dev)
            t0 = time.perf_counter()
            ct = crop_transform(P, T, K, S, scale=self.crop_scale)
            real = torch.empty(len(sel), 3, S, S, device=dev)
            for im in sorted(set(im_of)):
                rows = [j for j, m in enumerate(im_of) if m == im]
                if im not in dev_imgs:
                    dev_imgs[im] = imgs[im].to(dev)
                src = dev_imgs[im][None].expand(len(rows), -1, -1, -1)
                real[rows] = crop_images(src, ct.M[rows], S, pad=0.5)
            _sync(dev)
            t1 = time.perf_counter()
            ren = self.renderer.render(ids, T, ct.K_crop, (S, S), xyz=False)
            rgb = ren.rgb.to(dev).permute(0, 3, 1, 2).contiguous().float()
            depth = ren.depth.to(dev).float()
            if self.channels_last:
                real = real.contiguous(memory_format=torch.channels_last)
                rgb = rgb.contiguous(memory_format=torch.channels_last)
            _sync(dev)
            t2 = time.perf_counter()
            o = self._network(real, rgb, depth, ct.K_crop, T, oidx, iters)
            poses = [p.float() for p in o["poses"]][-iters:]
            # A diverged item (non-finite pose) keeps the cycle's start pose, with confidence 0.
            bad = ~torch.isfinite(poses[-1]).flatten(1).all(1)
            poses = [torch.where(bad[:, None, None], T, p) for p in poses]
            mask = (o.get("masks") or [None])[-1]  # visibility probabilities
            conf = flow_confidence(o["flows"][-1], mask, depth, ct.K_crop, T, poses[-1])
            conf = torch.where(bad, torch.zeros_like(conf), conf).cpu()
            _sync(dev)
            t3 = time.perf_counter()
            timings["crop"] += t1 - t0
            timings["render"] += t2 - t1
            timings["network"] += t3 - t2
            per_iter += [p.detach().double().cpu() for p in poses]
            T = poses[-1].detach().float()
        return per_iter[-1], per_iter, conf

    def _polish(self, imgs, Ki, obj_ids, poses, idx, live) -> Tensor:
        """The DIS + PnP polish (scflow.polish) on the CPU copies of the images -> (N,4,4) float64."""
        if self._polisher is None:
            from scflow.polish import Polisher

            self._polisher = Polisher(self.renderer, self.points)
        return self._polisher(imgs, Ki, obj_ids, poses, idx, live)

    def _network(self, real, rgb, depth, K, T, oidx, iters):
        """The model call; a compiled update block that cannot be built here falls back to eager once."""

        def call():
            with torch.inference_mode(), autocast(real.device, self.precision):
                return self.model(real, rgb, depth, K, T, oidx, iters=iters, return_flows="last")

        try:
            return call()
        except ScflowError:
            raise
        except Exception as err:  # noqa: BLE001 - inductor/toolchain errors have no common type
            if not self._compiled:
                raise
            import warnings

            first = (str(err).splitlines() or [""])[0][:160]
            warnings.warn(
                f"torch.compile is not usable here ({type(err).__name__}: {first}); refining eagerly",
                RuntimeWarning,
                stacklevel=3,
            )
            del self.model.update.forward  # back to the class's eager forward
            self._compiled = False
            return call()


def _orthonormalize(T: Tensor) -> Tensor:
    """Nearest rotation (SVD, float64) of each R in T (B,4,4): float32 network updates drift by ~1e-6."""
    U, _, Vh = torch.linalg.svd(T[:, :3, :3])
    d = torch.det(U @ Vh)
    U = torch.cat([U[..., :2], U[..., 2:] * d[:, None, None]], -1)
    out = T.clone()
    out[:, :3, :3] = U @ Vh
    return out


def _is_single_image(images) -> bool:
    if isinstance(images, Tensor):
        return images.ndim == 3
    if isinstance(images, np.ndarray):
        return images.ndim in (2, 3) and images.dtype != object
    return False

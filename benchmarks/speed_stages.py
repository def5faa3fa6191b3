"""Pieces of benchmarks/speed.py: the synthetic scene, the models (SCFlow and the PFA baseline), timing
helpers, the per-stage profile of one forward pass, and the naive references that the optimisation
table compares against (per-instance rendering, per-sample / per-iteration correlation, per-pixel lookup).

The per-stage profile runs `SCFlow.forward` itself with a device synchronisation around each stage
(forward hooks on its modules, timed wrappers on its stage methods and its pose step, `stage_timers`); its
final pose is compared with an untimed forward so that a wrapper that changed the result would show.
"""

from __future__ import annotations

import dataclasses
import math
import statistics
import time
from collections import defaultdict
from contextlib import contextmanager

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from scflow.config import ModelConfig, get_preset
from scflow.model.corr import _window, correlation_pyramid
from scflow.model.pose_step import Iterate
from scflow.model.scflow import SCFlow

IMAGE_HW = (480, 640)
K_IMAGE = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
PER_IMAGE = 4  # instances per image (a 2x2 grid of objects)
BASE_INSTANCES = 32  # distinct instances; larger requests tile them


def sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def measure(fn, dev: torch.device, warmup: int, repeats: int, max_s: float) -> dict:
    """Median wall time of fn() over `repeats` synchronised runs after `warmup` runs. Runs stop early
    once `max_s` seconds are spent (at least one timed run): big configurations on a small CPU get
    fewer runs, and the count is reported."""
    t_start = time.perf_counter()
    for _ in range(warmup):
        fn()
        sync(dev)
        if time.perf_counter() - t_start > max_s / 2:
            break
    times, outs = [], []
    t_start = time.perf_counter()
    while len(times) < max(1, repeats):
        sync(dev)
        t0 = time.perf_counter()
        outs.append(fn())
        sync(dev)
        times.append(time.perf_counter() - t0)
        if time.perf_counter() - t_start + statistics.median(times) > max_s:
            break
    return {"median_s": statistics.median(times), "runs": len(times), "times_s": times, "outs": outs}


# ------------------------------------------------------------------------------------------ models


def model_config(preset: str, method: str) -> ModelConfig:
    """The preset's SCFlow config, or the PFA baseline on the same trunk: free lookup (the network's
    own flow), RANSAC-PnP (EPnP, 3 px, 100 iterations, <= 1000 points) and 12 iterations."""
    cfg, _ = get_preset(preset)
    if method == "pfa":
        cfg = dataclasses.replace(
            cfg, lookup="free", pose="pnp", iters=12, pnp_reproj_px=3.0, pnp_iters=100, pnp_max_points=1000
        )
    return cfg


class PFAOnce(nn.Module):
    """PFA at test time as its authors run it: `iters` free-lookup flow iterations, then ONE RANSAC-PnP
    on the final flow (SCFlow.forward with pose="pnp" would solve PnP after every iteration, which is
    not how the baseline is deployed). Every iteration's pose is that final pose (PFA has no others)."""

    def __init__(self, net: SCFlow):
        super().__init__()
        self.net, self.cfg = net, net.cfg
        self.step = net.pose_step  # model/pose_step.PnPStep (pose="pnp"), kept apart from the loop's timers

    def forward(self, real, render, depth0, K, T0, obj_index, iters=None, return_flows=True):
        # the free lookup accumulates its full-resolution flow, so "last" costs what True does
        o = self.net(real, render, depth0, K, T0, obj_index, iters=iters, run_pnp=False, return_flows=return_flows)
        frame = self.net.geometry(depth0.float(), K.float(), T0.float(), obj_index)
        masks = o.get("masks") or [None]
        it = Iterate(None, None, None, None, flow_full=o["flows"][-1].float(), mask_full=masks[-1])
        T = self.pnp(frame, it, T0.float())
        o["poses"] = [T] * (self.cfg.iters if iters is None else int(iters))
        return o

    def pnp(self, frame, it, T):
        return self.step(frame, it, T)


def build(preset: str, method: str, dev: torch.device, seed: int = 0) -> tuple[nn.Module, ModelConfig]:
    """Random-weight model (speed does not depend on the weights) in eval mode on `dev`."""
    torch.manual_seed(seed)
    cfg = model_config(preset, method)
    net = SCFlow(cfg)
    with torch.no_grad():  # the pose head starts at the identity update: let poses move as trained ones do
        if net.pose_head is not None:
            for p in net.pose_head.parameters():
                p.add_(1e-3 * torch.randn_like(p))
    model = PFAOnce(net) if method == "pfa" else net
    return model.to(dev).eval(), cfg


# ------------------------------------------------------------------------------------------ scene


@dataclasses.dataclass
class Scene:
    """images (I,3,H,W) float [0,1] CPU, K (3,3), obj_ids, poses (N,4,4) initial, image_index (N,)."""

    images: Tensor
    K: np.ndarray
    obj_ids: list
    poses: np.ndarray
    image_index: np.ndarray

    def take(self, n: int) -> tuple[list, np.ndarray, list, np.ndarray, np.ndarray]:
        """The first n instances (tiling the base ones) -> refine() arguments."""
        idx = np.arange(n) % len(self.obj_ids)
        used = sorted(set(self.image_index[idx].tolist()))
        remap = {im: j for j, im in enumerate(used)}
        imgs = [self.images[i] for i in used]
        return (
            imgs,
            self.K,
            [self.obj_ids[i] for i in idx],
            self.poses[idx],
            np.array([remap[int(i)] for i in self.image_index[idx]]),
        )


def make_scene(renderer, obj_ids: list, n: int = BASE_INSTANCES, seed: int = 0) -> Scene:
    """n instances, PER_IMAGE per 640x480 image (2x2 grid at 600-700 mm, random rotations, grey
    background, composited by depth); initial poses = ground truth rotated by 10 deg about a random axis
    and shifted by (5, -5, 20) mm, a typical coarse-estimate error."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    ids = [obj_ids[i % len(obj_ids)] for i in range(n)]
    R = Rotation.random(n, random_state=seed).as_matrix()
    slots = np.array([[-90, -70, 600], [90, -70, 650], [-90, 70, 700], [90, 70, 620]], float)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3], T[:, :3, 3] = R, slots[np.arange(n) % PER_IMAGE]
    H, W = IMAGE_HW
    Kt = torch.tensor(K_IMAGE, dtype=torch.float32).expand(n, 3, 3)
    out = renderer.render(ids, torch.tensor(T, dtype=torch.float32), Kt, (H, W))
    rgb, depth = out.rgb.cpu(), out.depth.cpu()
    n_img = math.ceil(n / PER_IMAGE)
    images = torch.full((n_img, H, W, 3), 0.5)
    zbuf = torch.full((n_img, H, W), float("inf"))
    for i in range(n):
        m = (depth[i] > 0) & (depth[i] < zbuf[i // PER_IMAGE])
        images[i // PER_IMAGE][m] = rgb[i][m]
        zbuf[i // PER_IMAGE][m] = depth[i][m]
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    dR = Rotation.from_rotvec(axis * math.radians(10.0)).as_matrix()
    T0 = T.copy()
    T0[:, :3, :3] = dR @ T[:, :3, :3]
    T0[:, :3, 3] += (5.0, -5.0, 20.0)
    return Scene(images.permute(0, 3, 1, 2).contiguous(), K_IMAGE, ids, T0, np.arange(n) // PER_IMAGE)


def network_inputs(refiner, scene: Scene, n: int, tm=None):
    """Crop + batched render exactly as Refiner._refine_chunk does -> (real, render, depth0, K_crop, T0,
    obj_index) on the refiner's device, plus (ids, K_crop) for the render comparison."""
    from scflow.crop import crop_images, crop_transform

    tm = tm or StageTimer(refiner.device)
    dev, S = refiner.device, refiner.crop_size
    imgs, K, ids, T0, im_idx = scene.take(n)
    refiner.prepare(ids)
    T = torch.tensor(T0, dtype=torch.float32, device=dev)
    Kt = torch.tensor(K, dtype=torch.float32, device=dev).expand(n, 3, 3)
    P = torch.stack([refiner.points(o) for o in ids]).to(dev)
    dev_imgs = [im.to(dev) for im in imgs]

    def crop():
        ct = crop_transform(P, T, Kt, S, scale=refiner.crop_scale)
        real = torch.empty(n, 3, S, S, device=dev)
        for im in sorted(set(im_idx.tolist())):
            rows = np.nonzero(im_idx == im)[0].tolist()
            real[rows] = crop_images(dev_imgs[im][None].expand(len(rows), -1, -1, -1), ct.M[rows], S, pad=0.5)
        return ct, real

    ct, real = tm("crop", crop)

    def render():
        ren = refiner.renderer.render(ids, T, ct.K_crop, (S, S))
        return ren.rgb.to(dev).permute(0, 3, 1, 2).contiguous().float(), ren.depth.to(dev).float()

    rgb, depth = tm("render", render)
    oidx = refiner.obj_index(ids).to(dev)
    return (real, rgb, depth, ct.K_crop, T, oidx), (ids, T, ct.K_crop)


# ------------------------------------------------------------------------------------------ stages


class StageTimer:
    """tm(name, fn) runs fn between two device synchronisations and adds its wall time to tm.t[name]."""

    def __init__(self, dev: torch.device):
        self.dev, self.t, self._t0 = dev, defaultdict(float), {}

    def start(self, name: str) -> None:
        sync(self.dev)
        self._t0[name] = time.perf_counter()

    def stop(self, name: str) -> None:
        sync(self.dev)
        self.t[name] += time.perf_counter() - self._t0.pop(name)

    def __call__(self, name: str, fn):
        sync(self.dev)
        t0 = time.perf_counter()
        out = fn()
        sync(self.dev)
        self.t[name] += time.perf_counter() - t0
        return out


@contextmanager
def stage_timers(net: SCFlow, tm: StageTimer):
    """Time SCFlow.forward's own stages while inside: forward hooks on its modules (fnet, cnet, update) and
    timed wrappers on its stage methods and pose step (correlation, lookup, geometry, upsample,
    pose_head = the pose step of any mode, pose_flow), so the profile runs the model's loop, not a copy."""
    hooks = []
    for name, mod in (("fnet", net.fnet), ("cnet", net.cnet), ("update", net.update)):
        hooks.append(mod.register_forward_pre_hook(lambda m, a, n=name: tm.start(n)))
        hooks.append(mod.register_forward_hook(lambda m, a, o, n=name: tm.stop(n)))

    def timed(name, fn):
        return lambda *a, **k: tm(name, lambda: fn(*a, **k))

    class TimedCorr:  # the pyramid's lookups count as "lookup"
        def __init__(self, corr):
            self.corr = corr

        def __call__(self, coords):
            return tm("lookup", lambda: self.corr(coords))

    class TimedStep:
        def __init__(self, step):
            self.step, self.needs_full_flow = step, step.needs_full_flow

        def start(self, frame):
            return tm("geometry", lambda: self.step.start(frame))

        def __call__(self, frame, it, T):
            return tm("pose_head", lambda: self.step(frame, it, T))

    correlation = net.correlation
    patched = {
        "correlation": lambda *a: TimedCorr(tm("correlation", lambda: correlation(*a))),
        "geometry": timed("geometry", net.geometry),
        "_upsample": timed("upsample", net._upsample),
        "pose_flow": timed("pose_flow", net.pose_flow),
        "pose_step": TimedStep(net.pose_step),
    }
    saved_step = net.pose_step
    try:
        for k, v in patched.items():
            setattr(net, k, v)
        yield
    finally:
        for h in hooks:
            h.remove()
        for k in patched:
            if k != "pose_step":
                delattr(net, k)  # back to the class's methods
        net.pose_step = saved_step


@torch.inference_mode()
def profile_forward(model: nn.Module, inp: tuple, tm: StageTimer, iters: int | None = None) -> Tensor:
    """SCFlow.forward (or PFAOnce.forward) with its stages timed (stage_timers) -> final pose (B,4,4).
    Stages: fnet, cnet, correlation (all-pairs + pyramid), geometry (object coordinates), then per
    iteration lookup, update (motion encoder + GRU + flow/mask heads), upsample (full-resolution flow and
    mask), pose_head (the pose step) and pose_flow (pose-induced flows); PnP once at the end for PFA.
    Called as the Refiner calls the network (return_flows="last"). The mask's full-resolution sigmoid
    and the loop's bookkeeping are not in any stage."""
    net = model.net if isinstance(model, PFAOnce) else model
    with stage_timers(net, tm):
        if isinstance(model, PFAOnce):
            pnp = model.pnp
            model.pnp = lambda *a: tm("pnp", lambda: pnp(*a))
            try:
                out = model(*inp, iters=iters, return_flows="last")
            finally:
                del model.pnp
        else:
            out = model(*inp, iters=iters, return_flows="last")
    return out["poses"][-1]


PER_ITERATION = ("lookup", "update", "upsample", "pose_head", "pose_flow")


# ------------------------------------------------------------------------------------------ naive references


def naive_correlation(f1: Tensor, f2: Tensor, levels: int, iters: int) -> list:
    """The unoptimised correlation: one matmul per sample, and the pyramid rebuilt every iteration."""
    B, C, h, w = f1.shape
    pyr = None
    for _ in range(iters):
        per = [(f1[b].flatten(1).t() @ f2[b].flatten(1)) / math.sqrt(C) for b in range(B)]
        pyr = correlation_pyramid(torch.cat(per).reshape(B * h * w, 1, h, w), levels)
    return pyr


def naive_lookup(pyramid: list, coords: Tensor, radius: int, max_pixels: int) -> tuple[Tensor, int]:
    """The lookup with a Python loop over source pixels (and levels), for the first `max_pixels` pixels
    of the flattened (B*h*w) grid -> ((n, levels*(2r+1)^2), n). Same maths as lookup_correlation."""
    B, _, h, w = coords.shape
    centre = coords.permute(0, 2, 3, 1).reshape(-1, 1, 1, 2)
    win = _window(radius, coords.device, coords.dtype)
    n = min(max_pixels, centre.shape[0])
    rows = []
    for p in range(n):
        vals = []
        for lvl, corr in enumerate(pyramid):
            Hl, Wl = corr.shape[-2:]
            scale = 2.0 / torch.tensor([Wl, Hl], device=coords.device, dtype=coords.dtype)
            grid = (centre[p : p + 1] + 0.5) * (scale / 2**lvl) - 1.0 + win * scale
            vals.append(
                F.grid_sample(
                    corr[p : p + 1], grid, mode="bilinear", padding_mode="zeros", align_corners=False
                ).reshape(-1)
            )
        rows.append(torch.cat(vals))
    return torch.stack(rows), n

"""Pieces of benchmarks/speed.py: the synthetic scene, the models (SCFlow and the PFA baseline), timing
helpers, the per-stage profile of one forward pass, and the naive references that the optimisation
table compares against (per-instance rendering, per-sample / per-iteration correlation, per-pixel lookup).

The per-stage profile calls the model's own sub-modules (fnet, cnet, CorrBlock, update block, pose head,
PnP) in the order of `SCFlow.forward`, with a device synchronisation around each stage; its final pose
is compared with the model's forward output so that a drift between the two shows up in the results.
"""
from __future__ import annotations

import dataclasses
import math
import statistics
import time
from collections import defaultdict

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from scflow.config import ModelConfig, get_preset
from scflow.geometry import apply_pose_update, depth_to_object_points, pixel_grid, pose_induced_flow
from scflow.model.corr import CorrBlock, _window, correlation_pyramid
from scflow.model.pnp import pnp_poses
from scflow.model.scflow import SCFlow, cell_centre_points, low_res_pose_flow
from scflow.model.update import upsample_bilinear

IMAGE_HW = (480, 640)
K_IMAGE = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
PER_IMAGE = 4          # instances per image (a 2x2 grid of objects)
BASE_INSTANCES = 32    # distinct instances; larger requests tile them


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
        cfg = dataclasses.replace(cfg, lookup="free", pose="pnp", iters=12, pnp_reproj_px=3.0,
                                  pnp_iters=100, pnp_max_points=1000)
    return cfg


def pnp_step(net: SCFlow, flow_full: Tensor, mask_full: Tensor | None, X: Tensor, fg: Tensor, K: Tensor,
             T: Tensor) -> Tensor:
    """One RANSAC-PnP on the full-resolution flow, on the pixels the mask head calls visible when there
    are enough of them (as SCFlow.forward selects them)."""
    sel = fg
    if mask_full is not None:
        vis = fg & (mask_full[:, 0] > 0.5)
        enough = vis.flatten(1).sum(1) >= net.cfg.pnp_min_points
        sel = torch.where(enough[:, None, None], vis, fg)
    return pnp_poses(flow_full.float(), X, sel, K, T, net.pnp_params)[0]


class PFAOnce(nn.Module):
    """PFA at test time as its authors run it: `iters` free-lookup flow iterations, then ONE RANSAC-PnP
    on the final flow (SCFlow.forward with pose="pnp" would solve PnP after every iteration, which is
    not how the baseline is deployed). Every iteration's pose is that final pose (PFA has no others)."""

    def __init__(self, net: SCFlow):
        super().__init__()
        self.net, self.cfg = net, net.cfg

    def forward(self, real, render, depth0, K, T0, obj_index, iters=None, return_flows=True):
        # the free lookup accumulates its full-resolution flow, so "last" costs what True does
        o = self.net(real, render, depth0, K, T0, obj_index, iters=iters, run_pnp=False,
                     return_flows=return_flows)
        X = depth_to_object_points(depth0.float(), K.float(), T0.float())
        masks = o.get("masks") or [None]
        T = pnp_step(self.net, o["flows"][-1], masks[-1], X, depth0 > 0, K.float(), T0.float())
        o["poses"] = [T] * (self.cfg.iters if iters is None else int(iters))
        return o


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
        return (imgs, self.K, [self.obj_ids[i] for i in idx], self.poses[idx],
                np.array([remap[int(i)] for i in self.image_index[idx]]))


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
        self.dev, self.t = dev, defaultdict(float)

    def __call__(self, name: str, fn):
        sync(self.dev)
        t0 = time.perf_counter()
        out = fn()
        sync(self.dev)
        self.t[name] += time.perf_counter() - t0
        return out


@torch.inference_mode()
def profile_forward(model: nn.Module, inp: tuple, tm: StageTimer, iters: int | None = None) -> Tensor:
    """SCFlow.forward (or PFAOnce.forward) stage by stage -> final pose (B,4,4). Stages: fnet, cnet,
    correlation (all-pairs + pyramid), geometry (object coordinates), then per iteration lookup, update
    (motion encoder + GRU + flow/mask heads), upsample (full-resolution flow and mask), pose_head
    (regressor + pose update) and pose_flow (pose-induced flows); PnP once at the end for PFA.
    Mirrors the Refiner's call (return_flows="last"): with the shape lookup the full-resolution flow, mask
    and pose-induced flow are made only where the model makes them (for the last iteration); the free
    lookup accumulates its full-resolution flow every iteration."""
    net = model.net if isinstance(model, PFAOnce) else model
    cfg = net.cfg
    iters = cfg.iters if iters is None else iters
    real, render, depth0, K, T0, oidx = inp
    B, S = real.shape[0], cfg.crop_size
    hs = S // 8
    f_render, f_real = tm("fnet", lambda: net.fnet(torch.cat([render, real], 0))).chunk(2, 0)
    ctx = tm("cnet", lambda: net.cnet(render))
    h, c = torch.tanh(ctx[:, :cfg.hidden_dim]), torch.relu(ctx[:, cfg.hidden_dim:])
    corr = tm("correlation", lambda: CorrBlock(f_render, f_real, cfg.corr_levels, cfg.corr_radius))

    def geometry():
        fg = depth0 > 0
        X = depth_to_object_points(depth0, K, T0)
        return (X, fg, *cell_centre_points(X, fg))

    X, fg, Xc, vc, uvc = tm("geometry", geometry)
    coords0 = pixel_grid(hs, hs, real.device, real.dtype).permute(2, 0, 1)[None]
    pif_full, pif = real.new_zeros(B, 2, S, S), real.new_zeros(B, 2, hs, hs)
    flow, flow_full, mask_full, T = real.new_zeros(B, 2, hs, hs), pif_full, None, T0
    only_last = cfg.lookup == "shape" and net.pose_head is not None  # as SCFlow.forward(return_flows="last")
    for k in range(iters):
        look, look_full = (pif, pif_full) if cfg.lookup == "shape" else (flow, flow_full)
        corr_feat = tm("lookup", lambda: corr(coords0 + look))
        h, delta, mlog, up = tm("update", lambda: net.update(h, c, corr_feat, look))
        flow = look + delta

        def upsample():
            mf = None if mlog is None else torch.sigmoid(upsample_bilinear(mlog, scale_values=False))
            return net._upsample(look_full, delta, up), mf

        if not only_last or k == iters - 1:
            flow_full, mask_full = tm("upsample", upsample)
        if net.pose_head is not None:
            def head():
                m = None if mlog is None else torch.sigmoid(mlog)
                rot6d, d = net.pose_head(h, flow - pif, m, oidx)
                return apply_pose_update(T, rot6d, d, detach_z=cfg.detach_z)

            T = tm("pose_head", head)
            need_full = not only_last or k + 1 == iters - 1
            pif, pif_full = tm("pose_flow", lambda: (low_res_pose_flow(Xc, vc, uvc, K, T, hs),
                                                     pose_induced_flow(X, fg, K, T) if need_full else pif_full))
    if net.pose_head is None:
        T = tm("pnp", lambda: pnp_step(net, flow_full, mask_full, X, fg, K, T0))
    return T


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
            grid = (centre[p:p + 1] + 0.5) * (scale / 2 ** lvl) - 1.0 + win * scale
            vals.append(F.grid_sample(corr[p:p + 1], grid, mode="bilinear", padding_mode="zeros",
                                      align_corners=False).reshape(-1))
        rows.append(torch.cat(vals))
    return torch.stack(rows), n


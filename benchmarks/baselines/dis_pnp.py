"""Learning-free baseline, "PFA with a classical flow": render, OpenCV DIS flow, RANSAC-PnP, repeat.

For each instance and iteration: a square crop around the object's projected box at the current pose
(`--crop-scale` x the box, resized to `--crop-size`^2, intrinsics K_crop = M @ K from scflow.crop), the
object rendered there with scflow's GL renderer, OpenCV DIS optical flow (MEDIUM preset) from the grey
render to the grey real crop, the render's silhouette pixels back-projected to model points
(geometry.depth_to_object_points) and matched to render pixel + flow, mapped back to full-image pixels,
then cv2.solvePnPRansac (SOLVEPNP_ITERATIVE, useExtrinsicGuess from the current pose, 3 px, full K).
Instances with too few correspondences or inliers (or an unusable pose) keep their pose. No training,
no learned weights: what a refiner has to beat.

The flow input (variant `robust`, the default; `plain` switches it off): DIS on a render over black
against a photo aligns the render's black silhouette edge, an edge the photo does not have. Measured at
the GT pose on the shipped demo split (48 instances): `plain` gives a mean flow of (-3.0, +1.1) crop px
and a median -5.8% apparent scale change, so PnP pushes objects away (median 13 mm). Pasting the render
over the real crop, blurring it by about the camera's blur, normalising local contrast (the render's
shading is not the photo's) and a forward-backward check bring that to -0.35% and 1.2 mm. These settings
were chosen on the shipped demo split (scflow.assets.demo_dataset_dir), not on the benchmark split.

    # refine one init CSV (e.g. from `scflow perturb`), writes a BOP19 CSV (time = seconds per image)
    python benchmarks/baselines/dis_pnp.py refine DATASET --split test --init init.csv --out refined.csv
    # the benchmark: perturb (both protocols, seed 123), refine (both variants), score initial and refined
    python benchmarks/baselines/dis_pnp.py evaluate [--data /work/data/demo_synth] [--split test]

`evaluate` writes benchmarks/baselines/results.json and results.md (CSVs and reports under --work).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import torch

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
DEFAULT_DATA = "/work/data/demo_synth"
PROTOCOL_NAMES = ("detector", "paper")


@dataclass
class Params:
    """Baseline settings.

    iters: render-flow-PnP rounds. crop_size / crop_scale: the square crop (px) and its side over the
    projected box's. PnP: reproj_px threshold, ransac_iters, at most max_points random correspondences,
    at least min_points correspondences and inliers. Flow input (see flow_pair): background "real" pastes
    the render over the real crop ("black" leaves it on black), render_blur_px (image px) blurs the render
    like a camera, lcn_sigma / lcn_floor the local contrast normalisation (0 = off), fb_px the
    forward-backward check (0 = off). seed: correspondence subsampling."""

    iters: int = 3
    crop_size: int = 256
    crop_scale: float = 1.2
    reproj_px: float = 3.0
    ransac_iters: int = 100
    max_points: int = 2000
    min_points: int = 20
    background: str = "real"
    render_blur_px: float = 1.0
    lcn_sigma: float = 8.0
    lcn_floor: float = 12.0
    fb_px: float = 2.0
    seed: int = 0


def to_grey(rgb: np.ndarray) -> np.ndarray:
    """(H,W,3) float RGB in [0,1] -> (H,W) uint8 grey (what DIS takes)."""
    u8 = np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)
    return cv2.cvtColor(u8, cv2.COLOR_RGB2GRAY)


def local_contrast(grey: np.ndarray, sigma: float, floor: float = 4.0) -> np.ndarray:
    """(H,W) uint8 -> (H,W) uint8 locally normalised ((x - local mean) / local std, Gaussian window
    `sigma` px); sigma <= 0 returns the input."""
    if sigma <= 0:
        return grey
    x = grey.astype(np.float32)
    mu = cv2.GaussianBlur(x, (0, 0), sigma)
    sd = np.sqrt(cv2.GaussianBlur((x - mu) ** 2, (0, 0), sigma)) + floor  # flat areas (noise only) stay flat
    return np.clip((x - mu) / sd * 40.0 + 128.0, 0, 255).astype(np.uint8)


def flow_pair(
    render_rgb: np.ndarray, mask: np.ndarray, real_rgb: np.ndarray, params: Params, crop_px_per_image_px: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """The two grey (S,S) uint8 images DIS sees: the render (blurred by params.render_blur_px image px,
    i.e. that times crop_px_per_image_px crop px; pasted over the real crop with background="real", else
    on black) and the real crop, both locally contrast-normalised when params.lcn_sigma > 0. Why each
    step: the module docstring (a render's sharp edges, black background and shading bias DIS)."""
    if params.render_blur_px > 0:
        render_rgb = cv2.GaussianBlur(
            np.ascontiguousarray(render_rgb), (0, 0), params.render_blur_px * crop_px_per_image_px
        )
    ren, real = to_grey(render_rgb), to_grey(real_rgb)
    if params.background == "real":
        ren = np.where(mask, ren, real)
    return (
        local_contrast(ren, params.lcn_sigma, params.lcn_floor),
        local_contrast(real, params.lcn_sigma, params.lcn_floor),
    )


def fb_consistent(fwd: np.ndarray, bwd: np.ndarray, tol: float) -> np.ndarray:
    """Forward-backward check: fwd (S,S,2) a -> b, bwd (S,S,2) b -> a -> (S,S) bool, True where going
    there and back lands within tol px of the start (|fwd(p) + bwd(p + fwd(p))| <= tol)."""
    S0, S1 = fwd.shape[:2]
    gx, gy = np.meshgrid(np.arange(S1, dtype=np.float32), np.arange(S0, dtype=np.float32))
    back = cv2.remap(
        bwd,
        gx + fwd[..., 0],
        gy + fwd[..., 1],
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=(1e4, 1e4),
    )
    return np.linalg.norm(fwd + back, axis=2) <= tol


def flow_correspondences(
    flow: np.ndarray, X: np.ndarray, mask: np.ndarray, M: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """flow (S,S,2) render -> real crop (DIS: render(v,u) ~ real(v + dv, u + du)), X (S,S,3) model points
    of the render, mask (S,S) bool silhouette, M (3,3) image px -> crop px
    -> (points3d (n,3) model mm, points2d (n,2) full-image px), float64."""
    vv, uu = np.nonzero(mask)
    # Crop pixel (v, u) sits at crop coordinate (u, v) (pixel centres at integers); its match is + flow.
    uv_crop = np.stack([uu + flow[vv, uu, 0], vv + flow[vv, uu, 1]], 1).astype(np.float64)
    Minv = np.linalg.inv(M.astype(np.float64))
    uv_img = uv_crop @ Minv[:2, :2].T + Minv[:2, 2]  # M is affine (crop.box_to_matrix)
    keep = np.isfinite(uv_img).all(1)
    return X[vv, uu].astype(np.float64)[keep], uv_img[keep]


def pnp_refine(
    p3: np.ndarray, p2: np.ndarray, K: np.ndarray, T: np.ndarray, params: Params, rng: np.random.Generator
) -> tuple[np.ndarray | None, int]:
    """RANSAC-PnP (iterative, started at T (4,4)) on (n,3) model mm / (n,2) image px with the full K
    -> (new pose (4,4) float64 or None, inlier count). None for too few points or inliers, an OpenCV
    failure, a non-finite pose or one behind the camera."""
    n = len(p3)
    if n < params.min_points:
        return None, 0
    if n > params.max_points:
        sel = rng.choice(n, params.max_points, replace=False)
        p3, p2 = p3[sel], p2[sel]
    rvec0, _ = cv2.Rodrigues(np.ascontiguousarray(T[:3, :3], dtype=np.float64))
    tvec0 = np.ascontiguousarray(T[:3, 3], dtype=np.float64).reshape(3, 1)
    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            np.ascontiguousarray(p3),
            np.ascontiguousarray(p2),
            np.asarray(K, np.float64),
            None,
            rvec0.copy(),
            tvec0.copy(),
            useExtrinsicGuess=True,
            iterationsCount=params.ransac_iters,
            reprojectionError=params.reproj_px,
            confidence=0.99,
            flags=cv2.SOLVEPNP_ITERATIVE,
        )
    except cv2.error:
        return None, 0
    n_in = 0 if inl is None else len(inl)
    if not ok or n_in < params.min_points:
        return None, n_in
    R, _ = cv2.Rodrigues(rvec)
    t = tvec.reshape(3)
    if not (np.isfinite(R).all() and np.isfinite(t).all()) or t[2] <= 0:
        return None, n_in
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R, t
    return out, n_in


class DisPnP:
    """The baseline on one renderer: `refine_image(image, K, obj_ids, T)` refines an image's instances."""

    def __init__(self, models_dir: str | os.PathLike, params: Params | None = None, backend: str = "gl"):
        from scflow.render import create_renderer

        self.params = params or Params()
        self.models_dir = Path(models_dir)
        self.renderer = create_renderer(backend, device="cpu")
        self.dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
        self.rng = np.random.default_rng(self.params.seed)
        self._points: dict[int, torch.Tensor] = {}

    def prepare(self, obj_ids) -> None:
        """Load meshes and their crop points (1000 surface samples, as the Refiner) once per object."""
        from scflow.bop.models import model_path
        from scflow.mesh import load_mesh

        for o in sorted({int(i) for i in obj_ids} - set(self._points)):
            mesh = load_mesh(model_path(self.models_dir, o))
            self.renderer.add_mesh(o, mesh)
            self._points[o] = torch.from_numpy(mesh.sample_points(1000, seed=0))

    def refine_image(
        self, image: np.ndarray, K: np.ndarray, obj_ids: list[int], T0: np.ndarray
    ) -> tuple[np.ndarray, list[str | None], list[int]]:
        """image (H,W,3) uint8, K (3,3), N obj_ids, T0 (N,4,4) mm -> (poses (N,4,4) float64, reason per
        instance it was passed through unchanged or None, PnP updates accepted per instance)."""
        from scflow.crop import crop_images, crop_transform
        from scflow.geometry import depth_to_object_points
        from scflow.refine import instance_problems

        p = self.params
        S = p.crop_size
        self.prepare(obj_ids)
        N = len(obj_ids)
        H, W = image.shape[:2]
        T = np.asarray(T0, np.float64).copy()
        Kt = torch.as_tensor(np.asarray(K, np.float64))[None].expand(N, 3, 3)
        pts = torch.stack([self._points[int(o)] for o in obj_ids]).double()
        reasons = instance_problems(pts, torch.from_numpy(T), Kt, torch.tensor([[H, W]] * N))
        live = [i for i in range(N) if reasons[i] is None]
        updates = [0] * N
        img = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float()[None] / 255.0
        for _ in range(p.iters):
            if not live:
                break
            sel = torch.tensor(live)
            Tl = torch.from_numpy(T[live])
            ct = crop_transform(pts[sel], Tl, Kt[sel], S, scale=p.crop_scale)
            real = crop_images(img.double(), ct.M, S, pad=0.5).float()  # (n,3,S,S), grey outside the image
            ren = self.renderer.render([obj_ids[i] for i in live], Tl.float(), ct.K_crop.float(), (S, S), xyz=False)
            X = depth_to_object_points(ren.depth.double(), ct.K_crop, Tl).numpy()
            rgb, mask = ren.rgb.numpy(), ren.mask.numpy()
            real_np = real.permute(0, 2, 3, 1).numpy()
            Ms = ct.M.numpy()
            before = T[live].copy()
            for j, i in enumerate(live):
                a, b = flow_pair(rgb[j], mask[j], real_np[j], p, float(Ms[j][0, 0]))
                flow = self.dis.calc(a, b, None)
                keep = mask[j]
                if p.fb_px > 0:
                    keep = keep & fb_consistent(flow, self.dis.calc(b, a, None), p.fb_px)
                p3, p2 = flow_correspondences(flow, X[j], keep, Ms[j])
                Tn, _ = pnp_refine(p3, p2, K, T[i], p, self.rng)
                if Tn is not None:
                    T[i] = Tn
                    updates[i] += 1
            # An update that made the pose unusable (behind the camera, off the image) failed: that instance
            # goes back to its pose before this round and is not refined further.
            again = instance_problems(pts[sel], torch.from_numpy(T[live]), Kt[sel], torch.tensor([[H, W]] * len(live)))
            for j, (i, r) in enumerate(zip(live, again)):
                if r is not None:
                    T[i] = before[j]
                    updates[i] -= 1
            live = [i for i, r in zip(live, again) if r is None]
        return T, reasons, updates


def refine_estimates(
    split, models_dir, estimates: list, params: Params | None = None, warmup: bool = True, log=print
) -> tuple[list, dict]:
    """Refine BOP19 `PoseEstimate` rows image by image -> (refined rows in input order, summary).

    time of each output row = its image's refinement wall time in s (crop, render, flow, PnP; not image
    loading). With warmup the first image is refined once untimed first (GL context, caches).
    summary: images, instances, passed_through, pnp_updates (accepted PnP solves), ms_per_object (median
    over images of image wall time / instances), cpu_ms_per_object (the same with process CPU time),
    ms_per_object_mean, seconds."""
    cv2.setNumThreads(1)  # single-thread timings, like the rest of this machine's benchmarks
    base = DisPnP(models_dir, params)
    by_image: dict[tuple[int, int], list[int]] = {}
    for i, e in enumerate(estimates):
        by_image.setdefault((int(e.scene_id), int(e.im_id)), []).append(i)
    out = list(estimates)
    per_obj_ms, per_obj_cpu_ms, total, n_pass, n_upd = [], [], 0.0, 0, 0
    base.prepare({e.obj_id for e in estimates})
    for k, ((s, im), rows) in enumerate(by_image.items()):
        image = split.rgb(s, im)
        K = np.asarray(split.camera(s, im)[0], np.float64)
        ids = [int(estimates[r].obj_id) for r in rows]
        T0 = np.stack([_pose(estimates[r]) for r in rows])
        if warmup and k == 0:
            base.refine_image(image, K, ids, T0)
            base.rng = np.random.default_rng(base.params.seed)  # the timed run draws as an unwarmed one would
        t0, c0 = time.perf_counter(), time.process_time()
        T, reasons, upd = base.refine_image(image, K, ids, T0)
        dt = time.perf_counter() - t0
        total += dt
        per_obj_ms.append(1000.0 * dt / len(rows))
        # CPU time of this process (all its threads): the figure a busy shared machine distorts least.
        per_obj_cpu_ms.append(1000.0 * (time.process_time() - c0) / len(rows))
        for j, r in enumerate(rows):
            e = estimates[r]
            if reasons[j] is not None:
                n_pass += 1
                log(f"warning: scene {s} image {im} obj {e.obj_id}: passed through unchanged: {reasons[j]}")
                out[r] = replace(e, time=dt)
            else:
                n_upd += upd[j]
                out[r] = replace(e, R=T[j, :3, :3].copy(), t=T[j, :3, 3].copy(), time=dt)
    summary = {
        "images": len(by_image),
        "instances": len(estimates),
        "passed_through": n_pass,
        "pnp_updates": n_upd,
        "ms_per_object": float(np.median(per_obj_ms)) if per_obj_ms else None,
        "cpu_ms_per_object": float(np.median(per_obj_cpu_ms)) if per_obj_cpu_ms else None,
        "ms_per_object_mean": float(1000.0 * total / max(1, len(estimates))),
        "seconds": total,
    }
    return out, summary


def _pose(e) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(e.R, np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(e.t, np.float64).reshape(3)
    return T


# --------------------------------------------------------------------------------------------- commands
def cmd_refine(args) -> int:
    from scflow.bop.dataset import BopDataset
    from scflow.bop.results import read_results_csv, write_results_csv
    from scflow.io_utils import check_output_file

    check_output_file(args.out)
    ds = BopDataset(Path(args.dataset))
    split = ds.split(args.split)
    init = read_results_csv(args.init)
    if not init:
        from scflow.errors import InputError

        raise InputError(args.init, "no pose rows to refine")
    params = replace(params_from(args), **VARIANTS[args.variant])
    refined, summary = refine_estimates(split, ds.models_dir, init, params, log=lambda m: print(m, file=sys.stderr))
    write_results_csv(args.out, refined)
    print(
        f"refined {summary['instances'] - summary['passed_through']} of {summary['instances']} instances in "
        f"{summary['images']} images ({summary['ms_per_object']:.1f} ms/object median) -> {args.out}",
        file=sys.stderr,
    )
    return 0


def _metrics(report: dict) -> dict:
    ov = report.get("overall", {})
    return {
        "add_0.1d": ov.get("add_0.1d"),
        "ar": ov.get("ar"),
        "ar_vsd": ov.get("ar_vsd"),
        "ar_mssd": ov.get("ar_mssd"),
        "ar_mspd": ov.get("ar_mspd"),
    }


def git_commit() -> tuple[str | None, bool | None]:
    """(HEAD commit, whether the work tree has uncommitted changes), None where git cannot tell."""
    try:
        head = (
            subprocess.run(
                ["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, timeout=30
            ).stdout.strip()
            or None
        )
        dirty = (
            subprocess.run(
                ["git", "status", "--porcelain"], cwd=REPO, capture_output=True, text=True, timeout=60
            ).stdout.strip()
            != ""
        )
        return head, dirty
    except (OSError, subprocess.SubprocessError):
        return None, None


SOURCES = ("crop", "refine", "geometry", "render.gl", "render.base", "protocols", "eval.api", "eval.bop19")


def source_digests() -> dict[str, str]:
    """sha256 (first 16 hex) of the scflow modules this benchmark runs, as files on disk now. Taken after
    importing them and again at the end: a difference means the files changed during the run (another
    process editing the tree), so the loaded code may not be what the digest names."""
    import hashlib
    import importlib

    out = {}
    for name in SOURCES:
        mod = importlib.import_module(f"scflow.{name}")
        out[name] = hashlib.sha256(Path(mod.__file__).read_bytes()).hexdigest()[:16]
    return out


VARIANTS = {
    # The default: the flow input made robust to what a render does not share with a photo (see flow_pair).
    "robust": {},
    # The recipe as first written: grey render on black vs grey real crop, no blur / normalisation / check.
    "plain": {"background": "black", "render_blur_px": 0.0, "lcn_sigma": 0.0, "fb_px": 0.0},
}


def cmd_evaluate(args) -> int:
    from scflow.bop.dataset import BopDataset
    from scflow.bop.results import read_results_csv, write_results_csv
    from scflow.cli import main as scflow_main
    from scflow.errors import InputError
    from scflow.eval.api import evaluate
    from scflow.hardware import describe
    from scflow.io_utils import write_json_atomic, write_text_atomic
    from scflow.protocols import PROTOCOLS

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    # Mesa's llvmpipe rasterises with one thread per core unless told; read when the GL context is made.
    os.environ.setdefault("LP_NUM_THREADS", "1")
    import scflow

    digests = source_digests()
    data, work, out = Path(args.data), Path(args.work), Path(args.out)
    variants = [v for v in args.variants.split(",") if v]
    for v in variants:
        if v not in VARIANTS:
            raise InputError("--variants", f"unknown variant {v!r} (known: {', '.join(VARIANTS)})")
    ds = BopDataset(data)
    split = ds.split(args.split)
    base = params_from(args)
    runs = []
    for proto in args.protocols.split(","):
        init_csv = work / f"{proto}_init.csv"
        code = scflow_main(
            [
                "perturb",
                str(data),
                "--split",
                args.split,
                "--out",
                str(init_csv),
                "--protocol",
                proto,
                "--seed",
                str(args.seed),
            ]
        )
        if code != 0:
            return code
        init = read_results_csv(init_csv)
        rep0 = _metrics(evaluate(data, args.split, init, out_json=work / f"{proto}_report_init.json"))
        for var in variants:
            params = replace(base, **VARIANTS[var])
            t0 = time.perf_counter()
            refined, summary = refine_estimates(
                split, ds.models_dir, init, params, log=lambda m: print(m, file=sys.stderr)
            )
            wall = time.perf_counter() - t0
            write_results_csv(work / f"{proto}_{var}_refined.csv", refined)
            rep1 = _metrics(evaluate(data, args.split, refined, out_json=work / f"{proto}_{var}_report_refined.json"))
            run = {
                "protocol": proto,
                "variant": var,
                "params": vars(params),
                "noise": dict(zip(("rot_std_deg", "xy_std_mm", "z_std_mm"), PROTOCOLS[proto])),
                "initial": rep0,
                "refined": rep1,
                **summary,
                "refine_wall_s": wall,
            }
            runs.append(run)
            print(
                f"{proto} / {var}: ADD(-S)-0.1d {rep0['add_0.1d']:.3f} -> {rep1['add_0.1d']:.3f}, "
                f"AR {rep0['ar']:.3f} -> {rep1['ar']:.3f}, {run['ms_per_object']:.1f} ms/object",
                flush=True,
            )
    commit, dirty = git_commit()
    changed = source_digests() != digests
    if changed:
        print(
            "warning: scflow source files changed during the run; the numbers may not match the digests",
            file=sys.stderr,
        )
    res = {
        "method": "DIS optical flow (OpenCV, MEDIUM) + RANSAC-PnP (iterative, extrinsic guess), learning-free",
        "data": str(data),
        "split": args.split,
        "seed": args.seed,
        "params": vars(base),
        "variants": {v: VARIANTS[v] for v in variants},
        "runs": runs,
        "hardware": describe(),
        "commit": commit,
        "uncommitted_changes": dirty,
        "lp_num_threads": os.environ.get("LP_NUM_THREADS"),
        "scflow_package": str(Path(scflow.__file__).parent),
        "source_sha256": digests,
        "sources_changed_during_run": changed,
        "note": args.note,
        "command": " ".join(["python", os.path.relpath(__file__, REPO), *sys.argv[1:]]),
    }
    write_json_atomic(out / "results.json", res)
    write_text_atomic(out / "results.md", format_md(res))
    print(f"wrote {out / 'results.json'} and results.md")
    return 0


def format_md(res: dict) -> str:
    def f3(v):
        return "n/a" if v is None else f"{v:.3f}"

    hw = res["hardware"]
    p = res["params"]
    lines = [
        f"# Learning-free baseline: DIS flow + RANSAC-PnP on {res['data']} ({res['split']})",
        "",
        f"{res['method']}: {p['iters']} iterations, crop {p['crop_size']}^2 at {p['crop_scale']}x the "
        f"projected box, PnP {p['reproj_px']:g} px / {p['ransac_iters']} RANSAC iterations / <= "
        f"{p['max_points']} correspondences. Initial poses: `scflow perturb --seed {res['seed']}` "
        "under each protocol (scflow/protocols.py). Scores: `scflow.eval.api.evaluate` (BOP19 rules).",
        "",
        "Variants: `robust` (default) pastes the render over the real crop, blurs it by "
        f"{p['render_blur_px']:g} image px, normalises both images' local contrast (sigma {p['lcn_sigma']:g} px) "
        f"and keeps only pixels passing a {p['fb_px']:g} px forward-backward check; `plain` is grey render "
        "on black vs grey real crop with none of these.",
        "",
        "| protocol | noise (deg / xy mm / z mm) | variant | instances | ADD(-S)-0.1d initial | refined | "
        "AR initial | refined | ms/object wall (median over images) | ms/object CPU |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["runs"]:
        n = r["noise"]
        lines.append(
            f"| {r['protocol']} | {n['rot_std_deg']:g} / {n['xy_std_mm']:g} / {n['z_std_mm']:g} | "
            f"{r['variant']} | {r['instances']} | {f3(r['initial']['add_0.1d'])} | "
            f"{f3(r['refined']['add_0.1d'])} | {f3(r['initial']['ar'])} | {f3(r['refined']['ar'])} | "
            f"{r['ms_per_object']:.1f} | {r['cpu_ms_per_object']:.1f} |"
        )
    lines += ["", "AR components, initial -> refined:", ""]
    for r in res["runs"]:
        a, b = r["initial"], r["refined"]
        lines.append(
            f"- {r['protocol']} / {r['variant']}: "
            + ", ".join(f"{k[3:].upper()} {f3(a[k])} -> {f3(b[k])}" for k in ("ar_vsd", "ar_mssd", "ar_mspd"))
        )
    lines += [
        "",
        "Timing: wall time per image of crop + render + DIS + PnP (image loading excluded), divided by "
        "its instances; median over the images, after one untimed warm-up image, in the same process, "
        "one thread for torch, OpenCV and Mesa's llvmpipe (LP_NUM_THREADS=1); CPU = the process's CPU time "
        "over the same span (the machine was shared with other jobs, see the load average, so wall time "
        "overstates the cost).",
        "",
        f"Hardware: {hw.get('cpu')}, {hw.get('cpu_count')} cores, torch {hw.get('torch')}, "
        f"OpenCV {hw.get('opencv')}, GPU {hw.get('gpu')}, load average at the end {hw.get('load_average')}.",
        "",
        f"Commit: {res['commit']}{' (with uncommitted changes)' if res.get('uncommitted_changes') else ''}.",
        "",
        f"Command: `{res['command']}`",
        "",
    ]
    if res.get("note"):
        lines += [f"Note: {res['note']}", ""]
    return "\n".join(lines)


def params_from(args) -> Params:
    from scflow.errors import InputError

    if args.iters < 1:
        raise InputError("--iters", f"must be >= 1, got {args.iters}")
    if args.crop_size < 16:
        raise InputError("--crop-size", f"must be >= 16, got {args.crop_size}")
    return Params(iters=args.iters, crop_size=args.crop_size, crop_scale=args.crop_scale, max_points=args.max_points)


def main(argv: list[str] | None = None) -> int:
    from scflow.errors import ScflowError

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("refine", help="refine an init CSV on a BOP split")
    r.add_argument("dataset", metavar="DATASET_DIR")
    r.add_argument("--split", default="test")
    r.add_argument("--init", required=True, metavar="INIT.csv")
    r.add_argument("--out", required=True, metavar="OUT.csv")
    r.add_argument("--variant", default="robust", choices=tuple(VARIANTS), help="flow input (default robust)")
    e = sub.add_parser("evaluate", help="perturb under both protocols, refine, score, write results.json/md")
    e.add_argument("--data", default=DEFAULT_DATA)
    e.add_argument("--split", default="test")
    e.add_argument("--seed", type=int, default=123, help="perturbation seed (default 123)")
    e.add_argument("--protocols", default=",".join(PROTOCOL_NAMES))
    e.add_argument("--variants", default="robust,plain", help="flow-input variants to run (robust, plain)")
    e.add_argument("--work", default=str(HERE / "work"), help="init/refined CSVs and reports (default ./work)")
    e.add_argument("--out", default=str(HERE), help="folder of results.json / results.md")
    e.add_argument("--note", default=None, help="a line of provenance for results.json / .md")
    for p in (r, e):
        p.add_argument("--iters", type=int, default=3, help="render-flow-PnP iterations (default 3)")
        p.add_argument("--crop-size", type=int, default=256)
        p.add_argument("--crop-scale", type=float, default=1.2)
        p.add_argument("--max-points", type=int, default=2000, help="correspondences per PnP (random subset)")
    args = ap.parse_args(argv)
    try:
        return cmd_refine(args) if args.cmd == "refine" else cmd_evaluate(args)
    except ScflowError as err:
        print(f"dis_pnp: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())

"""Training samples from BOP splits (docs/method.md, "Training"): one object crop per sample.

A sample is a pure function of (seed, global index k): which GT instance, the pseudo initial pose, the crop
scale and the augmentation are all drawn from generators seeded by (seed, k). The training loop asks for
k = (step * world_size + rank) * batch + j, so ranks see distinct data, workers need no seeding of their
own, and a resumed run draws exactly the samples the uninterrupted run would have drawn.

Rendering of the reference image is NOT done here: workers return crops and poses, and the main process
renders the whole batch with one renderer call (`render_references`). One call per batch is several
times faster than one per sample, and the workers never touch GL, so forking them is always safe (the
renderer creates its context lazily in the main process, after the workers were started).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from scflow.augment import AugmentParams, augment_crop
from scflow.errors import InputError

SYNTHETIC_HINTS = ("pbr", "synt", "render")


@dataclass
class ObjectSet:
    """The objects of a run, in checkpoint order: obj_ids, diameters (mm), symmetric flags, and
    points (O,N,3) float32 model mm (surface samples for crops and the pose loss)."""

    obj_ids: list[int]
    diameters: list[float]
    symmetric: list[bool]
    points: np.ndarray

    def index(self, obj_id: int) -> int:
        return self.obj_ids.index(int(obj_id))


@dataclass
class Source:
    """One BOP split used for training; `synthetic` enables the background swap."""

    name: str
    split: object  # scflow.bop.dataset.BopSplit
    synthetic: bool


@dataclass
class InstanceIndex:
    """Flat table of usable GT instances: source, scene, image, gt_id, obj_id (each (M,) int64)."""

    source: np.ndarray
    scene: np.ndarray
    image: np.ndarray
    gt_id: np.ndarray
    obj_id: np.ndarray

    def __len__(self) -> int:
        return len(self.obj_id)


def _visib_fract(info) -> float:
    v = info.get("visib_fract") if isinstance(info, dict) else getattr(info, "visib_fract", None)
    return 1.0 if v is None else float(v)


def is_synthetic(root: str | Path, split_name: str) -> bool:
    """A split is synthetic when its name says so (train_pbr, ...) or `scflow synth` wrote it
    (it leaves SPLIT/synth_config.json)."""
    if any(h in split_name.lower() for h in SYNTHETIC_HINTS):
        return True
    return (Path(root) / split_name / "synth_config.json").is_file()


def open_sources(
    roots: Sequence[str | Path],
    split_name: str = "train",
    synthetic: bool | None = None,
    pixel_convention: str | None = None,
) -> tuple[list, list[Source]]:
    """BOP dataset roots -> (BopDataset list, Source list); the split must exist in every root.

    pixel_convention: "opencv" or "corner" for every root, None: each root's own setting (its scflow.json,
    else "opencv"; see BopDataset and docs/bop.md, "Pixel convention")."""
    from scflow.bop.dataset import BopDataset

    datasets, sources = [], []
    for root in roots:
        ds = BopDataset(root, pixel_convention=pixel_convention)
        split = ds.split(split_name)
        syn = is_synthetic(root, split_name) if synthetic is None else synthetic
        datasets.append(ds)
        sources.append(Source(f"{Path(root).name}/{split_name}", split, syn))
    return datasets, sources


def build_index(sources: Sequence[Source], obj_ids: Sequence[int], min_visib: float = 0.2) -> InstanceIndex:
    """Every GT instance of an object in obj_ids with visib_fract >= min_visib, over all sources."""
    wanted = set(int(o) for o in obj_ids)
    rows = []
    for si, src in enumerate(sources):
        sp = src.split
        for scene in sp.scene_ids:
            for im in sp.image_ids(scene):
                gts, infos = sp.gt(scene, im), sp.gt_info(scene, im)
                for gid, gt in enumerate(gts):
                    if int(gt.obj_id) in wanted and _visib_fract(infos[gid]) >= min_visib:
                        rows.append((si, scene, im, gid, int(gt.obj_id)))
    if not rows:
        names = ", ".join(s.name for s in sources)
        raise InputError(names, f"no GT instance of objects {sorted(wanted)} with visib_fract >= {min_visib}")
    a = np.asarray(rows, dtype=np.int64)
    return InstanceIndex(a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4])


def build_objects(
    datasets: Sequence, obj_ids: Sequence[int] | None = None, n_points: int = 1000
) -> tuple[ObjectSet, dict]:
    """Union of the datasets' objects (or obj_ids) -> (ObjectSet sorted by id, {obj_id: Mesh}).

    The same obj_id in two datasets must be the same object (equal diameters within 1%).
    """
    from scflow.bop.models import is_symmetric, load_models

    meshes, diam, sym = {}, {}, {}
    for ds in datasets:
        ids = list(ds.models_info) if obj_ids is None else [i for i in obj_ids if i in ds.models_info]
        for oid in ids:
            info = ds.models_info[oid]
            if oid in diam:
                if abs(diam[oid] - float(info.diameter)) > 0.01 * diam[oid]:
                    raise InputError(
                        f"{ds.models_dir} obj_id {oid}",
                        f"diameter {info.diameter:.1f} mm differs "
                        f"from {diam[oid]:.1f} mm in another --data dataset (ids must name one object)",
                    )
                continue
            diam[oid], sym[oid] = float(info.diameter), bool(is_symmetric(info))
        missing = [i for i in ids if i not in meshes]
        if missing:
            meshes.update(load_models(ds.models_dir, missing))
    if obj_ids is not None:
        absent = sorted(set(int(i) for i in obj_ids) - set(diam))
        if absent:
            raise InputError("--objects", f"object ids {absent} are in none of the datasets' models_info.json")
    ids = sorted(diam)
    pts = np.stack([meshes[i].sample_points(n_points, seed=i) for i in ids]).astype(np.float32)
    return ObjectSet(ids, [diam[i] for i in ids], [sym[i] for i in ids], pts), meshes


def sample_rngs(seed: int, k: int) -> tuple[np.random.Generator, torch.Generator]:
    """The two generators of sample k: numpy for choices/augmentation, torch for the pose noise."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(k)]))
    g = torch.Generator().manual_seed(int(rng.integers(2**62)))
    return rng, g


class CropDataset(torch.utils.data.Dataset):
    """Map-style dataset over global sample indices k >= 0 (use with `StepSampler`).

    __getitem__(k) -> dict of CPU tensors: real (3,S,S) float32 augmented crop in [0,1], visib (S,S) bool
    visible mask of the instance in the crop, K (3,3) crop intrinsics, T0 (4,4) pseudo initial pose,
    T_gt (4,4), obj_index long (into ObjectSet), obj_id long, points (N,3), diameter, symmetric, k.
    """

    def __init__(
        self,
        sources: Sequence[Source],
        index: InstanceIndex,
        objects: ObjectSet,
        crop_size: int,
        train_cfg,
        seed: int,
        augment: bool = True,
        cache_mb: float = 0.0,
    ):
        self.sources, self.index, self.objects = list(sources), index, objects
        self.S, self.tc, self.seed, self.augment = int(crop_size), train_cfg, int(seed), augment
        self.aug = AugmentParams.from_train_config(train_cfg)
        self.points = torch.from_numpy(objects.points)
        self.images = ImageCache(self.sources, cache_mb)

    def __len__(self) -> int:
        return 2**62  # indices are drawn by StepSampler; every k is valid

    def __getitem__(self, k: int) -> dict:
        from scflow.crop import crop_transform
        from scflow.geometry import make_pose, perturb_pose

        rng, g = sample_rngs(self.seed, k)
        i = int(rng.integers(len(self.index)))
        src = self.sources[int(self.index.source[i])]
        scene, im, gid = int(self.index.scene[i]), int(self.index.image[i]), int(self.index.gt_id[i])
        oi = self.objects.index(int(self.index.obj_id[i]))
        sp, tc = src.split, self.tc
        K, _ = sp.camera(scene, im)
        gt = sp.gt(scene, im)[gid]
        K = torch.as_tensor(np.asarray(K, dtype=np.float64))[None]
        T_gt = make_pose(
            torch.as_tensor(np.asarray(gt.R, np.float64))[None],
            torch.as_tensor(np.asarray(gt.t, np.float64)).reshape(1, 3),
        )
        pts = self.points[oi].double()[None]
        diam = torch.tensor([self.objects.diameters[oi]], dtype=torch.float64)
        noise = (tc.rot_std_deg, tc.xy_std, tc.z_std)
        if tc.p_detector_noise > 0 and rng.random() < tc.p_detector_noise:  # no draw at 0: old runs replay
            noise = tuple(tc.detector_noise)
        T0 = perturb_pose(
            T_gt, *noise, tc.max_angle, tc.max_t, generator=g, points=pts, diameter=diam, max_add=tc.max_add
        )
        scale = float(rng.uniform(*tc.crop_scale)) if self.augment else float(tc.test_scale)
        ct = crop_transform(pts, T0, K, self.S, scale)
        M = ct.M[0].numpy()
        key = (int(self.index.source[i]), scene, im)
        real = warp_crop(self.images.rgb(key), M, self.S).astype(np.float32) / 255.0
        visib = warp_crop(self.images.mask(key, gid), M, self.S, nearest=True)
        if self.augment:
            fg = None
            if src.synthetic and self.aug.p_background > 0:
                fg = _LazyForeground(self.images, key, M, self.S)
            real = augment_crop(real, rng, self.aug, foreground=fg)
        return {
            "real": torch.from_numpy(np.ascontiguousarray(real)).permute(2, 0, 1).contiguous(),
            "visib": torch.from_numpy(visib),
            "K": ct.K_crop[0].float(),
            "T0": T0[0].float(),
            "T_gt": T_gt[0].float(),
            "obj_index": torch.tensor(oi, dtype=torch.long),
            "obj_id": torch.tensor(self.objects.obj_ids[oi], dtype=torch.long),
            "points": self.points[oi],
            "diameter": torch.tensor(self.objects.diameters[oi], dtype=torch.float32),
            "symmetric": torch.tensor(self.objects.symmetric[oi]),
            "k": torch.tensor(int(k), dtype=torch.long),
            # The crop's side in image pixels: how small the object is in the image (losses.size_weights).
            "crop_px": torch.tensor(self.S * float(K[0, 0, 0]) / float(ct.K_crop[0, 0, 0]), dtype=torch.float32),
        }


class ImageCache:
    """Decoded images and masks of the sources, kept in memory up to `cache_mb` MiB (0: decode every time).

    PNG decoding is most of a training step's data time on CPU (benchmarks/results/train_profile.md), and a
    training run draws every image many times. Masks are stored bit-packed (8x smaller). Entries are added
    until the budget is spent and then kept (no eviction: the draws are uniform, so any full cache serves
    the same share). The arrays returned are exactly what the split's readers return, so the samples,
    and an exactly resumed run, do not depend on the cache. Each DataLoader worker holds its own cache.
    Keys are (source index, scene_id, im_id).
    """

    def __init__(self, sources: Sequence[Source], cache_mb: float = 0.0):
        self.sources, self.budget, self.used = list(sources), int(float(cache_mb) * 2**20), 0
        self._rgb, self._mask, self._union = {}, {}, {}

    def _keep(self, table: dict, key, value):
        n = value.nbytes if isinstance(value, np.ndarray) else value[1].nbytes  # an array or a packed mask
        if self.used + n <= self.budget:
            table[key] = value
            self.used += n
        return value

    def rgb(self, key) -> np.ndarray:
        """(H,W,3) uint8, as BopSplit.rgb."""
        if key in self._rgb:
            return self._rgb[key]
        si, scene, im = key
        return self._keep(self._rgb, key, self.sources[si].split.rgb(scene, im))

    def mask(self, key, gid: int) -> np.ndarray:
        """(H,W) bool visible mask of GT instance gid, as BopSplit.mask_visib."""
        hit = self._mask.get((*key, gid))
        if hit is not None:
            return _unpack(hit)
        si, scene, im = key
        m = np.asarray(self.sources[si].split.mask_visib(scene, im, gid), dtype=bool)
        self._keep(self._mask, (*key, gid), _pack(m))
        return m

    def union(self, key) -> np.ndarray:
        """(H,W) bool union of all instances' visible masks of one image."""
        hit = self._union.get(key)
        if hit is not None:
            return _unpack(hit)
        si, scene, im = key
        union = None
        for gid in range(len(self.sources[si].split.gt(scene, im))):
            m = self.mask(key, gid)
            union = m if union is None else union | m
        self._keep(self._union, key, _pack(union))
        return union


def _pack(m: np.ndarray) -> tuple:
    return m.shape, np.packbits(m, axis=None)


def _unpack(packed: tuple) -> np.ndarray:
    shape, bits = packed
    return np.unpackbits(bits, count=int(np.prod(shape))).reshape(shape).astype(bool)


class _LazyForeground:
    """Union of all instances' visible masks in the crop, read only if the background swap happens."""

    def __init__(self, images: ImageCache, key, M: np.ndarray, S: int):
        self.args = (images, key, M, S)

    def __call__(self) -> np.ndarray:
        images, key, M, S = self.args
        return warp_crop(images.union(key), M, S, nearest=True)


def warp_crop(image: np.ndarray, M: np.ndarray, size: int, nearest: bool = False) -> np.ndarray:
    """One image (H,W,3) uint8 or mask (H,W) bool -> its (size,size[,3]) crop under M (3,3) image -> crop px.

    The numpy twin of crop.crop_images for one image in a worker (OpenCV's warpAffine is ~20x faster than
    grid_sample over a full frame on CPU). Same pixel-centre convention (cv2 maps integer pixel centres
    through M), out-of-image = grey 128 for images, 0 for masks; tests check it against crop_images.
    """
    import cv2

    A = np.asarray(M, dtype=np.float64)[:2]
    if nearest:
        out = cv2.warpAffine(
            np.asarray(image, dtype=np.uint8),
            A,
            (size, size),
            flags=cv2.INTER_NEAREST,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )
        return out > 0
    return cv2.warpAffine(
        np.ascontiguousarray(image),
        A,
        (size, size),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=(128, 128, 128),
    )


class StepSampler(torch.utils.data.Sampler):
    """Global sample indices for steps start_step, start_step+1, ...: k = (step*world + rank)*batch + j."""

    def __init__(
        self, batch_size: int, start_step: int = 0, end_step: int | None = None, rank: int = 0, world_size: int = 1
    ):
        self.B, self.start, self.end, self.rank, self.world = batch_size, start_step, end_step, rank, world_size

    def __iter__(self):
        step = self.start
        while self.end is None or step < self.end:
            base = (step * self.world + self.rank) * self.B
            yield from range(base, base + self.B)
            step += 1

    def __len__(self) -> int:
        return (self.end - self.start) * self.B if self.end is not None else 2**62


def _worker_ignores_signals(_worker_id: int) -> None:
    """DataLoader workers leave SIGINT/SIGTERM to the main process: Ctrl-C or a SIGTERM to the whole
    process group must reach the training loop as an interrupt (clean message, resumable checkpoint),
    not kill a worker first and surface as a DataLoader RuntimeError traceback."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


def make_loader(
    dataset: CropDataset,
    batch_size: int,
    start_step: int,
    end_step: int,
    workers: int = 0,
    rank: int = 0,
    world_size: int = 1,
) -> torch.utils.data.DataLoader:
    """DataLoader yielding one batch per step; order is fixed by the sampler whatever the worker count."""
    sampler = StepSampler(batch_size, start_step, end_step, rank, world_size)
    kw = {}
    if workers > 0:
        kw = {"prefetch_factor": 4, "persistent_workers": False, "worker_init_fn": _worker_ignores_signals}
    return torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, sampler=sampler, num_workers=workers, drop_last=True, **kw
    )


def render_references(
    renderer, batch: dict, objects: ObjectSet, size: int, device: torch.device | str = "cpu"
) -> tuple[torch.Tensor, torch.Tensor]:
    """One renderer call for the whole batch at the pseudo initial poses with the crop intrinsics.

    -> render (B,3,S,S) float32 in [0,1], depth0 (B,S,S) float32 mm, both on `device`.
    """
    ids = [int(o) for o in batch["obj_id"].tolist()]
    out = renderer.render(ids, batch["T0"], batch["K"], (size, size), xyz=False)
    render = out.rgb.permute(0, 3, 1, 2).float().contiguous()
    return render.to(device), out.depth.float().to(device)


def renderer_for(objects: ObjectSet, meshes: dict, backend: str = "auto", device: str = "cpu"):
    """A renderer holding the run's meshes (GL context is created lazily at the first render)."""
    from scflow.render import create_renderer

    r = create_renderer(backend, device=device)
    for oid in objects.obj_ids:
        r.add_mesh(oid, meshes[oid])
    return r


def batch_to(batch: dict, device: torch.device | str) -> dict:
    return {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()}


def heldout_batches(dataset: CropDataset, n: int, batch_size: int) -> list[dict]:
    """n fixed samples (k = 0..n-1 of the dataset's seed), collated into batches, for evaluation."""
    from torch.utils.data import default_collate

    items = [dataset[k] for k in range(n)]
    return [default_collate(items[i : i + batch_size]) for i in range(0, n, batch_size)]


def points_error(T_pred: torch.Tensor, T_gt: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Mean distance of model points (B,N,3) under the two poses (B,4,4) -> (B,) mm (ADD)."""
    from scflow.geometry import transform_points

    return (
        (transform_points(T_pred.float(), points.float()) - transform_points(T_gt.float(), points.float()))
        .norm(dim=-1)
        .mean(-1)
    )

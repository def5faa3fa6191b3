"""Synthetic image pairs with exact dense flow for flow pretraining (scflow/pretrain.py), FlyingChairs-style.

- a background texture (procedural, or crops of a user image folder) on a canvas larger than the image,
  moved by a random homography H_0;
- 1-2 foreground layers on top, each moved by its own homography H_l: rendered views of user meshes
  (`objects_dir`, e.g. the demo objects) or textured random polygons;
- image 1 ("render", the source) is the composite at rest, image 2 ("real") the composite after the
  motion; flow(p) = H_l(p) - p for the layer l in front at p; pixels whose target leaves image 2 or is
  covered there by another layer are invalid;
- photometric jitter (augment.augment_crop: HSV, blur, noise) independently per image.

Pair k is a pure function of (seed, k), as scflow.data.CropDataset's samples are.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from scflow.errors import InputError


# ------------------------------------------------------------------------------------------ geometry
def translation(tx: float, ty: float) -> np.ndarray:
    return np.array([[1.0, 0.0, tx], [0.0, 1.0, ty], [0.0, 0.0, 1.0]])


def random_homography(
    rng: np.random.Generator,
    centre: tuple[float, float],
    max_rot_deg: float,
    scale: tuple[float, float],
    max_shift_px: float,
    perspective: float,
    size: int,
) -> np.ndarray:
    """(3,3) float64 homography (image-1 px -> image-2 px) about `centre` (u, v): rotation up to
    max_rot_deg, isotropic scale in `scale`, then the centre moves by up to max_shift_px per axis.
    `perspective` bounds the projective row as a fraction of the image half-size (0.05: the homogeneous
    weight stays within 1 +- 0.1 over the image)."""
    ang = math.radians(float(rng.uniform(-1.0, 1.0)) * max_rot_deg)
    s = float(rng.uniform(*scale))
    tx, ty = (rng.uniform(-1.0, 1.0, 2) * max_shift_px).tolist()
    g, h = (rng.uniform(-1.0, 1.0, 2) * perspective / (0.5 * size)).tolist()
    c, sn = s * math.cos(ang), s * math.sin(ang)
    A = np.array([[c, -sn, 0.0], [sn, c, 0.0], [g, h, 1.0]])
    return translation(centre[0] + tx, centre[1] + ty) @ A @ translation(-centre[0], -centre[1])


def homography_flow(H: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Exact flow of a homography on the size x size pixel grid (pixel centres at integers)
    -> (flow (2,S,S) float32 = H(p) - p, ok (S,S) bool: in front of the camera and inside the image)."""
    v, u = np.mgrid[0:size, 0:size].astype(np.float64)
    q = np.einsum("ij,jhw->ihw", H, np.stack([u, v, np.ones_like(u)]))
    w = q[2]
    front = w > 1e-6
    w = np.where(front, w, 1.0)
    qu, qv = q[0] / w, q[1] / w
    ok = front & (qu >= 0) & (qu <= size - 1) & (qv >= 0) & (qv <= size - 1)
    return np.stack([qu - u, qv - v]).astype(np.float32), ok


def sample_bilinear(img: np.ndarray, flow: np.ndarray, border: float = 0.0) -> np.ndarray:
    """img (S,S[,C]) float32 sampled at p + flow(p) (flow (2,S,S)), bilinear, outside = border."""
    S = flow.shape[1]
    v, u = np.mgrid[0:S, 0:S].astype(np.float32)
    return cv2.remap(
        np.ascontiguousarray(img, np.float32),
        u + flow[0],
        v + flow[1],
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=border,
    )


# ------------------------------------------------------------------------------------------ pairs
@dataclass
class PairParams:
    """How pairs are drawn (sizes relative to the crop size S).

    Motions are about as large as SCFlow's training flows (15 deg / 15 mm / 50 mm pose noise moves object
    points by 10-25% of the crop). With smaller ones (S/8 shifts, 15 deg foregrounds: mean flow 6.7 px,
    0.8 feature cells, on the tiny preset's 64 px crops) the tiny preset's held-out EPE stayed within 3%
    of zero flow's after 400 steps; with these (mean flow ~10 px) its training EPE is 10% below zero
    flow's after 150 steps (batch 8, constant lr 4e-3)."""

    max_rot_deg: float = 10.0  # background homography
    scale: tuple = (0.9, 1.1)
    max_shift: float = 0.2  # of S, per axis
    perspective: float = 0.05
    fg_max_rot_deg: float = 20.0  # each foreground layer's own homography (about its centre)
    fg_scale: tuple = (0.9, 1.1)
    fg_max_shift: float = 0.25
    layers: tuple = (1, 2)  # foreground layers per pair, inclusive range
    fg_size: tuple = (0.25, 0.6)  # foreground extent (diameter) as a fraction of S
    p_object: float = 0.7  # share of rendered-object layers when objects are given
    sprite_views: int = 128  # rendered views per process (random pose and light)
    margin: float = 0.25  # canvas margin around the image (fraction of S): no borders
    hsv_jitter: tuple = (0.03, 0.3, 0.3)  # independently per image (augment.hsv_jitter)
    noise_std: float = 0.02
    p_blur: float = 0.2

    def __post_init__(self) -> None:
        self.scale, self.fg_scale, self.fg_size = (
            tuple(float(x) for x in t) for t in (self.scale, self.fg_scale, self.fg_size)
        )
        self.layers = tuple(int(x) for x in self.layers)
        self.hsv_jitter = tuple(float(x) for x in self.hsv_jitter)
        if len(self.layers) != 2 or not 0 <= self.layers[0] <= self.layers[1]:
            raise InputError("pretrain layers", f"needs 0 <= min <= max, got {self.layers}")


@dataclass
class Sprites:
    """Rendered object views: rgb (N,s,s,3) uint8, mask (N,s,s) bool, the object centred, its diameter
    spanning `extent` px."""

    rgb: np.ndarray
    mask: np.ndarray
    extent: float


def render_sprites(meshes: dict, diameters: dict, n: int, size: int, seed: int, renderer: str = "auto") -> Sprites:
    """n views of the meshes ({obj_id: Mesh}, {obj_id: diameter mm}) at random rotations and lights,
    each object centred with its diameter spanning 0.8 * size px; deterministic in seed."""
    from scflow.geometry import make_pose, random_rotation
    from scflow.render import Light, create_renderer

    r = create_renderer(renderer, device="cpu")
    ids = sorted(meshes)
    for oid in ids:
        r.add_mesh(oid, meshes[oid])
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5B17E]))
    g = torch.Generator().manual_seed(int(rng.integers(2**62)))
    f = 1.5 * size  # a narrow field of view, as in object crops
    K = torch.tensor([[f, 0.0, (size - 1) / 2], [0.0, f, (size - 1) / 2], [0.0, 0.0, 1.0]])
    obj = [ids[int(i)] for i in rng.integers(len(ids), size=n)]
    z = torch.tensor([f * diameters[o] / (0.8 * size) for o in obj], dtype=torch.float32)
    T = make_pose(random_rotation(n, generator=g), torch.stack([torch.zeros(n), torch.zeros(n), z], 1))
    lights = [
        Light(
            direction=(float(rng.uniform(-1, 1)), float(rng.uniform(-1, 1)), -float(rng.uniform(0.5, 1.5))),
            ambient=float(a),
            diffuse=1.0 - float(a),
        )
        for a in rng.uniform(0.3, 0.6, n)
    ]
    rgb, mask = [], []
    for i in range(0, n, 32):  # one renderer call per chunk
        out = r.render(
            obj[i : i + 32],
            T[i : i + 32],
            K[None].expand(len(obj[i : i + 32]), 3, 3),
            (size, size),
            light=lights[i : i + 32],
            xyz=False,
        )
        rgb.append((out.rgb.clamp(0, 1) * 255 + 0.5).to(torch.uint8).cpu().numpy())
        mask.append(out.mask.cpu().numpy())
    return Sprites(np.concatenate(rgb), np.concatenate(mask), 0.8 * size)


def _polygon_mask(rng: np.random.Generator, C: int, centre: np.ndarray, radius: float) -> np.ndarray:
    """(C,C) bool: an ellipse or a star-shaped polygon of about `radius` px around centre (canvas px)."""
    m = np.zeros((C, C), np.uint8)
    if rng.random() < 0.3:
        axes = (max(2, int(radius * rng.uniform(0.5, 1.0))), max(2, int(radius * rng.uniform(0.5, 1.0))))
        cv2.ellipse(m, (int(centre[0]), int(centre[1])), axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
    else:
        n = int(rng.integers(3, 9))
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        rad = radius * rng.uniform(0.5, 1.0, n)
        pts = np.stack([centre[0] + rad * np.cos(ang), centre[1] + rad * np.sin(ang)], 1)
        cv2.fillPoly(m, [np.round(pts).astype(np.int32)], 1)
    return m > 0


def _texture(rng: np.random.Generator, C: int, images) -> np.ndarray:
    from scflow.backgrounds import make_background

    return make_background(rng, C, C, images).astype(np.float32) / 255.0


def _sprite_layer(
    rng: np.random.Generator, sprites: Sprites, C: int, centre: np.ndarray, diameter: float
) -> tuple[np.ndarray, np.ndarray]:
    """A random sprite placed on the canvas (similarity: scale to `diameter` px, random in-plane
    rotation) -> (rgb (C,C,3) float32, alpha (C,C) bool)."""
    i = int(rng.integers(len(sprites.rgb)))
    s = sprites.rgb.shape[1]
    M = cv2.getRotationMatrix2D(((s - 1) / 2, (s - 1) / 2), float(rng.uniform(-180, 180)), diameter / sprites.extent)
    M[:, 2] += centre - (s - 1) / 2
    a = cv2.warpAffine(sprites.mask[i].astype(np.float32), M, (C, C), flags=cv2.INTER_LINEAR)
    pre = cv2.warpAffine(
        sprites.rgb[i].astype(np.float32) / 255.0 * sprites.mask[i][..., None], M, (C, C), flags=cv2.INTER_LINEAR
    )
    # premultiplied: the colour at the silhouette is the object's, not a blend with the black render background
    return pre / np.maximum(a, 1e-6)[..., None], a >= 0.5


def make_pair(
    rng: np.random.Generator, size: int, params: PairParams, images=None, sprites: Sprites | None = None
) -> dict:
    """One synthetic pair before photometric jitter -> dict(img1, img2 (S,S,3) float32 [0,1],
    flow (2,S,S) float32 image 1 -> image 2, valid (S,S) bool, labels (S,S) int (0 background, l layer l
    in front), H (L+1,3,3) the layers' homographies in image px).

    Layers live on a canvas of (S + 2m) px (m = margin * S) so that image 2 has no empty borders; image 1
    is the canvas window at offset m. Layer l moves by H_l; image 2 composites the moved layers in the
    same order. flow = H_l(p) - p for the front layer l of image 1 at p; valid where H_l(p) lies inside
    image 2 and all four pixels around it belong to layer l there (occluded targets and the anti-aliased
    silhouettes are left out)."""
    S = int(size)
    m = int(round(params.margin * S))
    C = S + 2 * m
    centre = np.array([(S - 1) / 2, (S - 1) / 2])
    rgb = [_texture(rng, C, images)]
    alpha = [np.ones((C, C), bool)]
    Hs = [
        random_homography(
            rng, tuple(centre), params.max_rot_deg, params.scale, params.max_shift * S, params.perspective, S
        )
    ]
    for _ in range(int(rng.integers(params.layers[0], params.layers[1] + 1))):
        c = rng.uniform(0.15 * S, 0.85 * S, 2)  # image-1 px
        diameter = float(rng.uniform(*params.fg_size)) * S
        if sprites is not None and rng.random() < params.p_object:
            col, a = _sprite_layer(rng, sprites, C, c + m, diameter)
        else:
            a = _polygon_mask(rng, C, c + m, diameter / 2)
            col = _texture(rng, C, images)
        rgb.append(col)
        alpha.append(a)
        Hs.append(
            random_homography(
                rng, tuple(c), params.fg_max_rot_deg, params.fg_scale, params.fg_max_shift * S, params.perspective, S
            )
        )
    win = (slice(m, m + S), slice(m, m + S))
    img1 = np.zeros((S, S, 3), np.float32)
    img2 = np.zeros((S, S, 3), np.float32)
    lab1 = np.zeros((S, S), np.int64)
    lab2 = np.zeros((S, S), np.int64)
    for layer, (col, a, H) in enumerate(zip(rgb, alpha, Hs)):
        a1 = a[win]
        np.copyto(img1, col[win], where=a1[..., None])
        lab1[a1] = layer
        W = H @ translation(-m, -m)  # canvas px -> image-2 px
        if layer == 0:  # opaque everywhere: no alpha to carry
            img2[:] = cv2.warpPerspective(col, W, (S, S), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
            continue
        af = a.astype(np.float32)
        a2 = cv2.warpPerspective(af, W, (S, S), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        pre = cv2.warpPerspective(
            col * af[..., None], W, (S, S), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
        )
        hard = a2 >= 0.5
        np.copyto(img2, pre / np.maximum(a2, 1e-6)[..., None], where=hard[..., None])
        lab2[hard] = layer
    flow = np.zeros((2, S, S), np.float32)
    valid = np.zeros((S, S), bool)
    for layer, H in enumerate(Hs):
        sel = lab1 == layer
        if not sel.any():
            continue
        f, ok = homography_flow(H, S)
        own = sample_bilinear((lab2 == layer).astype(np.float32), f)  # 1 only if all 4 neighbours are layer layer
        flow[:, sel] = f[:, sel]
        valid |= sel & ok & (own > 1.0 - 1e-4)
    return {
        "img1": np.clip(img1, 0, 1),
        "img2": np.clip(img2, 0, 1),
        "flow": flow,
        "valid": valid,
        "labels": lab1,
        "H": np.stack(Hs),
    }


def pair_rng(seed: int, k: int, heldout: bool = False) -> np.random.Generator:
    """The generator of pair k; held-out pairs come from a separate stream of the same seed."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(k)] + ([1] if heldout else [])))


class PairDataset(torch.utils.data.Dataset):
    """Map-style dataset over global pair indices k >= 0 (use with scflow.data.StepSampler / make_loader).

    __getitem__(k) -> dict of CPU tensors: real (3,S,S) = image 2, render (3,S,S) = image 1 (float32 in
    [0,1], jittered), flow (2,S,S) image 1 -> image 2 px, valid (S,S) bool, k. Rendered views of
    `objects_dir` meshes are made lazily once per process (workers render their own: no GL context
    crosses a fork)."""

    def __init__(
        self,
        crop_size: int,
        seed: int,
        params: PairParams | None = None,
        backgrounds: str | None = None,
        objects_dir: str | None = None,
        heldout: bool = False,
        renderer: str = "auto",
        jitter: bool = True,
    ):
        from scflow.backgrounds import ImageBackgrounds

        self.S, self.seed, self.heldout, self.jitter = int(crop_size), int(seed), bool(heldout), bool(jitter)
        self.params = params or PairParams()
        self.images = ImageBackgrounds(backgrounds) if backgrounds else None
        self.renderer = renderer
        self.meshes = self.diameters = None
        if objects_dir:
            from scflow.bop.models import load_models

            self.meshes = load_models(objects_dir)
            self.diameters = {i: float(mesh.diameter) for i, mesh in self.meshes.items()}
        self._sprites: tuple[int, Sprites] | None = None

    def __len__(self) -> int:
        return 2**62  # indices come from the sampler; every k is valid

    def sprites(self) -> Sprites | None:
        if self.meshes is None:
            return None
        if self._sprites is None or self._sprites[0] != os.getpid():
            self._sprites = (
                os.getpid(),
                render_sprites(self.meshes, self.diameters, self.params.sprite_views, self.S, self.seed, self.renderer),
            )
        return self._sprites[1]

    def pair(self, k: int) -> tuple[dict, np.random.Generator]:
        """The un-jittered pair k (make_pair's dict) and its generator, positioned for the jitter draws."""
        rng = pair_rng(self.seed, k, self.heldout)
        return make_pair(rng, self.S, self.params, self.images, self.sprites()), rng

    def __getitem__(self, k: int) -> dict:
        from scflow.augment import AugmentParams, augment_crop

        p, rng = self.pair(k)
        img1, img2 = p["img1"], p["img2"]
        if self.jitter:
            aug = AugmentParams(0.0, self.params.hsv_jitter, self.params.noise_std, self.params.p_blur)
            img1, img2 = augment_crop(img1, rng, aug), augment_crop(img2, rng, aug)

        def chw(x):
            return torch.from_numpy(np.ascontiguousarray(x, np.float32)).permute(2, 0, 1).contiguous()

        return {
            "real": chw(img2),
            "render": chw(img1),
            "flow": torch.from_numpy(p["flow"]),
            "valid": torch.from_numpy(p["valid"]),
            "k": torch.tensor(int(k), dtype=torch.long),
        }


def heldout_batches(dataset: PairDataset, n: int, batch_size: int) -> list[dict]:
    """Pairs k = 0..n-1 of the dataset (build it with heldout=True), collated into batches."""
    from torch.utils.data import default_collate

    items = [dataset[k] for k in range(n)]
    return [default_collate(items[i : i + batch_size]) for i in range(0, n, batch_size)]

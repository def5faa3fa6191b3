"""Model and training configuration: plain dataclasses, named presets, dict round-trip for checkpoints.

Where the paper and the authors' code differ (see docs/method.md) both values are documented next to the
field; the default is the one named in the comment.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields
from typing import Any

from scflow.errors import CheckpointError, InputError

_CHOICES = {
    "lookup": ("shape", "free"),
    "pose": ("regressor", "pnp", "gn"),
    "upsample": ("bilinear", "convex"),
    "feature_norm": ("instance", "batch", "group", "none"),
    "context_norm": ("batch", "instance", "group", "none"),
    "pose_branches": ("shared", "separate"),
}


@dataclass
class ModelConfig:
    """Architecture of one SCFlow network. Widths default to the paper / RAFT-basic values."""

    name: str = "paper"
    crop_size: int = 256  # S: input crops are (S,S); features at S/8
    feat_dim: int = 256  # output channels of the shared feature encoder
    enc_widths: tuple = (64, 96, 128)  # residual stages of the RAFT "basic" encoder (stem = widths[0])
    context_widths: tuple = ()  # the context encoder's stages; () = enc_widths (RAFT: the same)
    feature_norm: str = "instance"  # RAFT: InstanceNorm in the feature encoder
    context_norm: str = "batch"  # RAFT: BatchNorm in the context encoder; "group"/"none" for tiny batches
    hidden_dim: int = 128  # GRU hidden state h (tanh half of the context encoder)
    context_dim: int = 128  # context c (relu half)
    corr_levels: int = 4
    corr_radius: int = 4  # (2r+1)^2 samples per level
    motion_dims: tuple = (256, 192, 128, 64)  # motion encoder: corr 1x1, corr 3x3, flow 7x7, flow 3x3
    motion_out_dim: int = 128  # motion features (incl. the 2 raw flow channels)
    flow_head_dim: int = 256
    iters: int = 8  # N, train and test
    lookup: str = "shape"  # "shape": pose-induced flow (SCFlow); "free": own flow (RAFT/PFA)
    pose: str = "regressor"  # "regressor" (SCFlow), "pnp" (RANSAC-PnP on the flow, PFA-style) or
    # "gn" (ours: differentiable Gauss-Newton on the flow, model/gauss_newton.py)
    class_agnostic: bool = True  # False: one output slot per object id (authors), gathered per sample
    object_ids: tuple = ()  # object ids of the slots (and the ids a checkpoint was trained on)
    upsample: str = "bilinear"  # authors' SCFlow: bilinear x8; RAFT: "convex"
    mask_head: bool = True  # authors' visibility mask head (feeds the pose head / PnP)
    mask_head_dim: int = 128
    pose_flow_dim: int = 64  # encoded residual flow channels into the pose head
    pose_mask_dim: int = 32  # encoded mask channels into the pose head
    pose_conv_dim: int = 128  # three 3x3 stride-2 convs, GroupNorm, ReLU
    pose_fc_dims: tuple = (1024, 256)  # two FC layers after flattening
    pose_branches: str = "shared"  # authors: one trunk, two outputs (~8.2M total); paper text: "separate"
    detach_z: bool = True  # authors: z detached in the x,y translation update
    detach_mask: bool = False  # authors: the visibility mask enters the pose head with gradient
    pnp_reproj_px: float = 3.0
    pnp_iters: int = 100
    pnp_max_points: int = 1000
    pnp_min_points: int = 6
    gn_steps: int = 3  # pose="gn": Gauss-Newton steps per GRU iteration
    gn_huber_px: float = 4.0  # pose="gn": Huber threshold of the reprojection residual (px)

    def __post_init__(self) -> None:
        for k in ("enc_widths", "context_widths", "motion_dims", "pose_fc_dims", "object_ids"):
            setattr(self, k, tuple(getattr(self, k)))
        self.object_ids = tuple(int(i) for i in self.object_ids)
        self.validate()

    def validate(self) -> None:
        """Raise InputError("config.<field>", problem) for a value the network cannot be built with."""
        for k, ok in _CHOICES.items():
            if getattr(self, k) not in ok:
                raise InputError(f"config.{k}", f"must be one of {ok}, got {getattr(self, k)!r}")
        if self.crop_size % 8 or self.crop_size < 16:
            raise InputError("config.crop_size", f"must be a multiple of 8 and >= 16, got {self.crop_size}")
        if len(self.enc_widths) != 3 or len(self.motion_dims) != 4 or len(self.pose_fc_dims) != 2:
            raise InputError("config", "enc_widths needs 3, motion_dims 4, pose_fc_dims 2 values")
        if len(self.context_widths) not in (0, 3):
            raise InputError("config.context_widths", f"needs 3 values or none, got {self.context_widths}")
        if self.iters < 1 or self.corr_levels < 1 or self.corr_radius < 0:
            raise InputError("config", "iters and corr_levels must be >= 1, corr_radius >= 0")
        if self.crop_size // 8 < 2 ** (self.corr_levels - 1):
            raise InputError(
                "config.corr_levels",
                f"{self.corr_levels} levels need a crop of at least {8 * 2 ** (self.corr_levels - 1)} px",
            )
        if not self.class_agnostic and not self.object_ids:
            raise InputError("config.object_ids", "a per-class head (class_agnostic=False) needs object_ids")
        if len(set(self.object_ids)) != len(self.object_ids):
            raise InputError("config.object_ids", f"duplicate ids in {self.object_ids}")

    @property
    def context_enc_widths(self) -> tuple:
        """The context encoder's stage widths (context_widths, or enc_widths when that is empty)."""
        return self.context_widths or self.enc_widths

    @property
    def num_slots(self) -> int:
        """Number of pose-head output slots (1 when class-agnostic)."""
        return 1 if self.class_agnostic else len(self.object_ids)

    def object_index(self, obj_id: int) -> int:
        """Slot index of a BOP object id (0 for a class-agnostic head) for the model's obj_index input."""
        if self.class_agnostic:
            return 0
        try:
            return self.object_ids.index(int(obj_id))
        except ValueError:
            raise InputError(f"obj_id {obj_id}", f"not among the model's objects {self.object_ids}") from None


@dataclass
class TrainConfig:
    """Optimisation, loss weights, pseudo-initial-pose noise and augmentation (paper / authors' values).

    Loss weights: the paper writes L = sum_k gamma^(N-k) (L_pose + 0.1 L_flow) with an unnormalised
    point-matching pose loss and no mask term (w_pose=1, w_flow=0.1, w_mask=0, normalise_pose=False);
    the authors' code uses 10 * pose/diameter + 0.1 * flow + 10 * mask L1 (the defaults here).
    """

    lr: float = 4e-4
    weight_decay: float = 1e-4
    pct_start: float = 0.05  # OneCycle warm-up fraction, then linear anneal
    grad_clip: float = 10.0
    batch_size: int = 16  # paper 16 (24 on PBR/mixed)
    steps: int = 100_000
    gamma: float = 0.8
    w_pose: float = 10.0  # authors 10 (paper 1)
    w_flow: float = 0.1  # paper alpha = 0.1 = authors
    w_mask: float = 10.0  # authors 10 (paper: no mask term)
    pose_loss: str = "points"  # "points" (paper) | "disentangled" (authors)
    pose_norm: str = "l2"  # per-point distance: "l2" (paper: mean distance) | "l1" (authors)
    normalise_pose: bool = True  # divide the pose loss by the object diameter (authors)
    n_points: int = 1000  # random surface points for the pose loss (paper 1k)
    rot_std_deg: float = 15.0
    xy_std: float = 15.0  # mm
    z_std: float = 50.0  # mm
    # Share of training samples whose pseudo-initial pose is drawn with the detector protocol's smaller
    # noise (rot, xy, z std) instead: 0 = the paper's jitter only. The paper's tables refine a detector's
    # poses, so training only at 15/15/50 spends the capacity on errors larger than those it will meet.
    p_detector_noise: float = 0.0
    detector_noise: tuple = (5.0, 5.0, 20.0)
    max_angle: float = 45.0  # deg, total angle of the pseudo-initial rotation noise
    max_t: float = 200.0  # mm
    max_add: float = 1.0  # reject pseudo-initial poses with ADD > max_add * diameter
    crop_scale: tuple = (1.0, 1.25)  # training crop scale range (uniform)
    test_scale: float = 1.1
    p_background: float = 0.3  # random background on synthetic data
    hsv_jitter: tuple = (0.02, 0.3, 0.3)  # max |dh| (fraction of a turn), relative s, v jitter
    noise_std: float = 0.02  # Gaussian pixel noise (images in [0,1])
    p_blur: float = 0.2
    # Weight of a sample in the loss by how small its object is in the image: a crop whose side spans
    # fewer than small_ref_px image pixels weighs small_ref_px / side, at most small_max_weight (0 = off,
    # every sample weighs 1). The classical polish fixes the large objects; the network's pose is kept on
    # the small ones, where it is least accurate (benchmarks/polish/README.md, session 14).
    small_ref_px: float = 0.0
    small_max_weight: float = 3.0
    p_shading: float = 0.0  # other lighting on the real crop (augment.shade_lighting); 0 = off
    shading_std: float = 0.25
    amp: str = "none"  # network autocast: "none" (fp32) | "bf16" (CPU AMX / GPU) | "fp16" (CUDA, with
    # a GradScaler); set from `scflow train --precision` (runtime.py)
    seed: int = 0
    num_workers: int = 0
    log_every: int = 50
    ckpt_every: int = 1000

    def __post_init__(self) -> None:
        self.crop_scale = tuple(float(x) for x in self.crop_scale)
        self.hsv_jitter = tuple(float(x) for x in self.hsv_jitter)
        self.detector_noise = tuple(float(x) for x in self.detector_noise)
        if len(self.detector_noise) != 3:
            raise InputError(
                "config.detector_noise", f"needs 3 values (rot deg, xy mm, z mm), got {self.detector_noise}"
            )
        if not 0.0 <= self.p_detector_noise <= 1.0:
            raise InputError("config.p_detector_noise", f"must be in [0, 1], got {self.p_detector_noise}")
        if self.small_ref_px < 0 or self.small_max_weight < 1:
            raise InputError(
                "config.small_ref_px",
                f"needs small_ref_px >= 0 and small_max_weight >= 1, got {self.small_ref_px}, {self.small_max_weight}",
            )
        if self.pose_loss not in ("points", "disentangled"):
            raise InputError("config.pose_loss", f"must be 'points' or 'disentangled', got {self.pose_loss!r}")
        if self.pose_norm not in ("l1", "l2"):
            raise InputError("config.pose_norm", f"must be 'l1' or 'l2', got {self.pose_norm!r}")
        if self.amp not in ("none", "bf16", "fp16"):
            raise InputError("config.amp", f"must be 'none', 'bf16' or 'fp16', got {self.amp!r}")


def _cpu_model() -> ModelConfig:
    # Sized for the 2-core CPU: ~1.5 GFLOP per object (8 iterations) against ~75 for "paper". Wider
    # settings (feat 128, encoder 32/48/64, hidden/context 64: 4.5 GFLOP) miss the CPU time budget 3x.
    return ModelConfig(
        name="cpu",
        crop_size=128,
        feat_dim=96,
        enc_widths=(16, 32, 64),
        hidden_dim=32,
        context_dim=32,
        corr_levels=4,
        corr_radius=3,
        motion_dims=(64, 48, 32, 16),
        motion_out_dim=32,
        flow_head_dim=64,
        mask_head_dim=32,
        pose_flow_dim=16,
        pose_mask_dim=8,
        pose_conv_dim=64,
        pose_fc_dims=(256, 128),
        context_norm="batch",
    )


def _tiny_model() -> ModelConfig:
    return ModelConfig(
        name="tiny",
        crop_size=64,
        feat_dim=32,
        enc_widths=(8, 12, 16),
        hidden_dim=16,
        context_dim=16,
        corr_levels=2,
        corr_radius=2,
        motion_dims=(24, 16, 16, 8),
        motion_out_dim=16,
        flow_head_dim=24,
        mask_head_dim=16,
        pose_flow_dim=8,
        pose_mask_dim=4,
        pose_conv_dim=16,
        pose_fc_dims=(32, 16),
        iters=3,
        context_norm="group",
    )


PRESETS: dict[str, Any] = {
    "paper": lambda: (ModelConfig(), TrainConfig()),
    "cpu": lambda: (_cpu_model(), TrainConfig(batch_size=8, steps=20_000)),
    "tiny": lambda: (_tiny_model(), TrainConfig(batch_size=4, steps=200, n_points=200)),
}


def get_preset(name: str, **model_overrides: Any) -> tuple[ModelConfig, TrainConfig]:
    """Fresh (ModelConfig, TrainConfig) of a named preset; keyword overrides replace ModelConfig fields."""
    if name not in PRESETS:
        raise InputError("preset", f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    m, t = PRESETS[name]()
    if model_overrides:
        m = dataclasses.replace(m, **model_overrides)
    return m, t


def _from(cls, d: dict, where: str):
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise CheckpointError(where, f"unknown config field(s) {unknown} (checkpoint from a newer scflow?)")
    try:
        return cls(**d)
    except InputError as e:
        raise CheckpointError(where, str(e)) from None
    except TypeError as e:
        raise CheckpointError(where, f"bad config: {e}") from None


def config_to_dict(model: ModelConfig, train: TrainConfig | None = None) -> dict:
    """JSON-ready {"model": {...}, "train": {...} | None} (tuples become lists)."""
    return {"model": dataclasses.asdict(model), "train": None if train is None else dataclasses.asdict(train)}


def config_from_dict(d: dict, where: str = "checkpoint config") -> tuple[ModelConfig, TrainConfig | None]:
    """Inverse of config_to_dict; raises CheckpointError naming `where` for unknown or invalid fields."""
    if not isinstance(d, dict) or not isinstance(d.get("model"), dict):
        raise CheckpointError(where, "expected a dict with a 'model' entry")
    model = _from(ModelConfig, d["model"], where)
    train = None if d.get("train") is None else _from(TrainConfig, d["train"], where)
    return model, train


def count_parameters(module: Any, trainable_only: bool = True) -> int:
    """Number of (trainable) parameters of a torch module."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)

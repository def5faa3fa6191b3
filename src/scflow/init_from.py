"""`scflow train --init-from`: start a run from another checkpoint's weights (fine-tuning, another ablation
variant of the same architecture, or another crop size), with a fresh optimiser and schedule."""

from __future__ import annotations

import torch

from scflow.errors import CheckpointError

# Fields that do not change the weights' shapes or meaning: an ablation variant may start from another's.
_VARIANT_FIELDS = {
    "name",
    "lookup",
    "pose",
    "iters",
    "pnp_reproj_px",
    "pnp_iters",
    "pnp_max_points",
    "pnp_min_points",
    "detach_mask",
}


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
    same = (
        set(_VARIANT_FIELDS)
        | {"crop_size"}
        | ({"object_ids"} if a["class_agnostic"] and b["class_agnostic"] else set())
    )
    diff = sorted(k for k in set(a) | set(b) if k not in same and a.get(k) != b.get(k))
    if diff:
        raise CheckpointError(
            str(path), f"--init-from: architecture differs from the requested one in {', '.join(diff)}"
        )
    src = {k: v for k, v in net.state_dict().items() if not (k.startswith("pose_head.") and model.pose_head is None)}
    own = model.state_dict()
    for k, v in list(src.items()):
        if k in own and own[k].shape != v.shape and k.startswith("pose_head.") and k.endswith("fc.0.weight"):
            src[k] = _resize_flat_fc(v, own[k].shape, mcfg.pose_conv_dim)
    missing, unexpected = model.load_state_dict(src, strict=False)
    bad = [k for k in list(missing) + list(unexpected) if not k.startswith("pose_head.")]
    if bad:
        raise CheckpointError(str(path), f"--init-from: weights do not fit ({bad[:3]})")


def _resize_flat_fc(w: torch.Tensor, shape: torch.Size, channels: int) -> torch.Tensor:
    """A Linear weight (out, C*s*s) over a flattened (C,s,s) map -> (out, C*n*n) for an n x n map, such that
    the layer computes what the old one computed on the old-size version of the map:

    - larger map (n > s): each new cell takes the weight of the old cell it falls in, divided by the new
      cells per old cell; on a map that is constant within each old cell the output is the old one;
    - smaller map (n < s): each new cell takes the sum of the weights of the old cells that fall in it; on
      the old-size map that repeats each new cell, the output is the old one.

    So a head trained at one crop size starts a run at another where it left off, not from scratch."""
    out, s2, n2 = w.shape[0], w.shape[1] // channels, shape[1] // channels
    s, n = round(s2**0.5), round(n2**0.5)
    if s * s * channels != w.shape[1] or n * n * channels != shape[1] or out != shape[0]:
        raise CheckpointError("--init-from", f"pose head FC {tuple(w.shape)} cannot be resized to {tuple(shape)}")
    old = w.reshape(out, channels, s * s)
    if n >= s:
        src = _nearest_source(s, n).flatten()  # (n*n,) old cell of each new cell
        count = torch.bincount(src, minlength=s * s).to(w.dtype)  # new cells per old cell
        return (old[:, :, src] / count[src]).reshape(shape)
    dst = _nearest_source(n, s).flatten()  # (s*s,) new cell of each old cell
    return torch.zeros(out, channels, n * n, dtype=w.dtype).index_add_(2, dst, old).reshape(shape)


def _nearest_source(s: int, n: int) -> torch.Tensor:
    """(n,n) long: the index of the old s x s cell each new cell copies under nearest interpolation."""
    idx = torch.nn.functional.interpolate(
        torch.arange(s * s, dtype=torch.float32).reshape(1, 1, s, s), size=(n, n), mode="nearest"
    )
    return idx.reshape(n, n).long()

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
# Pose-head widths that --init-from may widen (never narrow), keeping what the head computes (_widen).
_WIDENABLE_FIELDS = {"pose_conv_dim", "pose_fc_dims"}


def init_weights_from(model: torch.nn.Module, path: str, mcfg) -> None:
    """Copy the weights of checkpoint `path` into `model` (built from mcfg) for --init-from.

    The architectures must agree on every ModelConfig field but the variant switches (_VARIANT_FIELDS),
    crop_size and a wider pose head (_WIDENABLE_FIELDS); the pose head is copied when both have one, and left
    at its identity initialisation when only the model has one (a PnP checkpoint as the start of a regressor
    run). Every convolution is resolution-free; only the pose head's first FC layer sees the crop size (it
    flattens the trunk's s x s map), and is carried over by `_resize_flat_fc`. A wider head gets the old
    weights in its leading channels and units and zeros where new units feed old ones (`_widen`), so it
    starts computing exactly the old pose update, with room to learn more. A wider feature encoder
    (enc_widths, with the context encoder's widths kept: context_widths = the old enc_widths) is widened the
    same way: its InstanceNorm is per channel, so the old channels' features are unchanged. Raises
    CheckpointError otherwise."""
    from scflow import checkpoint as ckpt
    from scflow.config import config_to_dict

    # Same resolution as `scflow refine --checkpoint`: a stem, a .json, a run folder or a shipped name (demo).
    net, src_cfg, _ = ckpt.load_model_for_inference(path, "cpu")
    a, b = config_to_dict(src_cfg)["model"], config_to_dict(mcfg)["model"]
    a["context_widths"], b["context_widths"] = list(src_cfg.context_enc_widths), list(mcfg.context_enc_widths)
    same = (
        set(_VARIANT_FIELDS)
        | {"crop_size"}
        | ({"object_ids"} if a["class_agnostic"] and b["class_agnostic"] else set())
        | (_WIDENABLE_FIELDS if _wider_head(src_cfg, mcfg) else set())
        | ({"enc_widths"} if _wider_encoder(src_cfg, mcfg) else set())
    )
    diff = sorted(k for k in set(a) | set(b) if k not in same and a.get(k) != b.get(k))
    if diff:
        raise CheckpointError(
            str(path),
            f"--init-from: architecture differs from the requested one in {', '.join(diff)} (the checkpoint has "
            + " ".join(f"--model-set {k}={_cli_value(a.get(k))}" for k in diff)
            + ")",
        )
    src = {k: v for k, v in net.state_dict().items() if not (k.startswith("pose_head.") and model.pose_head is None)}
    own = model.state_dict()
    for k, v in list(src.items()):
        if k not in own or own[k].shape == v.shape or not k.startswith(("pose_head.", "fnet.")):
            continue
        if k.endswith("fc.0.weight"):  # the trunk's flattened map: crop size first, then width
            c_old = src_cfg.pose_conv_dim
            n_cells = own[k].shape[1] // mcfg.pose_conv_dim
            # Channel-major flatten: the old channels' cells are the leading columns, which _widen keeps.
            v = _resize_flat_fc(v, torch.Size((v.shape[0], c_old * n_cells)), c_old)
        src[k] = _widen(v, own[k]) if v.shape != own[k].shape else v
    missing, unexpected = model.load_state_dict(src, strict=False)
    bad = [k for k in list(missing) + list(unexpected) if not k.startswith("pose_head.")]
    if bad:
        raise CheckpointError(str(path), f"--init-from: weights do not fit ({bad[:3]})")


def _wider_head(a, b) -> bool:
    """True when model config b's pose head is at least as wide as a's everywhere (conv and FC widths)."""
    fa, fb = tuple(a.pose_fc_dims), tuple(b.pose_fc_dims)

    def per_group(c: int) -> float:  # channels per GroupNorm group (model/pose_head.py: groups = c // 16)
        return c / max(1, c // 16)

    # Equal group sizes: the old channels fill whole groups, so their normalisation statistics are unchanged.
    return (
        b.pose_conv_dim >= a.pose_conv_dim
        and per_group(a.pose_conv_dim) == per_group(b.pose_conv_dim)
        and len(fa) == len(fb)
        and all(y >= x for x, y in zip(fa, fb))
    )


def _wider_encoder(a, b) -> bool:
    """True when model config b's feature encoder is a's widened (every stage at least as wide) and its
    normalisation is per channel, so that the old channels compute what they did."""
    return (
        a.feature_norm == b.feature_norm
        and b.feature_norm in ("instance", "none")
        and all(y >= x for x, y in zip(a.enc_widths, b.enc_widths))
    )


def _widen(old: torch.Tensor, fresh: torch.Tensor) -> torch.Tensor:
    """A weight `old` of a narrower layer placed in the leading slice of `fresh` (the wider layer's own
    initialisation). For a weight (out, in, ...), the new inputs' weights into the old outputs are zeroed,
    so the old outputs are what they were; new outputs keep their random weights and learn. Biases and
    GroupNorm affine parameters: old values first, the fresh ones (0 / 1) after."""
    new = fresh.clone()
    new[tuple(slice(0, n) for n in old.shape)] = old
    if old.dim() >= 2 and fresh.shape[1] > old.shape[1]:
        new[: old.shape[0], old.shape[1] :] = 0
    return new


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


def _cli_value(v) -> str:
    """A config value as `--model-set KEY=VALUE` takes it (tuples comma-separated)."""
    if isinstance(v, (list, tuple)):
        return ",".join(str(x) for x in v)
    return str(v).lower() if isinstance(v, bool) else str(v)

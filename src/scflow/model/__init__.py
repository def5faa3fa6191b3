"""The SCFlow network: encoders, correlation, recurrent update, pose head, PnP path."""

from torch import nn

from scflow.config import ModelConfig, count_parameters
from scflow.model.scflow import SCFlow


def build_model(cfg: ModelConfig) -> SCFlow:
    """A freshly initialised SCFlow for `cfg`."""
    return SCFlow(cfg)


def parameter_summary(model: nn.Module) -> dict[str, int]:
    """Trainable parameters per top-level submodule plus "total" (for logs and the README)."""
    out = {name: count_parameters(m) for name, m in model.named_children()}
    out["total"] = count_parameters(model)
    return out


__all__ = ["SCFlow", "build_model", "count_parameters", "parameter_summary", "ModelConfig"]

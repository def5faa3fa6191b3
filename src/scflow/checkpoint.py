"""Checkpoints: weights in safetensors, everything else in JSON; never pickle.

A checkpoint is named by its stem, e.g. `RUN/last`, and its JSON `RUN/last.json` holds: format,
architecture, model config, objects (ids, diameters, symmetric flags), step, novel_objects (a class-agnostic
checkpoint meant for unseen objects; absent in older files = false), train config, the SHA-256 of each
tensor file, the optimiser/scheduler structure (scalars).
- Inference checkpoints (no optimiser): `<stem>.safetensors`, the model state dict. The pair may be
  copied or renamed together.
- Training checkpoints, rewritten every few minutes: `<stem>-<step>.safetensors` and
  `<stem>-<step>.optim.safetensors` (optimiser tensors, RNG states), named by the JSON's `weights_file` /
  `optimizer_file`. The JSON is renamed into place last and older step files are removed after it, so a
  kill at any moment leaves a loadable checkpoint; the SHA-256 catches a truncated or corrupted copy.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from scflow.errors import CheckpointError
from scflow.io_utils import atomic_path, write_json_atomic

FORMAT = "scflow-checkpoint"
FORMAT_VERSION = 1
ARCH = "scflow"


@dataclass
class CheckpointMeta:
    """What a checkpoint says about itself. Also readable as a mapping (`meta["object_ids"]`)."""

    object_ids: list[int]
    diameters: list[float]
    symmetric: list[bool]
    step: int = 0
    train_config: dict = field(default_factory=dict)
    model_config: dict = field(default_factory=dict)
    sha256: str = ""
    path: str = ""
    extra: dict = field(default_factory=dict)
    # A class-agnostic checkpoint meant for objects it was not trained on (`scflow train --novel-objects`).
    # A record only: refinement accepts any object id on every class-agnostic checkpoint
    # (Refiner.check_objects). JSONs written before the field existed read as False.
    novel_objects: bool = False

    def __getitem__(self, key: str) -> Any:
        return getattr(self, key)

    def get(self, key: str, default: Any = None) -> Any:
        return getattr(self, key, default)

    def to_json(self) -> dict:
        return {
            "object_ids": [int(i) for i in self.object_ids],
            "diameters": [float(d) for d in self.diameters],
            "symmetric": [bool(s) for s in self.symmetric],
            "step": int(self.step),
            "novel_objects": bool(self.novel_objects),
        }


def inference_record(meta) -> dict:
    """meta.extra["inference"]: what a checkpoint recommends at refinement time (e.g. {"cycles": 2,
    "polish": "dis"}, written at export from measured held-out accuracy), {} when absent or malformed."""
    extra = getattr(meta, "extra", None) or {}
    inf = extra.get("inference") if isinstance(extra, dict) else None
    return inf if isinstance(inf, dict) else {}


def checkpoint_stem(path: str | os.PathLike) -> Path:
    """`RUN/last`, `RUN/last.json` or `RUN/last.safetensors` -> `RUN/last`."""
    p = Path(path)
    for suffix in (".optim.safetensors", ".safetensors", ".json"):
        if p.name.endswith(suffix):
            return p.with_name(p.name[: -len(suffix)])
    return p


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# ------------------------------------------------------------------------------------------ optimiser
def _split_optimizer_state(sd: dict) -> tuple[dict[str, torch.Tensor], dict]:
    """optimizer.state_dict() -> (flat tensors "state.<param>.<name>", JSON-able remainder)."""
    tensors, scalars = {}, {}
    for pid, st in sd["state"].items():
        entry = {}
        for name, v in st.items():
            if torch.is_tensor(v):
                tensors[f"state.{pid}.{name}"] = v.detach().cpu().contiguous()
            else:
                entry[name] = v
        scalars[str(pid)] = entry
    groups = [{k: (list(v) if isinstance(v, tuple) else v) for k, v in g.items()} for g in sd["param_groups"]]
    return tensors, {"state_scalars": scalars, "param_groups": groups, "state_ids": [str(k) for k in sd["state"]]}


def _join_optimizer_state(tensors: dict[str, torch.Tensor], info: dict) -> dict:
    state: dict[int, dict] = {int(k): dict(v) for k, v in info["state_scalars"].items()}
    for key, v in tensors.items():
        if key.startswith("state."):
            _, pid, name = key.split(".", 2)
            state.setdefault(int(pid), {})[name] = v
    groups = [{k: (tuple(v) if k == "betas" else v) for k, v in g.items()} for g in info["param_groups"]]
    return {"state": state, "param_groups": groups}


def _rng_tensors() -> dict[str, torch.Tensor]:
    out = {"rng.torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            out[f"rng.cuda.{i}"] = s
    return out


# ------------------------------------------------------------------------------------------ saving
def save_checkpoint(
    path_stem: str | os.PathLike,
    model: torch.nn.Module,
    model_cfg: Any,
    meta: CheckpointMeta | dict,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler: Any = None,
    extra: dict | None = None,
) -> Path:
    """Write `<stem>.safetensors` (+ `<stem>.optim.safetensors`) and `<stem>.json`; returns the JSON path.

    meta: CheckpointMeta or a dict with object_ids, diameters, symmetric, step, train_config[, novel_objects].
    extra: JSON-able training state (e.g. data cursor, elapsed time) returned as meta.extra on load.
    """
    from scflow.config import config_to_dict

    stem = checkpoint_stem(path_stem)
    if isinstance(meta, dict):
        meta = CheckpointMeta(**{k: v for k, v in meta.items() if k in CheckpointMeta.__dataclass_fields__})
    if len(meta.object_ids) != len(meta.diameters) or len(meta.object_ids) != len(meta.symmetric):
        raise ValueError("save_checkpoint: object_ids, diameters and symmetric must have equal lengths")
    if meta.novel_objects and not getattr(model_cfg, "class_agnostic", False):
        raise ValueError("save_checkpoint: novel_objects needs a class-agnostic model (one pose-head slot)")
    train = meta.train_config
    train = dataclasses.asdict(train) if dataclasses.is_dataclass(train) else dict(train or {})
    net = getattr(model, "module", model)  # unwrap DDP
    weights = {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    doc: dict[str, Any] = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "arch": ARCH,
        "model_config": config_to_dict(model_cfg)["model"],
        "train_config": train,
        **meta.to_json(),
        "extra": extra or {},
    }
    # A training checkpoint is rewritten in place every few minutes. Its tensors go to step-named files and
    # the JSON, renamed last, names them: a kill at any moment leaves the previous JSON and the files it
    # names intact. Inference checkpoints (no optimiser) keep the plain <stem>.safetensors name.
    tag = f"-{int(meta.step):07d}" if optimizer is not None else ""
    w_path = stem.with_name(f"{stem.name}{tag}.safetensors")
    o_path = stem.with_name(f"{stem.name}{tag}.optim.safetensors")
    if optimizer is not None:  # an inference pair keeps the default names, so it may be renamed as a pair
        doc["weights_file"], doc["optimizer_file"] = w_path.name, o_path.name
    with atomic_path(w_path) as tmp_w:
        save_tensors(weights, tmp_w, metadata={"format": FORMAT, "arch": ARCH})
        doc["sha256"] = sha256_file(tmp_w)
        if optimizer is not None:
            tensors, info = _split_optimizer_state(optimizer.state_dict())
            tensors.update(_rng_tensors())
            with atomic_path(o_path) as tmp_o:
                save_tensors(tensors, tmp_o)
                doc["optimizer"] = info
                doc["optimizer_sha256"] = sha256_file(tmp_o)
                doc["scheduler"] = _jsonable(scheduler.state_dict()) if scheduler is not None else None
    json_path = stem.with_name(stem.name + ".json")
    write_json_atomic(json_path, doc)
    if optimizer is not None:  # files of earlier saves of this stem are no longer referenced
        keep = {w_path.name, o_path.name}
        for old in stem.parent.glob(f"{stem.name}-*.safetensors"):
            if old.name not in keep and old.name[len(stem.name) + 1 :].split(".")[0].isdigit():
                old.unlink(missing_ok=True)
    return json_path


def _tensor_file(stem: Path, doc: dict, key: str, default: str) -> Path:
    """The tensor file a checkpoint JSON names, confined to the JSON's folder (a JSON from an untrusted
    folder cannot point the loader anywhere else)."""
    name = doc.get(key, default)
    if (
        not isinstance(name, str)
        or not name
        or "/" in name
        or "\\" in name
        or name in (".", "..")
        or not name.endswith(".safetensors")
    ):
        raise CheckpointError(
            str(stem) + ".json",
            f"field {key!r} must be a .safetensors file name in the checkpoint's folder, got {name!r}",
        )
    return stem.with_name(name)


def save_tensors(tensors: dict[str, torch.Tensor], path: str | os.PathLike, metadata: dict | None = None) -> None:
    """safetensors file with the `__metadata__` keys sorted: safetensors keeps them in a hash map whose
    order changes from process to process, so without this identical trainings give different bytes
    (and SHA-256). The tensor entries and data are left exactly as safetensors laid them out."""
    from safetensors.torch import save

    raw = save(tensors, metadata={str(k): str(v) for k, v in (metadata or {}).items()} or None)
    n = int.from_bytes(raw[:8], "little")
    header = json.loads(raw[8 : 8 + n])
    meta = header.pop("__metadata__", None)
    ordered = {"__metadata__": dict(sorted(meta.items()))} if meta else {}
    ordered.update(header)
    text = json.dumps(ordered, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)  # safetensors pads the header to 8 bytes so the data stays aligned
    with open(path, "wb") as f:
        f.write(len(text).to_bytes(8, "little"))
        f.write(text)
        f.write(memoryview(raw)[8 + n :])


def _jsonable(obj: Any) -> Any:
    """Scheduler state -> JSON (tuples to lists); refuses anything that would need pickle."""
    try:
        return json.loads(json.dumps(obj))
    except TypeError as err:
        raise CheckpointError("scheduler state", f"not JSON-serialisable ({err})") from None


# ------------------------------------------------------------------------------------------ loading
def read_checkpoint_json(path: str | os.PathLike) -> tuple[Path, dict]:
    """Read and validate `<stem>.json` -> (stem, document). Raises CheckpointError."""
    stem = checkpoint_stem(path)
    jpath = stem.with_name(stem.name + ".json")
    if not jpath.is_file():
        raise CheckpointError(jpath, "checkpoint JSON not found (weights load only from .safetensors + .json)")
    try:
        doc = json.loads(jpath.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CheckpointError(jpath, f"unreadable checkpoint JSON ({type(err).__name__}: {err})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise CheckpointError(jpath, f"not an scflow checkpoint (format field is not {FORMAT!r})")
    if doc.get("arch") != ARCH:
        raise CheckpointError(jpath, f"architecture {doc.get('arch')!r}, expected {ARCH!r}")
    if int(doc.get("version", -1)) > FORMAT_VERSION:
        raise CheckpointError(jpath, f"format version {doc.get('version')} is newer than this scflow reads")
    for key in ("model_config", "object_ids", "diameters", "symmetric", "sha256"):
        if key not in doc:
            raise CheckpointError(jpath, f"missing field {key!r}")
    if not (len(doc["object_ids"]) == len(doc["diameters"]) == len(doc["symmetric"])):
        raise CheckpointError(jpath, "object_ids, diameters and symmetric have different lengths")
    return stem, doc


def _load_tensors(path: Path, expected_sha: str | None) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    if not path.is_file():
        raise CheckpointError(path, "file not found")
    if expected_sha is not None:
        got = sha256_file(path)
        if got != expected_sha:
            raise CheckpointError(
                path,
                f"SHA-256 mismatch (file {got[:12]}..., JSON says "
                f"{str(expected_sha)[:12]}...): truncated, corrupted or from another save",
            )
    try:
        return load_file(str(path))
    except Exception as err:  # safetensors raises its own error types for bad headers / short files
        raise CheckpointError(path, f"not a valid safetensors file ({type(err).__name__}: {err})") from None


def _build_model(doc: dict, jpath: str, model_cfg: Any = None):
    from scflow.config import config_from_dict
    from scflow.model.scflow import SCFlow

    if model_cfg is None:
        model_cfg, _ = config_from_dict({"model": doc["model_config"]}, where=f"{jpath} model_config")
    try:
        return SCFlow(model_cfg), model_cfg
    except Exception as err:  # a config this version validates but cannot build
        raise CheckpointError(jpath, f"cannot build the model from model_config ({err})") from None


def load_state_strict(model: torch.nn.Module, weights: dict[str, torch.Tensor], where: str) -> None:
    """load_state_dict that reports missing / unexpected / mis-shaped keys as one-line CheckpointError."""
    own = model.state_dict()
    missing = [k for k in own if k not in weights]
    unexpected = [k for k in weights if k not in own]
    shapes = [
        f"{k} {tuple(weights[k].shape)} vs {tuple(v.shape)}"
        for k, v in own.items()
        if k in weights and tuple(weights[k].shape) != tuple(v.shape)
    ]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing keys (e.g. {missing[0]})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected keys (e.g. {unexpected[0]})")
        if shapes:
            parts.append(f"{len(shapes)} shape mismatches (e.g. {shapes[0]})")
        raise CheckpointError(where, "weights do not fit the model (another architecture?): " + "; ".join(parts))
    model.load_state_dict(weights, strict=True)


def _meta_from_doc(doc: dict, stem: Path) -> CheckpointMeta:
    return CheckpointMeta(
        object_ids=[int(i) for i in doc["object_ids"]],
        diameters=[float(d) for d in doc["diameters"]],
        symmetric=[bool(s) for s in doc["symmetric"]],
        step=int(doc.get("step", 0)),
        train_config=doc.get("train_config") or {},
        model_config=doc["model_config"],
        sha256=doc["sha256"],
        path=str(stem),
        extra=doc.get("extra") or {},
        novel_objects=bool(doc.get("novel_objects", False)),
    )


def load_checkpoint(path: str | os.PathLike, device: str | torch.device = "cpu", expected_config: Any = None):
    """Load `<stem>.json` + `<stem>.safetensors` -> (model on device, model_cfg, CheckpointMeta).

    The weights' SHA-256 must equal the one in the JSON. When expected_config is given (resume), the
    checkpoint's model config must equal it. Raises CheckpointError with a one-line message otherwise.
    """
    from scflow.config import config_to_dict

    stem, doc = read_checkpoint_json(path)
    jpath = str(stem) + ".json"
    if expected_config is not None:
        want = json.loads(json.dumps(config_to_dict(expected_config)["model"]))
        if want != doc["model_config"]:
            diff = sorted(k for k in set(want) | set(doc["model_config"]) if want.get(k) != doc["model_config"].get(k))
            raise CheckpointError(jpath, f"model config differs from the requested one in {', '.join(diff)}")
    model, cfg = _build_model(doc, jpath)
    w_path = _tensor_file(stem, doc, "weights_file", stem.name + ".safetensors")
    weights = _load_tensors(w_path, doc["sha256"])
    load_state_strict(model, weights, str(w_path))
    return model.to(device), cfg, _meta_from_doc(doc, stem)


def load_training_state(
    path: str | os.PathLike, optimizer: torch.optim.Optimizer | None, scheduler: Any = None, restore_rng: bool = True
) -> dict:
    """Restore optimiser, scheduler and RNG state from a training checkpoint; returns the JSON document."""
    stem, doc = read_checkpoint_json(path)
    if optimizer is not None:
        if "optimizer" not in doc:
            raise CheckpointError(str(stem) + ".json", "no optimiser state: not a training checkpoint")
        o_path = _tensor_file(stem, doc, "optimizer_file", stem.name + ".optim.safetensors")
        tensors = _load_tensors(o_path, doc.get("optimizer_sha256"))
        try:
            optimizer.load_state_dict(_join_optimizer_state(tensors, doc["optimizer"]))
        except (ValueError, KeyError, RuntimeError) as err:
            raise CheckpointError(str(o_path), f"optimiser state does not fit ({err})") from None
        if restore_rng and "rng.torch" in tensors:
            torch.set_rng_state(tensors["rng.torch"])
            if torch.cuda.is_available():
                cuda = [tensors[k] for k in sorted(tensors) if k.startswith("rng.cuda.")]
                if cuda and len(cuda) == torch.cuda.device_count():
                    torch.cuda.set_rng_state_all(cuda)
    if scheduler is not None and doc.get("scheduler") is not None:
        scheduler.load_state_dict(doc["scheduler"])
    return doc


# Shipped checkpoints by name: name -> stem inside scflow/assets.
SHIPPED = {"demo": "demo_refiner"}


def _assets_root() -> Path | None:
    from importlib import resources

    try:
        return Path(str(resources.files("scflow") / "assets"))
    except (ModuleNotFoundError, TypeError):
        return None


def _named_checkpoint(name: str) -> Path | None:
    """A bare name (e.g. 'demo') -> the JSON of a checkpoint shipped in scflow/assets, if installed:
    assets/<SHIPPED[name]>.json (demo: assets/demo_refiner.json + .safetensors), else
    assets/<name>.json, assets/checkpoints/<name>.json or assets/<name>/last.json."""
    root = _assets_root()
    if root is None:
        return None
    cands = [root / f"{SHIPPED[name]}.json"] if name in SHIPPED else []
    cands += [root / f"{name}.json", root / "checkpoints" / f"{name}.json", root / name / "last.json"]
    for cand in cands:
        if cand.is_file():
            return cand
    return None


def load_model_for_inference(path_or_name: str | os.PathLike, device: str | torch.device = "cpu"):
    """Checkpoint path (stem, .json or .safetensors) or a shipped name -> (model.eval(), model_cfg, meta)."""
    p = Path(path_or_name)
    stem = checkpoint_stem(p)
    if not stem.with_name(stem.name + ".json").is_file() and p.is_dir() and (p / "last.json").is_file():
        stem = p / "last"
    elif not stem.with_name(stem.name + ".json").is_file():
        named = _named_checkpoint(str(path_or_name)) if os.sep not in str(path_or_name) else None
        if named is None:
            if str(path_or_name) in SHIPPED:
                where = (_assets_root() or Path("scflow/assets")) / SHIPPED[str(path_or_name)]
                raise CheckpointError(
                    path_or_name,
                    f"the {path_or_name} checkpoint is not installed (expected "
                    f"{where}.json and .safetensors); pass --checkpoint PATH",
                )
            raise CheckpointError(
                path_or_name,
                "no such checkpoint (expected <stem>.json + <stem>.safetensors, "
                "a run directory with last.json, or a shipped name)",
            )
        stem = checkpoint_stem(named)
    model, cfg, meta = load_checkpoint(stem, device)
    model.eval()
    for prm in model.parameters():
        prm.requires_grad_(False)
    return model, cfg, meta


def export_checkpoint(src: str | os.PathLike, dst_stem: str | os.PathLike, extra: dict | None = None) -> Path:
    """Copy a (training) checkpoint as an inference checkpoint `<dst_stem>.safetensors` + `.json`: the
    weights, config and objects only, no optimiser state. Returns the JSON path."""
    model, cfg, meta = load_checkpoint(src, "cpu")
    keep = {
        k: getattr(meta, k) for k in ("object_ids", "diameters", "symmetric", "step", "train_config", "novel_objects")
    }
    return save_checkpoint(dst_stem, model, cfg, keep, extra={**meta.extra, **(extra or {})})

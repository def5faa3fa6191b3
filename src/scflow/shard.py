"""Sharding `scflow refine` across processes and merging the shard CSVs.

An input CSV's distinct images, sorted by (scene_id, im_id), are numbered 0, 1, ...; shard i of n refines
the images whose number k has k % n == i (every row of an image stays in one shard, so the per-image
`time` column is that of one process). The merged CSV of all shards holds the same rows, in the same
order, as a single unsharded run (given the initial CSV), and refuses shards that overlap.

Under torchrun (RANK/WORLD_SIZE in the environment) every rank runs the same command line, so shard i
writes `OUT.shard-i-of-n.csv`; after a barrier rank 0 merges them into OUT.csv and removes them.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

from scflow.errors import InputError


@dataclass(frozen=True)
class ShardSpec:
    """Shard `index` of `count` (0 <= index < count); `launched` when it came from torchrun's env."""

    index: int
    count: int
    launched: bool = False

    def __str__(self) -> str:
        return f"{self.index}/{self.count}"


def env_world(env: Mapping[str, str] | None = None) -> tuple[int, int, int]:
    """(rank, world_size, local_rank) from torchrun's environment; (0, 1, 0) outside torchrun."""
    env = os.environ if env is None else env
    try:
        return int(env.get("RANK", "0")), int(env.get("WORLD_SIZE", "1")), int(env.get("LOCAL_RANK", "0"))
    except ValueError:
        raise InputError("RANK/WORLD_SIZE", "environment variables are not integers") from None


def parse_shard(text: str | None, env: Mapping[str, str] | None = None) -> ShardSpec | None:
    """'i/n' -> ShardSpec(i, n); 'auto' or None -> from RANK/WORLD_SIZE when WORLD_SIZE > 1, else None."""
    if text is None or text == "auto":
        rank, world, _ = env_world(env)
        if world <= 1:
            return None
        if not 0 <= rank < world:
            raise InputError("RANK", f"{rank} is not in [0, WORLD_SIZE={world})")
        return ShardSpec(rank, world, launched=True)
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", str(text))
    if not m:
        raise InputError("--shard", f"expected I/N (e.g. 0/4) or auto, got {text!r}")
    i, n = int(m.group(1)), int(m.group(2))
    if n < 1 or not 0 <= i < n:
        raise InputError("--shard", f"need 0 <= I < N, got {i}/{n}")
    return ShardSpec(i, n)


def image_keys(estimates: Sequence) -> list[tuple[int, int]]:
    """Distinct (scene_id, im_id) of the rows, sorted: the numbering that shards are cut from."""
    return sorted({(int(e.scene_id), int(e.im_id)) for e in estimates})


def shard_rows(estimates: Sequence, spec: ShardSpec | None) -> list[int]:
    """Row indices (input order) of the images in shard `spec` (all rows when spec is None)."""
    if spec is None:
        return list(range(len(estimates)))
    number = {k: j for j, k in enumerate(image_keys(estimates))}
    return [r for r, e in enumerate(estimates) if number[(int(e.scene_id), int(e.im_id))] % spec.count == spec.index]


def shard_path(out: str | os.PathLike, spec: ShardSpec) -> Path:
    """Where a torchrun-launched shard writes: OUT.csv -> OUT.shard-i-of-n.csv (same folder)."""
    out = Path(out)
    stem, suffix = (out.stem, out.suffix) if out.suffix else (out.name, ".csv")
    return out.with_name(f"{stem}.shard-{spec.index}-of-{spec.count}{suffix}")


def merge_estimates(shards: Sequence[tuple[str, list]], init: list | None = None, init_where: str = "init") -> list:
    """Merge the rows of several shard CSVs -> one list.

    shards: (name, rows) per shard. An image (scene_id, im_id) found in two shards is an InputError
    naming both. With `init` (the rows the shards were cut from) the result is in init's order and every
    init row must be covered exactly once with the same (scene, image, object); without it, images are
    sorted by (scene_id, im_id), each keeping its shard's row order.
    """
    owner: dict[tuple[int, int], int] = {}  # by position: the same file given twice is an overlap too
    rows_of: dict[tuple[int, int], list] = {}
    for pos, (name, rows) in enumerate(shards):
        for e in rows:
            key = (int(e.scene_id), int(e.im_id))
            if owner.setdefault(key, pos) != pos:
                raise InputError(
                    name, f"scene {key[0]} image {key[1]} is also in {shards[owner[key]][0]}: shards overlap"
                )
            rows_of.setdefault(key, []).append(e)
    if init is None:
        return [e for key in sorted(rows_of) for e in rows_of[key]]
    out, used = [], {k: 0 for k in rows_of}
    for r, e in enumerate(init):
        key = (int(e.scene_id), int(e.im_id))
        got = rows_of.get(key)
        if got is None:
            raise InputError(f"{init_where}: row {r + 1}", f"scene {key[0]} image {key[1]} is in no shard")
        j = used[key]
        if j >= len(got) or int(got[j].obj_id) != int(e.obj_id):
            raise InputError(
                shards[owner[key]][0],
                f"scene {key[0]} image {key[1]}: rows do not match "
                f"{init_where} (row {r + 1}, obj {e.obj_id}); was this shard cut from another CSV?",
            )
        out.append(got[j])
        used[key] = j + 1
    extra = [k for k, n in used.items() if n != len(rows_of[k])]
    if extra:
        k = extra[0]
        raise InputError(
            shards[owner[k]][0], f"scene {k[0]} image {k[1]} has {len(rows_of[k])} rows, {init_where} has {used[k]}"
        )
    return out


def merge_shard_csvs(
    out: str | os.PathLike, shard_csvs: Sequence[str | os.PathLike], init_csv: str | os.PathLike | None = None
) -> int:
    """Read the shard CSVs, merge them (see merge_estimates) and write `out` atomically; -> rows written."""
    from scflow.bop.results import read_results_csv, write_results_csv

    if not shard_csvs:
        raise InputError("--merge", "give at least one shard CSV")
    shards = []
    for p in shard_csvs:
        if not Path(p).is_file():
            raise InputError(p, "shard CSV not found")
        shards.append((str(p), read_results_csv(p)))
    init = None
    if init_csv is not None:
        if not Path(init_csv).is_file():
            raise InputError(init_csv, "initial-pose CSV not found")
        init = read_results_csv(init_csv)
    merged = merge_estimates(shards, init, str(init_csv))
    write_results_csv(out, merged)
    return len(merged)


def barrier(timeout_h: float = 24.0) -> None:
    """Wait for every torchrun rank (gloo process group, created on first use; a no-op outside torchrun).

    A rank that fails makes torchrun stop the others, so the long timeout only bounds a hung rank.
    """
    import datetime

    import torch.distributed as dist

    if env_world()[1] <= 1:
        return
    if not dist.is_initialized():
        dist.init_process_group("gloo", timeout=datetime.timedelta(hours=timeout_h))
    dist.barrier()


def finish_distributed() -> None:
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def shard_warn(rows: Sequence[int], warn=None):
    """A refine_estimates `warn` that renumbers 'row N' of the shard's rows to the input CSV's row."""
    import sys

    def emit(msg: str) -> None:
        msg = re.sub(
            r"\brow (\d+)\b",
            lambda m: f"row {rows[int(m.group(1)) - 1] + 1}" if 0 < int(m.group(1)) <= len(rows) else m.group(0),
            msg,
            count=1,
        )
        if warn is not None:
            warn(msg)
        else:
            from tqdm import tqdm

            tqdm.write(msg, file=sys.stderr)

    return emit


def shard_device(device: str, spec: ShardSpec | None) -> str:
    """One GPU per torchrun rank: 'auto'/'cuda' -> 'cuda:LOCAL_RANK' when launched and CUDA is there."""
    if spec is None or not spec.launched or device not in ("auto", "cuda"):
        return device
    import torch

    if not torch.cuda.is_available():
        return "cpu" if device == "auto" else device
    return f"cuda:{env_world()[2] % torch.cuda.device_count()}"


def finish_launched(out: str | os.PathLike, spec: ShardSpec, init_csv: str | os.PathLike) -> int | None:
    """After every torchrun rank wrote its shard: rank 0 merges them into `out` and removes them.
    -> rows merged on rank 0, None on the other ranks."""
    try:
        barrier()
        if spec.index != 0:
            return None
        parts = [shard_path(out, ShardSpec(i, spec.count)) for i in range(spec.count)]
        n = merge_shard_csvs(out, parts, init_csv)
        for p in parts:
            p.unlink(missing_ok=True)
        return n
    finally:
        finish_distributed()

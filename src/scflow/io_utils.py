"""Atomic file writing: outputs appear complete or not at all (write to a temp file, fsync, rename)."""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_MODE = 0o666 & ~_umask()  # what open() would give: mkstemp's 0600 would hide outputs from other users


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, fsync: bool = True) -> Iterator[Path]:
    """Yield a temporary path next to `path`; on success it is renamed onto `path`, on error removed.

    fsync=False skips the flush to disk (bulk dataset writes): the rename alone still guarantees that an
    interrupted run leaves either the old file or none, only a power cut could lose the content.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.chmod(tmp_path, _MODE)
        if fsync:
            with open(tmp_path, "rb") as f:
                os.fsync(f.fileno())
        os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_bytes_atomic(path: str | os.PathLike, data: bytes, fsync: bool = True) -> None:
    with atomic_path(path, fsync=fsync) as tmp:
        tmp.write_bytes(data)


def write_json_atomic(path: str | os.PathLike, obj: Any, indent: int | None = 2) -> None:
    write_text_atomic(path, json.dumps(obj, indent=indent, allow_nan=False) + "\n")


def merge_results(out: str | os.PathLike, key: str, entry: Any, report) -> str:
    """A benchmark's results pair OUT.json / OUT.md: entry `key` of OUT.json set to `entry` (the others kept),
    then OUT.md rewritten as report(doc); both atomic -> that markdown."""
    out = Path(out)
    jpath, mpath = out.with_suffix(".json"), out.with_suffix(".md")
    doc = json.loads(jpath.read_text()) if jpath.is_file() else {}
    doc[key] = entry
    md = report(doc)
    write_json_atomic(jpath, doc)
    write_text_atomic(mpath, md)
    return md


def check_output_file(path: str | os.PathLike) -> Path:
    """Fail early, before any work, when a file cannot be written at `path` -> the path.

    Raises InputError naming the path when it is an existing directory, when the nearest existing
    ancestor is not a directory (a file in the way), or when that ancestor is not writable (the missing
    folders in between are created by the atomic writer later)."""
    from scflow.errors import InputError

    p = Path(path)
    if p.is_dir():
        raise InputError(p, "is a directory; give a file path")
    parent = p.parent
    while not parent.exists():
        if parent == parent.parent:
            break
        parent = parent.parent
    if not parent.is_dir():
        raise InputError(p, f"cannot create it: {parent} is not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(p, f"cannot create it: {parent} is not writable")
    return p

"""BOP JSON files: loading with int keys, and saving in the toolkit's layout (one entry per line)."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from scflow.errors import BopFormatError
from scflow.io_utils import write_text_atomic


def _int_keys(d: dict) -> dict:
    return {int(k) if isinstance(k, str) and k.lstrip("-").isdigit() else k: v for k, v in d.items()}


def load_json(path: str | os.PathLike, keys_to_int: bool = True) -> Any:
    """Load a JSON file; digit-string keys become ints (as the toolkit's `load_json(keys_to_int=True)`).

    Raises BopFormatError naming the file (and line:column for a syntax error)."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise BopFormatError(str(path), "file not found") from None
    except (OSError, UnicodeDecodeError) as err:
        raise BopFormatError(str(path), f"cannot read: {err}") from None
    try:
        return json.loads(text, object_hook=_int_keys if keys_to_int else None)
    except json.JSONDecodeError as err:
        raise BopFormatError(f"{path}:{err.lineno}", f"invalid JSON: {err.msg} (column {err.colno})") from None


def _plain(obj: Any) -> Any:
    """numpy scalars/arrays -> Python numbers/lists; refuse NaN/inf (not valid JSON)."""
    if hasattr(obj, "tolist"):
        obj = obj.tolist()
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        raise ValueError(f"cannot save {obj} in JSON")
    return obj


def _sort_key(k: Any) -> tuple:
    return (0, k, "") if isinstance(k, int) else (1, 0, str(k))


def dumps_bop(obj: Any) -> str:
    """The toolkit's `save_json` layout: a dict/list on one line per entry, keys sorted (ints numerically)."""
    obj = _plain(obj)
    if isinstance(obj, dict):
        items = sorted(obj.items(), key=lambda kv: _sort_key(kv[0]))
        body = ",\n".join(f"  {json.dumps(str(k))}: {json.dumps(v, sort_keys=True)}" for k, v in items)
        return "{\n" + body + ("\n" if body else "") + "}"
    if isinstance(obj, list):
        body = ",\n".join(f"  {json.dumps(v, sort_keys=True)}" for v in obj)
        return "[\n" + body + ("\n" if body else "") + "]"
    return json.dumps(obj, sort_keys=True)


def save_json(path: str | os.PathLike, obj: Any) -> None:
    """Write `obj` atomically in BOP style (see `dumps_bop`)."""
    write_text_atomic(path, dumps_bop(obj) + "\n")


def numbers(value: Any, n: int, where: str, what: str) -> np.ndarray:
    """`value` as n finite float64 numbers, else BopFormatError(where, ...) naming the field `what`."""
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise BopFormatError(where, f"'{what}' must be {n} numbers") from None
    if arr.size != n:
        raise BopFormatError(where, f"'{what}' must be {n} numbers, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise BopFormatError(where, f"'{what}' has NaN or infinite values")
    return arr

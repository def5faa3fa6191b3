"""BOP19 results CSV: `scene_id,im_id,obj_id,score,R,t,time`, R row-major (9 numbers), t in mm (3 numbers),
time in seconds per image (-1 = unknown). Reading checks every row; writing is atomic."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

from scflow.errors import BopFormatError, InputError
from scflow.io_utils import write_text_atomic

HEADER = "scene_id,im_id,obj_id,score,R,t,time"
TIME_TOLERANCE_S = 0.001  # the toolkit's check_consistent_timings
ROT_TOLERANCE = 1e-3
METRES_MAX_Z = 5.0  # mm: no real camera sees an object this close, so every |t_z| below it means metres


@dataclass
class PoseEstimate:
    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray  # (3,3) float64, model -> camera
    t: np.ndarray  # (3,) float64 mm
    time: float = -1.0


def _ints(fields: list[str], where: str) -> list[int]:
    out = []
    for name, s in zip(("scene_id", "im_id", "obj_id"), fields):
        try:
            v = int(s.strip())
        except ValueError:
            raise BopFormatError(where, f"{name} '{s.strip()}' is not an integer") from None
        if v < 0:
            raise BopFormatError(where, f"{name} {v} is negative")
        out.append(v)
    return out


def _floats(s: str, n: int, where: str, name: str) -> np.ndarray:
    parts = s.split()
    if len(parts) != n:
        raise BopFormatError(where, f"{name} must have {n} space-separated numbers, got {len(parts)}")
    try:
        arr = np.array([float(p) for p in parts], dtype=np.float64)
    except ValueError:
        raise BopFormatError(where, f"{name} '{s.strip()[:60]}' holds a non-number") from None
    if not np.all(np.isfinite(arr)):
        raise BopFormatError(where, f"{name} has NaN or infinite values")
    return arr


def check_rotation(R: np.ndarray, where: str, tol: float = ROT_TOLERANCE) -> None:
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    if err > tol:
        raise BopFormatError(where, f"R is not orthonormal (max |R R^T - I| = {err:.3g})")
    det = float(np.linalg.det(R))
    if abs(det - 1.0) > 10 * tol:
        raise BopFormatError(where, f"R has determinant {det:.4g}, not +1 (a reflection?)")


def parse_results_lines(lines: Iterable[str], name: str = "<results>") -> list[PoseEstimate]:
    """Parse results lines (header optional, blank lines ignored); `name` is used in error messages."""
    ests: list[PoseEstimate] = []
    seen: dict[str, int] = {}
    times: dict[tuple[int, int], tuple[float, int]] = {}
    for lineno, raw in enumerate(lines, start=1):
        line = raw.strip()
        if not line or (not ests and lineno == 1 and line.replace(" ", "").startswith("scene_id")):
            continue
        where = f"{name}:{lineno}"
        fields = line.split(",")
        if len(fields) != 7:
            raise BopFormatError(where, f"expected 7 comma-separated fields ({HEADER}), got {len(fields)}")
        key = ",".join(f.strip() for f in fields)
        if key in seen:
            raise BopFormatError(where, f"duplicate of line {seen[key]}")
        seen[key] = lineno
        scene_id, im_id, obj_id = _ints(fields[:3], where)
        score = _floats(fields[3], 1, where, "score")[0]
        R = _floats(fields[4], 9, where, "R").reshape(3, 3)
        t = _floats(fields[5], 3, where, "t")
        time = _floats(fields[6], 1, where, "time")[0]
        check_rotation(R, where)
        first = times.setdefault((scene_id, im_id), (time, lineno))
        if abs(first[0] - time) > TIME_TOLERANCE_S:
            raise BopFormatError(
                where,
                f"time {time:g} differs from {first[0]:g} on line {first[1]} for the same "
                f"image (scene {scene_id}, im {im_id}): time is per image",
            )
        ests.append(PoseEstimate(scene_id, im_id, obj_id, float(score), R, t, float(time)))
    if ests and all(abs(e.t[2]) < METRES_MAX_Z for e in ests):
        raise BopFormatError(
            name,
            f"every translation has |t_z| < {METRES_MAX_Z:g}: t looks like metres, "
            "BOP results need millimetres (multiply t by 1000)",
        )
    return ests


def read_results_csv(path: str | os.PathLike) -> list[PoseEstimate]:
    """Read a BOP19 results CSV; one-line BopFormatError naming file:line for a bad row."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise BopFormatError(str(path), "results file not found") from None
    except (OSError, UnicodeDecodeError) as err:
        raise BopFormatError(str(path), f"cannot read: {err}") from None
    return parse_results_lines(text.splitlines(), str(path))


def _fmt(x: float) -> str:
    x = float(x)
    if not math.isfinite(x):
        raise ValueError(f"cannot write non-finite value {x} to a results file")
    return repr(x)  # shortest exact round-trip representation


def format_estimate(e: PoseEstimate) -> str:
    R = " ".join(_fmt(v) for v in np.asarray(e.R, np.float64).reshape(9))
    t = " ".join(_fmt(v) for v in np.asarray(e.t, np.float64).reshape(3))
    return f"{int(e.scene_id)},{int(e.im_id)},{int(e.obj_id)},{_fmt(e.score)},{R},{t},{_fmt(e.time)}"


def write_results_csv(path: str | os.PathLike, estimates: Iterable[PoseEstimate]) -> None:
    """Write estimates with the header, atomically (the file appears complete or not at all)."""
    lines = [HEADER]
    for i, e in enumerate(estimates):
        try:
            lines.append(format_estimate(e))
        except ValueError as err:  # NaN/inf: refuse to write a results file that no evaluator can use
            raise InputError(
                str(path), f"estimate {i} (scene {e.scene_id}, im {e.im_id}, obj {e.obj_id}): {err}"
            ) from None
    write_text_atomic(path, "\n".join(lines) + "\n")

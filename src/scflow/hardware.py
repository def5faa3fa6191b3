"""What machine a number was measured on: CPU model and features, core/thread counts, library versions,
the GPU and the load average, for the benchmark scripts' JSON provenance.

Reads /proc/cpuinfo on Linux; elsewhere the CPU fields fall back to `platform` (bf16 support: False).
"""

from __future__ import annotations

import os
import platform
import sys
from pathlib import Path

CPUINFO = Path("/proc/cpuinfo")


def _cpuinfo() -> str:
    try:
        return CPUINFO.read_text()
    except OSError:
        return ""


def cpu_model() -> str:
    """The first `model name` of /proc/cpuinfo, else platform.processor(), else "unknown"."""
    for line in _cpuinfo().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown"


def cpu_flags() -> set[str]:
    """The CPU feature flags (`flags` lines of /proc/cpuinfo); empty when unreadable."""
    flags: set[str] = set()
    for line in _cpuinfo().splitlines():
        if line.startswith("flags"):
            flags.update(line.split(":", 1)[1].split())
    return flags


def cpu_has_bf16() -> bool:
    """AMX-BF16 or AVX512-BF16 present: without them bf16 autocast on the CPU is emulated and slower
    than float32."""
    return bool({"amx_bf16", "avx512_bf16"} & cpu_flags())


def load_average() -> list[float] | None:
    """[1 min, 5 min, 15 min] load average now; None where the OS has none."""
    try:
        return list(os.getloadavg())
    except (AttributeError, OSError):
        return None


def _version(module: str) -> str | None:
    try:
        return __import__(module).__version__
    except Exception:  # not installed, or a broken install: provenance should not fail a benchmark
        return None


def describe(device=None) -> dict:
    """JSON-ready description of this machine at the time of the call.

    Keys: cpu, cpu_count, torch_threads, torch, cuda (torch's CUDA version or None), gpu (name of `device`
    when it is a CUDA device; with device None, of CUDA device 0 if there is one; else None), python,
    platform, numpy, opencv (None when not installed), load_average ([1, 5, 15 min] or None).
    """
    import torch

    gpu = None
    dev = None if device is None else torch.device(device)
    if dev is None and torch.cuda.is_available():
        gpu = torch.cuda.get_device_name(0)
    elif dev is not None and dev.type == "cuda":
        gpu = torch.cuda.get_device_name(dev)
    return {
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "gpu": gpu,
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "numpy": _version("numpy"),
        "opencv": _version("cv2"),
        "load_average": load_average(),
    }

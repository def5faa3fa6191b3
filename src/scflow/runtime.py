"""Where and how work runs, for every command: the device, the network's precision, torchrun's processes,
CPU time, and SIGTERM. One spelling everywhere:

- device: "auto" (CUDA when available, else CPU) | "cpu" | "cuda" | "cuda:N";
- precision: "fp32" | "bf16" (CPUs with AMX/AVX512-BF16, or CUDA) | "fp16" (CUDA only), the autocast of
  the network; pose geometry always stays float32 (model/pose_step.fp32_geometry). Training also takes
  "auto": fp16 with a gradient scaler on CUDA, fp32 on a CPU.

Errors name the parameter ("device", "precision"), which is also the command-line flag without its dashes.
"""

from __future__ import annotations

import os
import time
from contextlib import contextmanager
from dataclasses import dataclass

import torch

from scflow.errors import InputError

PRECISIONS = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """'auto' -> CUDA when available, else CPU; 'cuda' without a GPU or an unknown name is an InputError."""
    name = str(device)
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise InputError("device", f"'{name}' requested but no CUDA device is available")
    if name != "cpu" and not name.startswith("cuda"):
        raise InputError("device", f"unknown device '{name}' (use auto, cpu or cuda)")
    try:
        return torch.device(name)
    except RuntimeError:
        raise InputError("device", f"unknown device '{name}' (use auto, cpu or cuda)") from None


def check_precision(precision: str, device: torch.device, allow_auto: bool = False) -> str:
    """Validate a precision for `device` -> "fp32" | "bf16" | "fp16" ("auto" resolved when allowed)."""
    if allow_auto and precision == "auto":
        return "fp16" if device.type == "cuda" else "fp32"
    if precision not in PRECISIONS:
        choices = "auto, fp32, bf16 or fp16" if allow_auto else "fp32, bf16 or fp16"
        raise InputError("precision", f"unknown precision {precision!r} (use {choices})")
    if precision == "fp16" and device.type != "cuda":
        raise InputError("precision", "fp16 needs a CUDA device; use bf16 (CPUs with AMX/AVX512-BF16) or fp32")
    return precision


def autocast(device: torch.device, precision: str):
    """Autocast context of the network for `precision` (a disabled one for fp32)."""
    dtype = PRECISIONS[precision]
    return torch.autocast(device.type, dtype=dtype or torch.float32, enabled=dtype is not None)


# ------------------------------------------------------------------------------------------ processes
@dataclass
class Dist:
    """This process in a torchrun launch (rank 0 of 1 without one) and its device."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup_distributed(device: str = "auto") -> Dist:
    """Read torchrun's environment; init the process group (nccl on CUDA, gloo on CPU) when world > 1.
    Under torchrun, "cuda" means this rank's GPU, cuda:LOCAL_RANK."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank, local = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    dev = resolve_device(device)
    if dev.type == "cuda" and world > 1 and str(device) in ("auto", "cuda"):
        dev = torch.device(f"cuda:{local}")
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    return Dist(rank, world, local, dev)


def cpu_seconds() -> float:
    """CPU time of this process (all threads: torch, llvmpipe) plus its DataLoader workers, live or ended."""
    import resource

    total = (
        time.process_time()
        + resource.getrusage(resource.RUSAGE_CHILDREN).ru_utime
        + resource.getrusage(resource.RUSAGE_CHILDREN).ru_stime
    )
    try:
        import multiprocessing

        tick = os.sysconf("SC_CLK_TCK")
        for child in multiprocessing.active_children():
            with open(f"/proc/{child.pid}/stat") as f:
                parts = f.read().rsplit(")", 1)[1].split()
            total += (int(parts[11]) + int(parts[12])) / tick  # utime, stime
    except (OSError, ValueError, IndexError):
        pass
    return total


# ------------------------------------------------------------------------------------------ signals
class Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C so that `finally` blocks and atomic writers clean up (Python's default
    SIGTERM action kills the process on the spot, leaving temp files and unflushed resume state)."""


def _on_sigterm(signum, frame):
    raise Terminated


def as_interrupt(err: BaseException) -> KeyboardInterrupt | None:
    """The KeyboardInterrupt (Ctrl-C or Terminated) that `err` is, or None. A signal handler runs between
    bytecodes, also inside Python code called back from C (a `__str__`, a hook); C code that then ignores the
    error turns it into SystemError("... returned a result with an exception set") caused by the interrupt."""
    while isinstance(err, SystemError) and err.__cause__ is not None:
        err = err.__cause__
    return err if isinstance(err, KeyboardInterrupt) else None


@contextmanager
def sigterm_raises():
    """Inside: SIGTERM raises Terminated (exit code 143 from the CLI, 130 for Ctrl-C). Outside the main
    thread signal handlers cannot be set, and the default stays."""
    import signal

    try:
        old = signal.signal(signal.SIGTERM, _on_sigterm)
    except ValueError:  # not the main thread
        old = None
    try:
        yield
    except SystemError as err:
        intr = as_interrupt(err)
        if intr is None:
            raise
        raise intr from None
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old)


# ------------------------------------------------------------------------------------------ threads
def auto_threads(cores: int | None = None, load: float | None = None) -> int:
    """Torch threads for this process: the cores that other running work leaves free (at least 1).

    On a shared CPU the default (one thread per core) oversubscribes it, and OpenMP threads that wait for
    each other spin: `scflow refine` took 424-444 ms/object with default threads beside another job and
    29-33 ms with one thread (issue 17; benchmarks/results/threads.md measures both machines' states)."""
    cores = int(cores or os.cpu_count() or 1)
    load = busy_cores() if load is None else float(load)
    return max(1, min(cores, int(cores - load + 0.5)))


def busy_cores(samples: int = 5, interval_s: float = 0.01) -> float:
    """How many cores other work keeps busy now: the median over a few samples of the processes running
    besides this one (Linux /proc/stat; the 1-minute load average lags a job that starts or stops by a
    minute either way), else the load average."""
    counts = []
    for k in range(samples):
        try:
            with open("/proc/stat") as f:
                counts.append(next(int(line.split()[1]) for line in f if line.startswith("procs_running")) - 1)
        except (OSError, StopIteration, ValueError, IndexError):
            break
        if k + 1 < samples:
            time.sleep(interval_s)
    if counts:
        return float(sorted(counts)[len(counts) // 2])
    try:
        return float(os.getloadavg()[0])
    except (AttributeError, OSError):
        return 0.0


def set_threads(threads: str | int = "auto") -> tuple[int, str]:
    """Apply a --threads value -> (threads now used, why). "auto": OMP_NUM_THREADS when the user set it,
    else auto_threads(); a number: exactly that many."""
    if str(threads) == "auto":
        if os.environ.get("OMP_NUM_THREADS"):
            return torch.get_num_threads(), "OMP_NUM_THREADS"
        n = auto_threads()
        torch.set_num_threads(n)
        return n, "auto"
    try:
        n = int(threads)
    except ValueError:
        n = 0
    if n < 1:
        raise InputError("threads", f"must be auto or a number >= 1, got {threads!r}")
    torch.set_num_threads(n)
    return n, "given"

"""RUN/metrics.csv and RUN/val.csv of `scflow train`, the pretraining log of `scflow pretrain-flow`: one
CSV writer that survives resumes (rows past the checkpoint's step are dropped) and averages a window of steps
into each row, plus TensorBoard when installed."""

from __future__ import annotations

import csv
import time
from pathlib import Path

METRIC_FIELDS = ["step", "loss", "lr", "add_mm", "add0_mm", "steps_per_s", "elapsed_s", "cpu_s"]
VAL_FIELDS = ["step", "crops", "elapsed_s", "cpu_s", "val_cpu_s"]


class MetricsLog:
    """RUN/metrics.csv (rank 0): `lead` columns (METRIC_FIELDS) then, unless `fixed`, one column per further
    key of the first row (the loss components; header fixed by that row), plus TensorBoard when
    `tensorboard` and it is installed. On resume, rows past the checkpoint's step are dropped so the file
    reads as one uninterrupted run. RUN/val.csv uses it with VAL_FIELDS and no TensorBoard."""

    def __init__(
        self,
        path: Path,
        start_step: int,
        lead: list[str] = METRIC_FIELDS,
        fixed: bool = False,
        tensorboard: bool = True,
    ):
        from scflow.io_utils import atomic_path

        self.path, self.fields, rows = path, None, []
        self.lead, self.fixed = list(lead), fixed
        self._win, self._n, self._t_win = {}, 0, time.perf_counter()
        if start_step > 0 and path.is_file():
            with open(path, newline="") as f:
                r = csv.DictReader(f)
                self.fields = r.fieldnames
                rows = [x for x in r if str(x.get("step", "")).isdigit() and int(x["step"]) <= start_step]
        with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
            if self.fields:
                w = csv.DictWriter(f, fieldnames=self.fields)
                w.writeheader()
                w.writerows(rows)
        self.f = open(path, "a", newline="")
        self.w = None if not self.fields else csv.DictWriter(self.f, fieldnames=self.fields, extrasaction="ignore")
        self.tb = None
        try:
            if tensorboard:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(path.parent / "tb"), purge_step=start_step or None)
        except Exception:  # tensorboard not installed: CSV only
            self.tb = None

    def push(self, values: dict[str, float]) -> None:
        """Add one step's values to the window that the next `flush` averages into a row."""
        for k, v in values.items():
            self._win[k] = self._win.get(k, 0.0) + v
        self._n += 1

    def flush(self, step: int, **fixed) -> None:
        """One row: the window's means, `fixed` columns as given (lr, elapsed_s, ...) and steps_per_s over
        the window; then a new window starts."""
        now = time.perf_counter()
        avg = {k: v / max(self._n, 1) for k, v in self._win.items()}
        self.write({"step": step, **avg, **fixed, "steps_per_s": self._n / max(now - self._t_win, 1e-9)})
        self._win, self._n, self._t_win = {}, 0, now

    def write(self, row: dict) -> None:
        if self.w is None:
            self.fields = self.lead + ([] if self.fixed else sorted(k for k in row if k not in self.lead))
            self.w = csv.DictWriter(self.f, fieldnames=self.fields, extrasaction="ignore")
            self.w.writeheader()
        self.w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
        self.f.flush()
        if self.tb is not None:
            for k, v in row.items():
                if k != "step" and isinstance(v, (int, float)):
                    self.tb.add_scalar(k, v, int(row["step"]))

    def close(self) -> None:
        self.f.close()
        if self.tb is not None:
            self.tb.close()

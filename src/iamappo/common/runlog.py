"""Per-iteration metrics to a CSV file and TensorBoard, resumable."""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from pathlib import Path


class RunLog:
    """Writes one row per step to ``dir/metrics.csv`` and scalars to ``dir/tensorboard``.

    ``columns`` fixes the CSV header; a metric missing from a row is left blank (and not sent to
    TensorBoard). Resuming from ``resume_step`` drops the CSV rows and TensorBoard events after it,
    so a resumed run's logs read as if it had never stopped.
    """

    def __init__(
        self,
        directory: str | Path,
        columns: Sequence[str],
        resume_step: int | None = None,
        tensorboard: bool = True,
    ) -> None:
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.columns = ["step", *columns]
        self.path = self.dir / "metrics.csv"
        rows = self._kept_rows(resume_step) if resume_step is not None else []
        with self.path.open("w", newline="") as f:
            writer = csv.DictWriter(f, self.columns)
            writer.writeheader()
            writer.writerows(rows)
        self.writer = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            purge = None if resume_step is None else resume_step + 1
            self.writer = SummaryWriter(str(self.dir / "tensorboard"), purge_step=purge)

    def _kept_rows(self, resume_step: int) -> list[dict[str, str]]:
        if not self.path.exists():
            return []
        with self.path.open(newline="") as f:
            rows = list(csv.DictReader(f))
        return [r for r in rows if int(r["step"]) <= resume_step]

    def log(self, step: int, metrics: Mapping[str, float]) -> None:
        unknown = sorted(set(metrics) - set(self.columns))
        if unknown:
            raise KeyError(f"metrics {unknown} are not columns of {self.path}")
        finite = {k: float(v) for k, v in metrics.items() if math.isfinite(float(v))}
        with self.path.open("a", newline="") as f:
            csv.DictWriter(f, self.columns).writerow({"step": step, **finite})
        if self.writer is not None:
            for key, value in finite.items():
                self.writer.add_scalar(key, value, step)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def read_csv(path: str | Path) -> dict[str, list[float]]:
    """Columns of a metrics CSV as float lists (blank cells are NaN)."""
    with Path(path).open(newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}
    return {k: [float(r[k]) if r[k] != "" else math.nan for r in rows] for k in rows[0]}

"""Per-iteration metrics to a CSV file and TensorBoard, resumable."""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

from iamappo.common.files import fsync_path, write_atomic


class RunLog:
    """Writes one row per step to ``dir/metrics.csv`` and scalars to ``dir/tensorboard``.

    ``columns`` fixes the CSV header; a metric missing from a row is left blank (and not sent to
    TensorBoard). Resuming from ``resume_step`` drops the CSV rows and TensorBoard events after it,
    so a resumed run's logs read as if it had never stopped.

    The CSV is started, or trimmed on resume, by writing the new file beside it and renaming it
    over the old one (:func:`~iamappo.common.files.write_atomic`): a crash during the trim
    leaves the old file whole, and the next resume trims it again. The trim keeps only whole
    rows up to ``resume_step``, each step once and in order. Rows are then appended one by
    one; :meth:`sync` flushes them to disk (``Run`` calls it before each checkpoint).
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
        text = io.StringIO(newline="")
        writer = csv.DictWriter(text, self.columns)
        writer.writeheader()
        writer.writerows(rows)
        write_atomic(self.path, text.getvalue().encode("utf-8"))
        self.writer = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            purge = None if resume_step is None else resume_step + 1
            self.writer = SummaryWriter(str(self.dir / "tensorboard"), purge_step=purge)

    def _kept_rows(self, resume_step: int) -> list[dict[str, str]]:
        """The whole rows of the CSV up to step ``resume_step``, each step once and in order:
        a row cut short, one whose step is not a number or not past the last kept one, and the
        cells of columns this log does not have, are dropped."""
        if not self.path.exists():
            return []
        kept: list[dict[str, str]] = []
        with self.path.open(newline="", encoding="utf-8", errors="replace") as f:
            for row in csv.DictReader(f):
                if None in row or None in row.values():
                    continue  # too many cells, or too few
                try:
                    step = int(row["step"])
                except (KeyError, ValueError):
                    continue
                if step <= resume_step and (not kept or step > int(kept[-1]["step"])):
                    kept.append({k: v for k, v in row.items() if k in self.columns})
        return kept

    def log(self, step: int, metrics: Mapping[str, float]) -> None:
        unknown = sorted(set(metrics) - set(self.columns))
        if unknown:
            raise KeyError(f"metrics {unknown} are not columns of {self.path}")
        finite = {k: float(v) for k, v in metrics.items() if math.isfinite(float(v))}
        with self.path.open("a", newline="", encoding="utf-8") as f:
            csv.DictWriter(f, self.columns).writerow({"step": step, **finite})
        if self.writer is not None:
            for key, value in finite.items():
                self.writer.add_scalar(key, value, step)

    def sync(self) -> None:
        """Flush the rows logged so far, and the TensorBoard events, to disk."""
        fsync_path(self.path)
        if self.writer is not None:
            self.writer.flush()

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

"""Learning curves of any stage's ``metrics.csv`` as PNG (matplotlib, no window)."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from iamappo.common.artifact import RECORD
from iamappo.common.runlog import read_csv

CURVES = {
    "teacher": ("episode/R", "episode/R_a", "episode/R_e", "episode/collisions"),
    "finetune": ("episode/R", "episode/R_at", "episode/collisions", "episode/switches"),
    "distill": ("loss/distill", "holdout/mse"),
    "imitate": ("loss/train", "loss/heldout", "agreement/heldout"),
}
"""Columns drawn by default for each stage's ``metrics.csv``."""


def stage_of(run_dir: str | Path) -> str:
    """Which :data:`CURVES` entry fits ``run_dir``: from its metrics.csv header, and for MAPPO
    runs (teacher or fine-tuning, same columns) from the stage in its record."""
    run = Path(run_dir)
    header = read_csv(run / "metrics.csv").keys()
    if "loss/distill" in header:
        return "distill"
    if "agreement/heldout" in header:
        return "imitate"
    try:
        stage = json.loads((run / RECORD).read_text()).get("stage")
    except (OSError, ValueError, AttributeError):
        stage = None  # still training
    return "finetune" if stage == "finetune" else "teacher"


def smooth(values: Sequence[float], window: int) -> list[float]:
    """Trailing mean over the last ``window`` finite values (NaN until the first finite one)."""
    out, kept = [], []
    for v in values:
        if math.isfinite(v):
            kept = [*kept[-(window - 1) :], v] if window > 1 else [v]
        out.append(sum(kept) / len(kept) if kept else math.nan)
    return out


def plot_curves(
    runs: dict[str, str | Path],
    out: str | Path,
    columns: Sequence[str],
    x: str = "env_steps",
    window: int = 10,
    title: str = "",
) -> Path:
    """One panel per column, one line per run (``{label: run_dir}``); writes ``out`` (PNG).

    ``x`` is the column on the horizontal axis (``step`` when a run has no such column); lines
    are trailing means over ``window`` logged rows, raw values drawn faintly behind them.
    """
    if not columns:
        raise ValueError("columns: give at least one metrics.csv column to draw")
    data = {label: read_csv(Path(d) / "metrics.csv") for label, d in runs.items()}
    for label, table in data.items():
        missing = [c for c in columns if c not in table]
        if missing:
            raise ValueError(
                f"{runs[label]}/metrics.csv has no column(s) {missing}; it has {sorted(table)}"
            )
    fig = Figure(figsize=(4.2 * len(columns), 3.4), dpi=100)
    FigureCanvasAgg(fig)
    for k, column in enumerate(columns):
        ax = fig.add_subplot(1, len(columns), k + 1)
        for label, table in data.items():
            xs = table.get(x, table["step"])
            (line,) = ax.plot(xs, smooth(table[column], window), label=label, lw=1.6)
            ax.plot(xs, table[column], color=line.get_color(), alpha=0.2, lw=0.8)
        ax.set_title(column, fontsize=10)
        ax.set_xlabel(x if all(x in t for t in data.values()) else "step")
        ax.grid(alpha=0.3)
        if k == 0 and len(data) > 1:
            ax.legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path

"""What does fine-tuning trade? R and its terms early and late in a fine-tuning run.

Per run directory: the mean of each training-episode column (sampled actions, the runs' own
logged episodes, ``STAGE/metrics.csv``) over the first and the last fifth of the logged
iterations. Alternative training optimises R + w_at R_at: this shows which of the two moved.

    python benchmarks/finetune_trend.py --run runs/sweep-paper/seed-0 --stage finetune_ce
"""

from __future__ import annotations

import argparse
from pathlib import Path

from iamappo.evaluation.report import r_at_trend

COLUMNS = ("R", "R_f", "R_a", "R_e", "R_at")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, nargs="+", required=True, help="reproduce run dirs")
    parser.add_argument("--stage", default="finetune_ce", choices=["finetune_ce", "finetune_il"])
    parser.add_argument("--fraction", type=float, default=0.2)
    args = parser.parse_args()
    print(f"{args.stage}: first -> last {args.fraction:.0%} of the logged iterations\n")
    print("| run | " + " | ".join(COLUMNS) + " |")
    print("|---|" + "---|" * len(COLUMNS))
    for run in args.run:
        cells = []
        for name in COLUMNS:
            first, last = r_at_trend(
                run / args.stage / "metrics.csv", args.fraction, f"episode/{name}"
            )
            cells.append(f"{first:.0f} → {last:.0f}")
        print(f"| {run} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()

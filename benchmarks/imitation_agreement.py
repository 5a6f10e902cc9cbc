"""What imitation adds, seed by seed: pi_f and the no-network Local rule beside the central rule.

For each seed S of a sweep directory (``seed-S/distill``, ``seed-S/imitate``,
``seed-S/evaluate``), ``imitate.evaluate`` on ``--episodes`` episodes of seed 12345 + S (the
evaluation's episodes): how often pi_f's pattern and Local's (the central rule at each agent's
own estimate of beta, with the same communication) equal the central rule's, on CE-MAPPO's
states (open loop) and on pi_f's own closed loop, overall and where the rule says F4. Then the
evaluate stage's R per episode of CE, IL and Local, and P(X > Y) over the seeds with the
claims' 95 % CI for IL > Local and for CE > Local. IL with a pi_f that agreed with the central
rule everywhere would be CE, step for step: P(CE > Local) is what a perfect imitation of the
central rule would give the claim "IL beats Local" on these students.

    python benchmarks/imitation_agreement.py --sweep runs/sweep-paper --seeds 0-4 \
        --out agreement.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from iamappo.evaluation.aggregate import improvement
from iamappo.pipeline.presets import EVAL_SEED
from iamappo.pipeline.sweep import parse_seeds
from iamappo.stages import imitate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sweep", type=Path, required=True, help="a sweep directory")
    parser.add_argument("--seeds", default="0-4", help="e.g. 0-4 or 0,2,7")
    parser.add_argument("--episodes", type=int, default=600, help="episodes per seed")
    parser.add_argument("--out", type=Path, help="write the figures as JSON here")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rows, scores = {}, {"CE": [], "IL": [], "Local": []}
    columns = ("pi_f", "Local", "pi_f, F4", "Local, F4", "pi_f closed", "Local closed")
    print("| seed | " + " | ".join(columns) + " | CE | IL | Local |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for seed in parse_seeds(args.seeds):
        run = args.sweep / f"seed-{seed}"
        report = imitate.evaluate(
            run / "imitate", run / "distill", episodes=args.episodes, seed=EVAL_SEED + seed
        )
        methods = json.loads((run / "evaluate" / "metrics.json").read_text())["methods"]
        returns = {name: methods[name]["R_per_episode"] for name in scores}
        for name, value in returns.items():
            scores[name].append(value)
        rows[seed] = {k: v for k, v in report.items() if "agreement" in k} | returns
        keys = ("agreement", "agreement/local", "agreement/F4", "agreement/local/F4")
        shares = [report[k] for k in (*keys, "closed/agreement", "closed/agreement/local")]
        print(
            f"| {seed} | "
            + " | ".join(f"{s:.1%}" for s in shares)
            + " | "
            + " | ".join(f"{returns[n]:.1f}" for n in scores)
            + " |"
        )
    col = {name: np.array(values)[:, None] for name, values in scores.items()}
    for x, y in (("IL", "Local"), ("CE", "Local")):
        poi, (lo, hi) = improvement(col[x], col[y])
        rows[f"P({x} > {y})"] = [poi, lo, hi]
        print(f"P({x} > {y}) {poi:.2f} [{lo:.2f}, {hi:.2f}] (the claim: CI above 0.5)")
    if args.out is not None:
        args.out.write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()

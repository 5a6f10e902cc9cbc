"""Is a method's mean R carried by its typical episode or by a few bad ones?

Per method, on the same seeded episodes: the mean and the median of R per episode, the share of
the summed R that the worst 5 % of episodes carry, and the worst episode. Two methods with the
same mean can differ in either: the median says what the typical episode pays, the share and
the worst episode what the tail does.

    python benchmarks/episode_tails.py --run runs/paper --episodes 600 --seed 12345
"""

from __future__ import annotations

import math

import torch
from policies_args import policies_of, policies_parser

from iamappo.env import FMAEnv
from iamappo.evaluation.methods import METHODS, build
from iamappo.hierarchy.rollout import rollout

WORST = 0.05
"""The tail: this share of the episodes, the lowest R first."""


def tails(returns: torch.Tensor) -> dict[str, float]:
    """The figures of the module's docstring for R per episode ``returns`` ``[E]`` (R <= 0)."""
    ordered = returns.sort().values  # the most negative first
    tail = max(1, math.ceil(WORST * ordered.numel()))
    total = float(ordered.sum())
    return {
        "mean": float(ordered.mean()),
        "median": float(ordered.median()),
        "worst_share": float(ordered[:tail].sum()) / total if total else math.nan,
        "worst": float(ordered[0]),
    }


def main() -> None:
    parser = policies_parser(__doc__.splitlines()[0], episodes=600, seed=12345)
    parser.add_argument("--methods", nargs="+", default=list(METHODS))
    args = parser.parse_args()
    artifacts, config = policies_of(args)
    print(f"{args.episodes} episodes, seed {args.seed}, deterministic\n")
    print(f"| method | mean R | median R | share of R in the worst {WORST:.0%} | worst episode |")
    print("|---|---:|---:|---:|---:|")
    for name in args.methods:
        rule, policy = build(name, artifacts)
        env = FMAEnv(config, num_envs=args.episodes, seed=args.seed)
        m = tails(rollout(env, policy, rule, seed=args.seed).return_of("R"))
        print(
            f"| {name} | {m['mean']:.1f} | {m['median']:.1f} | {m['worst_share']:.0%} "
            f"| {m['worst']:.0f} |"
        )


if __name__ == "__main__":
    main()
